"""Gradient tuner: optax over the normalised tuned vector u in [0, 1]^n.

One iteration: (loss, grad) at u by reverse mode (jax.checkpoint-ed scan) or forward
mode (jax.jacfwd); if the rollout diverged or anything is non-finite, go back to the
best u so far and scale the learning rate by `backoff` (no crash, no NaN in the
optimiser state); otherwise clip the gradient norm, take an optax step and project
onto [0, 1]^n (the allowed ranges). Early stop after `patience` iterations without a
relative improvement of `rel_tol`. A batch with some invalid (diverged) patients
still steps (their penalty is in the loss, their gradient zero); a run in which no
iteration was valid raises TunerFailed (a JobError: one line, exit 2) instead of returning
the start point. Every iteration is a CSV row (loss, terms, gains,
wall time, rollouts) and, with `checkpoint`, a pickle from which a killed run resumes
to the same result (the state is the whole of what the next step depends on).
"""

import os
import pickle
import sys
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxbrace.experiments.files import CheckpointMismatch, JobError, write_bytes_atomic, write_csv
from jaxbrace.experiments.progress import Progress

from . import params as P

OPTIMIZERS = {"adam": optax.adam, "sgd": optax.sgd, "adabelief": optax.adabelief}


class TunerFailed(JobError):
    """The tuner found no valid point: returning the start point would be a silent non-result."""


class TunerState(NamedTuple):
    u: np.ndarray  # current normalised parameters
    opt_state: object
    iteration: int
    best_loss: float
    best_u: np.ndarray
    since_best: int  # iterations without relative improvement
    lr_scale: float
    n_backoffs: int
    elapsed_s: float  # wall time of the iterations so far (not of compiles before them)
    done: bool


class TuneResult(NamedTuple):
    best_u: np.ndarray
    best_x: np.ndarray  # physical values
    best_loss: float
    history: list  # one dict per iteration
    state: TunerState


def _optimizer(cfg):
    name = cfg.get("optimizer", "adam")
    if name not in OPTIMIZERS:
        raise ValueError(f"[tuner].optimizer {name!r}: expected one of {tuple(OPTIMIZERS)}")
    return optax.inject_hyperparams(OPTIMIZERS[name], hyperparam_dtype=jnp.float64)(
        learning_rate=float(cfg["learning_rate"]))


def load_checkpoint(path, fingerprint):
    """The saved dict, or None if the file is unreadable (then it is set aside, not used)."""
    try:
        with open(path, "rb") as f:
            saved = pickle.load(f)
        saved["state"], saved["history"]  # noqa: B018 (both must be there)
    except (EOFError, pickle.UnpicklingError, KeyError, TypeError, AttributeError, ValueError) as err:
        aside = f"{path}.corrupt"
        os.replace(path, aside)
        print(f"[tuner] {path}: unreadable checkpoint ({type(err).__name__}); moved to {aside}, "
              "starting from the beginning", file=sys.stderr)
        return None
    if fingerprint is not None and saved.get("fingerprint") != fingerprint:
        raise CheckpointMismatch(
            f"{path}: made under another config, code version or seed (fingerprint "
            f"{saved.get('fingerprint')!s:.12} vs {fingerprint:.12}); resuming would mix two "
            "objectives: run without --resume to start over")
    return saved


