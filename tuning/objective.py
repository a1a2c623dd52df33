"""Objectives for the optimisers and batched evaluation of many parameter sets.

`make_objective` gives f(u) -> (loss, aux) on the normalised tuned vector u, for the
nominal patient or a batch of patients (risk "mean" = expected loss, "cvar" = CVaR).
`BatchEvaluator` evaluates any stack of SimParams (gains, torsos, impedances varied
together) in vmapped chunks of fixed size, so one compile serves every batch.
"""



import jax
import jax.numpy as jnp
import numpy as np

import jaxbrace as jb
from jaxbrace.experiments.progress import Progress

from . import losses
from . import params as P
from .rollout import rollout


def _one(params, scenario, pressure_kpa, remat=True, one_kernel=None):
    traj = rollout(params, scenario, remat=remat, one_kernel=one_kernel)
    disp_x = params.reference.displacement[jnp.asarray(jb.X_INDICES)]
    return (losses.loss_terms(traj, params, scenario, pressure_kpa),
            jb.compute_metrics(traj, params.controller, disp_x))


# The value of an invalid rollout whose loss is not even finite (a large constant, no gradient).
INVALID_LOSS = 1e6


def make_objective(base: jb.SimParams, scenario: jb.Scenario, spec: P.Spec, cfg: dict,
                   torsos=None, risk: str = "mean", remat: bool = True):
    """f(u) -> (loss, aux). torsos: a Torso with a leading patient axis, or None (nominal).

    The nominal objective prepared for reverse mode (remat) compiles each step of its rollout,
    and of the rollout's backward pass, as one XLA CPU function (`jb.simulate(...,
    one_kernel=True)`, as $JAXBRACE_ROLLOUT_PRESET allows: `jb.rollout_one_kernel`). Its
    gradient then runs in ~0.5x the time of the per-kernel gradient (2026-12-21, 3,000 steps),
    within 1e-13 of it. A `jax.vmap` or `jax.jacrev` of that f compiles only with
    `jb.rollout_compiler_options(one_kernel=True)` on the outermost jit. A batch of patients
    keeps the per-kernel rollout.

    aux: dict of the loss terms (mean over patients), 'n_diverged', 'n_invalid' (diverged or a
    non-finite metric: such a patient's loss is kept, INVALID_LOSS if not finite, and its
    gradient is zero), 'flags' (OR of the patients' status flags), 'loss_per_patient'.
    With a batch, f(u, patient_weights) weighs the sorted per-patient losses instead
    (one compiled function serves the mean and CVaR; see `risk_weights`).
    """
    weights = cfg["loss"]
    p_max = cfg["limits"]["pressure_kpa"]
    if torsos is not None:  # patients split over the XLA devices (of every process), u replicated;
        torsos = jb.shard_batch(torsos)  # XLA reduces the loss and its gradient across them

    one_kernel = torsos is None and remat and jb.rollout_one_kernel()

    def per_patient(torso, u):
        ctrl = P.set_(spec, base.controller, P.to_physical(spec, u))
        # True, or None: jb.simulate's own choice (a batch or forward mode: per kernel)
        terms, metrics = _one(base._replace(torso=torso, controller=ctrl), scenario, p_max, remat,
                              one_kernel=one_kernel or None)
        loss = losses.total(terms, weights)
        # an invalid rollout (diverged, non-finite metric) keeps its value (with the divergence
        # penalty) but gives no gradient: its sensitivities describe a frozen, absurd state
        invalid = ~jb.is_valid(metrics)
        loss = jnp.where(invalid, jax.lax.stop_gradient(jnp.where(jnp.isfinite(loss), loss, INVALID_LOSS)), loss)
        return loss, dict(terms, invalid=invalid.astype(jnp.float64)), metrics.status_flags

    def f(u, patient_weights=None, batch=torsos):
        if batch is None:
            loss, terms, flags = per_patient(base.torso, u)
            return loss, dict(terms, n_diverged=terms["diverged"], n_invalid=terms["invalid"],
                              flags=flags, loss_per_patient=loss[None])
        per, terms, flags = jax.vmap(per_patient, in_axes=(0, None))(batch, u)
        if patient_weights is not None:  # weights on the sorted losses (mean, CVaR, ...)
            loss = jnp.sum(jnp.sort(per) * patient_weights)
        elif risk == "cvar":
            loss = losses.cvar(per, cfg.get("robust", {}).get("cvar_alpha", 0.9))
        else:
            loss = jnp.mean(per)
        aux = {k: jnp.mean(v) for k, v in terms.items()}
        aux["n_diverged"] = jnp.sum(terms["diverged"])
        aux["n_invalid"] = jnp.sum(terms["invalid"])
        aux["flags"] = jb.combine_flags(flags)
        if jax.process_count() > 1:  # every process gets the whole vector (the tuner reads it)
            per = jax.lax.with_sharding_constraint(per, jb.replicated())
        aux["loss_per_patient"] = per
        return loss, aux

    f.batch = torsos  # `value_and_grad` passes it as an argument: across processes a global
    #                   array cannot be a closed-over constant
    f.remat = remat  # prepared for reverse mode only: `value_and_grad` refuses "fwd"
    f.one_kernel = bool(one_kernel)  # `value_and_grad` compiles it with the one-kernel options
    return f


