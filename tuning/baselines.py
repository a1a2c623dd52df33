"""Gradient-free baseline on the same loss: CMA-ES (pycma, `cma` 4.x) in the same
normalised box [0, 1]^n, each generation evaluated as one vmapped batch; and the paper's
gain sets as fixed points.

pycma is used because it is the maintained reference implementation of CMA-ES (Hansen),
pure Python on numpy (no second JAX-based stack to pin), with box bounds built in.
"""

import time

import numpy as np

import jaxbrace as jb

from . import params as P
from .objective import BatchEvaluator, broadcast


def _candidates(base: jb.SimParams, spec: P.Spec, us: np.ndarray) -> jb.SimParams:
    import jax
    ctrls = [P.set_(spec, base.controller, P.to_physical(spec, np.asarray(u))) for u in us]
    batch = broadcast(base, len(us))
    return batch._replace(controller=jax.tree.map(lambda *a: np.stack(a), *ctrls))


def cma_es(evaluator: BatchEvaluator, base: jb.SimParams, spec: P.Spec, u0, cfg: dict,
           max_rollouts: int, max_seconds: float | None = None) -> dict:
    """Run CMA-ES for whole generations until max_rollouts rollouts (the budget; the same
    config and seed give the same run). max_seconds: an extra wall-time cap (not
    reproducible; None, the default, in every job).

    Returns dict(best_u, best_x, best_loss, history=[{generation, rollouts, time_s, loss,
    best_loss}]). Diverged candidates carry the divergence penalty of the loss; a
    non-finite loss counts as 1e12.
    """
    import cma

    cc = cfg["cma"]
    es = cma.CMAEvolutionStrategy(np.asarray(u0, float), float(cc["sigma0"]),
                                  {"bounds": [0.0, 1.0], "popsize": int(cc["popsize"]),
                                   "seed": int(cc["seed"]), "verbose": -9})
    history, best, best_u, rollouts, elapsed, gen = [], np.inf, np.asarray(u0), 0, 0.0, 0
    while rollouts < max_rollouts and (max_seconds is None or elapsed < max_seconds):
        t0 = time.perf_counter()
        xs = np.asarray(es.ask())
        loss, _, _ = evaluator(_candidates(base, spec, xs))
        f = np.where(np.isfinite(loss), loss, 1e12)
        es.tell(list(xs), f.tolist())
        elapsed += time.perf_counter() - t0
        rollouts += len(xs)
        gen += 1
        i = int(np.argmin(f))
        if f[i] < best:
            best, best_u = float(f[i]), xs[i].copy()
        history.append(dict(generation=gen, rollouts=rollouts, time_s=elapsed,
                            loss=float(np.min(f)), best_loss=best))
    return dict(best_u=best_u, best_x=np.asarray(P.to_physical(spec, best_u)), best_loss=best,
                history=history)


def gain_set_losses(evaluator: BatchEvaluator, base: jb.SimParams, gain_sets: dict) -> dict:
    """Loss, terms and metrics of the paper's gain sets (K1 = K2 = K3 = k per ring)."""
    import jax
    names = list(gain_sets)
    ctrls = [P.with_gain_set(base.controller, gain_sets[k]) for k in names]
    batch = broadcast(base, len(names))._replace(
        controller=jax.tree.map(lambda *a: np.stack(a), *ctrls))
    loss, terms, metrics = evaluator(batch)
    return {k: dict(loss=float(loss[i]), terms={t: float(v[i]) for t, v in terms.items()},
                    status=jb.STATUS_NAMES[int(metrics.status[i])],
                    position_mpe=np.asarray(metrics.position_mpe[i]).tolist(),
                    stiffness_mpe=np.asarray(metrics.stiffness_mpe[i]).tolist())
            for i, k in enumerate(names)}
