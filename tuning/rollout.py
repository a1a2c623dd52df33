"""The closed-loop rollout for tuning: the core's rollout (`jb.simulate`'s trajectory) with
each control period wrapped in `jax.checkpoint` (Scenario.remat), so reverse-mode memory is
one carry and the two linear solves' factors per step (~4 kB) instead of every intermediate
of the Lagrangian dynamics. Through `jb.simulate`, the batches that `jb.vmap_minor` evaluates
(`objective.BatchEvaluator`: populations, Monte Carlo, sweeps) compile each step as one XLA
CPU function; a batch's gradients (robust tuning) trace the per-kernel rollout, a single
gradient (the Pareto fronts') its steps and backward steps one function each
(`jb.simulate`, `jaxbrace/_one_kernel.py`), and the nominal objective's the one-kernel
rollout asked for (`objective.make_objective`).
"""

import jaxbrace as jb


def rollout(params: jb.SimParams, scenario: jb.Scenario, remat: bool = True,
            one_kernel: bool | None = None) -> jb.Trajectory:
    """Closed-loop Trajectory; `remat` wraps each period in `jax.checkpoint`; one_kernel as
    `jb.simulate`'s."""
    return jb.simulate(params, scenario._replace(remat=remat), one_kernel=one_kernel)[0]
