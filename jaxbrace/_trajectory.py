"""Desired trajectories: the paper's cubic polynomial move (its Section 4.1, ref [35])."""

from typing import NamedTuple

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


class Reference(NamedTuple):
    """The commanded move, as array leaves (a new move does not recompile)."""

    displacement: jnp.ndarray  # (18,) final desired pose of the rest-to-rest cubic (m, rad)
    move_duration: jnp.ndarray  # () duration of the cubic (s); held afterwards
    initial_offset: jnp.ndarray  # (18,) the run starts at rest at q = offset (m, rad)


PAPER_DISPLACEMENT = (-0.012, 0.0, 0.0, 0.0, 0.0, 0.0) * 3  # every ring -12 mm in x


def make_reference(displacement=PAPER_DISPLACEMENT, move_duration=2.0, initial_offset=None) -> Reference:
    """A Reference from numbers: displacement (18,), move_duration (s), initial_offset (18,) or None (home)."""
    f64 = lambda x: jnp.asarray(x, dtype=jnp.float64)
    offset = jnp.zeros(18) if initial_offset is None else f64(initial_offset)
    return Reference(f64(displacement), f64(move_duration), offset)


def check_reference(reference: Reference):
    """Shapes only (values may be traced): displacement and initial_offset (18,), move_duration ()."""
    shapes = tuple(jnp.shape(x) for x in reference)
    if shapes != ((18,), (), (18,)):
        raise ValueError(f"reference: expected shapes displacement (18,), move_duration (), "
                         f"initial_offset (18,); got {shapes}")