def risk_weights(n: int, risk: str, alpha: float = 0.9) -> jnp.ndarray:
    """Weights on ascending-sorted losses: 'mean' 1/n each, 'cvar' 1/k on the worst k."""
    if risk == "mean":
        return jnp.full(n, 1.0 / n)
    if risk == "cvar":
        k = max(1, int(round((1.0 - alpha) * n)))
        return jnp.concatenate([jnp.zeros(n - k), jnp.full(k, 1.0 / k)])
    raise ValueError(f"risk {risk!r}: expected 'mean' or 'cvar'")


def value_and_grad(f, mode: str = "rev"):
    """jit-ed u -> ((loss, aux), grad) by reverse (jax.value_and_grad) or forward mode
    (jax.jacfwd, one tangent per parameter). A patient batch of `make_objective` (f.batch)
    goes in as an argument of the compiled function, not as a constant."""
    batch = getattr(f, "batch", None)
    if mode not in ("rev", "fwd"):
        raise ValueError(f"grad_mode {mode!r}: expected 'rev' or 'fwd'")
    if mode == "fwd" and getattr(f, "remat", False):  # its cross products' cotangents are custom
        raise ValueError("grad_mode 'fwd': the objective was built for reverse mode "
                         "(make_objective(..., remat=True)); build it with remat=False")
    if mode == "rev":
        vg = jax.value_and_grad(f, has_aux=True)
    else:
        def with_value(v, *args):
            loss, aux = f(v, *args)
            return loss, (loss, aux)

        def vg(u, *args):
            g, (loss, aux) = jax.jacfwd(with_value, has_aux=True)(u, *args)
            return (loss, aux), g
    if batch is None:  # the nominal objective's options, as measured (see `make_objective`)
        options = jb.rollout_compiler_options(one_kernel=True) if getattr(f, "one_kernel", False) else None
        return jax.jit(vg, compiler_options=options)
    with_batch = jax.jit(lambda u, w, b: vg(u, w, b))
    return lambda u, patient_weights=None: with_batch(u, patient_weights, batch)


def stack(items):
    """Stack a list of pytrees along a new leading axis."""
    return jax.tree.map(lambda *a: jnp.stack(a), *items)


def broadcast(params, n):
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (n,) + jnp.shape(a)), params)


class BatchEvaluator:
    """Loss terms, total loss and Metrics of a batch of SimParams, in fixed-size chunks.

    One instance per (scenario, cfg); the vmapped rollout is compiled once, on the first
    call, and reused for every later batch of any size (every call computes `chunk` rows,
    the last padded). Each chunk is split across the XLA devices (`jb.use_cpu_devices`:
    one per core), so the chunk is rounded up to a multiple of the device count.
    chunk: rows per call (default: the config's [evaluate] chunk). A row's numbers depend
    on the chunk in their last bits (XLA compiles each batch size on its own).
    """

    def __init__(self, scenario: jb.Scenario, cfg: dict, chunk: int | None = None):
        self.scenario = scenario
        self.cfg = cfg
        chunk = int(chunk or cfg.get("evaluate", {}).get("chunk", 50))
        n_dev = len(jax.devices())
        self.chunk = -(-chunk // n_dev) * n_dev
        p_max = cfg["limits"]["pressure_kpa"]
        weights = cfg["loss"]

        def one(params):
            terms, metrics = _one(params, scenario, p_max, remat=False)
            return losses.total(terms, weights), terms, metrics

        # values only (no gradient through it): the batch as the minor axis inside,
        # 0.80x jax.vmap's wall time with every leaf batched (CHANGELOG 2026-12-18)
        self._fn = jax.jit(jb.vmap_minor(one))
        # the same, with the leaves that every row shares (the brace, fixed gains, ...)
        # passed once: 0.87x its time per rollout, but one compile per pattern of shared
        # leaves, so only for large batches of one pattern (`shared_leaves=True`: the MC)
        self._varying = jb.vmap_varying(one)
        self.rollouts = 0

    def evaluate_chunk(self, batch) -> tuple:
        """(loss, terms, metrics) of a batch of exactly `self.chunk` SimParams, as device
        arrays (sharded as the batch is): the compiled function itself."""
        return self._fn(batch)

    def __call__(self, batch, progress: bool = False, shared_leaves: bool = False) -> tuple:
        """batch: SimParams with a leading axis of any size n -> (loss (n,), terms, metrics)
        as numpy arrays. progress: print one line per chunk to stderr. shared_leaves: pass
        the leaves every row shares once (`jb.vmap_varying`; its own compile per pattern):
        for a large batch, such as a Monte Carlo over torsos."""
        n = jax.tree.leaves(batch)[0].shape[0]
        outs = []
        bar = Progress(n, "rollouts", "rollout") if progress else None
        for s in range(0, n, self.chunk):
            idx = np.minimum(np.arange(s, s + self.chunk), n - 1)  # pad with the last one
            chunk = jax.tree.map(lambda a: a[idx], batch)
            out = (self._varying(chunk, like=batch) if shared_leaves  # one pattern per batch
                   else self._fn(jb.shard_batch(chunk)))
            outs.append(jax.device_get(out))
            if bar is not None:
                bar.update(min(self.chunk, n - s))
        if bar is not None:
            bar.close()
        self.rollouts += n
        out = jax.tree.map(lambda *a: np.concatenate(a)[:n], *outs)
        return out
