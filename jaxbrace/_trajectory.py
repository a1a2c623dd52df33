"""Desired trajectories: the paper's cubic polynomial move (its Section 4.1, ref [35])."""

import jax.numpy as jnp


def cubic_trajectory(displacement, move_duration, t):
    """Rest-to-rest cubic from 0 to `displacement` (18,) over `move_duration` (s), then held.

    Returns q_d, qd_d, qdd_d, each (18,) for scalar t or (N, 18) for t of shape (N,).
    qdd_d jumps at t = 0 and t = move_duration, as a cubic's acceleration does.
    """
    t = jnp.asarray(t)
    s = jnp.clip(t / move_duration, 0.0, 1.0)[..., None]
    moving = ((t >= 0) & (t <= move_duration))[..., None]
    shape = 3 * s**2 - 2 * s**3
    dshape = jnp.where(moving, (6 * s - 6 * s**2) / move_duration, 0.0)
    ddshape = jnp.where(moving, (6 - 12 * s) / move_duration**2, 0.0)
    return shape * displacement, dshape * displacement, ddshape * displacement
