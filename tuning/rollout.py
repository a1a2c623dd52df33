"""The closed-loop rollout re-wrapped for tuning: the core's control period in a
`lax.scan` whose body is `jax.checkpoint`-ed, so reverse-mode memory is one carry per
step instead of every intermediate of the Lagrangian dynamics.

The period itself (`jaxbrace._simulate._period`) is the core's, unchanged: a rollout
here gives the same Trajectory as `jaxbrace.simulate_trajectory` (tested).
"""

import jax
import jax.numpy as jnp

import jaxbrace as jb
from jaxbrace import _simulate as _sim


def rollout(params: jb.SimParams, scenario: jb.Scenario, remat: bool = True) -> jb.Trajectory:
    """Closed-loop Trajectory; `remat` wraps each period in `jax.checkpoint`.

    Not jitted here: callers jit the whole loss (scenario static).
    """
    _sim._check_scenario(scenario)

    def body(carry, k):
        return _sim._period(params, scenario, carry, k)

    if remat:
        body = jax.checkpoint(body)
    _, traj = jax.lax.scan(body, _sim.initial_state(params), jnp.arange(scenario.n_steps))
    return traj