def tune(vg, spec: P.Spec, u0, cfg: dict, log_path=None, checkpoint=None, progress=True,
         stop_after=None, fingerprint=None) -> TuneResult:
    """Minimise with `vg(u) -> ((loss, aux), grad)` from u0.

    cfg: the [tuner] section. checkpoint: path of the pickle to resume from / write to.
    fingerprint: a string naming what the objective is (config, code version, seed);
    a checkpoint with another one is refused (CheckpointMismatch).
    stop_after: stop (as if killed) after this many iterations of this call (tests).
    """
    opt = _optimizer(cfg)
    clip = float(cfg.get("clip_norm", 1.0))
    max_iters = int(cfg["max_iters"])
    u0 = np.clip(np.asarray(u0, float), 0.0, 1.0)
    history = []
    saved = load_checkpoint(checkpoint, fingerprint) if checkpoint and os.path.exists(checkpoint) else None
    if saved is not None:
        state, history = saved["state"], saved["history"]
    else:
        state = TunerState(u0, opt.init(jnp.asarray(u0)), 0, np.inf, u0, 0, 1.0, 0, 0.0, False)
    labels = P.labels(spec)
    calls = 0
    bar = Progress(max_iters - state.iteration, "tune", "iteration") if progress else None
    while not state.done and state.iteration < max_iters:
        if stop_after is not None and calls >= stop_after:
            break
        t0 = time.perf_counter()
        (loss, aux), grad = vg(jnp.asarray(state.u))
        loss, grad = float(loss), np.asarray(grad)
        n_div = float(aux["n_diverged"])
        n_pat = int(np.size(aux["loss_per_patient"]))
        n_bad = float(aux.get("n_invalid", n_div))
        # a step needs a finite loss and gradient and at least one valid patient; invalid
        # patients in a batch carry their penalty in the loss and no gradient (objective.py)
        ok = np.isfinite(loss) and np.all(np.isfinite(grad)) and n_bad < n_pat
        u_eval = state.u
        if ok:
            improved = loss < state.best_loss * (1 - float(cfg.get("rel_tol", 1e-4))) \
                if np.isfinite(state.best_loss) else True
            best_loss, best_u = (loss, u_eval) if loss < state.best_loss else (state.best_loss, state.best_u)
            since = 0 if improved else state.since_best + 1
            g = jnp.asarray(grad)
            gnorm = float(jnp.linalg.norm(g))
            g = g * jnp.minimum(1.0, clip / jnp.maximum(gnorm, 1e-300))
            opt_state = state.opt_state
            opt_state.hyperparams["learning_rate"] = jnp.asarray(
                float(cfg["learning_rate"]) * state.lr_scale)
            with jax.numpy_dtype_promotion("standard"):  # optax mixes its int32 step count with floats
                upd, opt_state = opt.update(g, opt_state, jnp.asarray(state.u))
            u_new = np.asarray(optax.projections.projection_box(
                optax.apply_updates(jnp.asarray(state.u), upd), 0.0, 1.0))
            state = state._replace(u=u_new, opt_state=opt_state, best_loss=best_loss,
                                   best_u=best_u, since_best=since)
        else:  # back off: return to the best point with a smaller step
            gnorm = float("nan")
            back = state.best_u if np.isfinite(state.best_loss) else u0
            state = state._replace(u=back, lr_scale=state.lr_scale * float(cfg.get("backoff", 0.5)),
                                   n_backoffs=state.n_backoffs + 1,
                                   since_best=state.since_best + 1)
        dt = time.perf_counter() - t0
        it = state.iteration + 1
        done = state.since_best >= int(cfg.get("patience", 8)) or state.lr_scale < 1e-3
        state = state._replace(iteration=it, elapsed_s=state.elapsed_s + dt, done=done)
        row = dict(iteration=it, loss=loss, best_loss=state.best_loss, grad_norm=gnorm,
                   lr=float(cfg["learning_rate"]) * state.lr_scale, diverged=n_div, ok=int(ok),
                   time_s=state.elapsed_s, rollouts=it * int(np.size(aux["loss_per_patient"])))
        row.update({k: float(v) for k, v in aux.items() if np.ndim(v) == 0 and k not in ("n_diverged", "flags")})
        row.update(dict(zip(labels, np.asarray(P.to_physical(spec, u_eval)).tolist())))
        history.append(row)
        if log_path:
            write_csv(log_path, history, float_format=None)
        if checkpoint:
            write_bytes_atomic(checkpoint, pickle.dumps(
                dict(state=jax.device_get(state), history=history, fingerprint=fingerprint)))
        if bar is not None:
            bar.update(note=f"loss {loss:.6g}")
        calls += 1
    if bar is not None:
        bar.close()
    if not np.isfinite(state.best_loss) and (state.done or state.iteration >= max_iters):
        raise TunerFailed(
            f"tuner: no iteration of {state.iteration} gave a finite loss with a valid rollout "
            f"({state.n_backoffs} back-offs; last: loss {history[-1]['loss'] if history else float('nan'):.4g}, "
            f"{history[-1]['diverged'] if history else 0:g} diverged): the start point is not a result; "
            "check the limits and ranges of the tuning config")
    best_x = np.asarray(P.to_physical(spec, jnp.asarray(state.best_u)))
    return TuneResult(np.asarray(state.best_u), best_x, float(state.best_loss), history, state)


