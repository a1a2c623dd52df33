"""The closed-loop rollout for tuning: the core's `simulate_trajectory` with each control
period wrapped in `jax.checkpoint` (Scenario.remat), so reverse-mode memory is one carry
and the two linear solves' factors per step (~4 kB) instead of every intermediate of the
Lagrangian dynamics.
"""

import jaxbrace as jb


def rollout(params: jb.SimParams, scenario: jb.Scenario, remat: bool = True) -> jb.Trajectory:
    """Closed-loop Trajectory; `remat` wraps each period in `jax.checkpoint`."""
    return jb.simulate_trajectory(params, scenario._replace(remat=remat))
