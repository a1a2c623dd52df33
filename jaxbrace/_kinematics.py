"""Inverse kinematics, the leg Jacobian and Newton forward kinematics of the brace."""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._linalg import solve
from ._rotation import left_jacobian, rotation_matrix, skew
from ._types import Brace

N_DOF = 18
N_LEGS = 18

# Forward-kinematics status codes (FKResult.status).
FK_CONVERGED = 0
FK_NOT_CONVERGED = 1
FK_SINGULAR = 2


def ring_poses(brace: Brace, q):
    """Poses of the four bodies.

    Args:
      q: (18,) generalised coordinates.
    Returns:
      positions (4, 3) of the body frames in {A} (body 0 = fixed ring A at the origin),
      rotations (4, 3, 3) body-to-{A} rotation matrices.
    """
    q = q.reshape(3, 6)
    moving_positions = brace.ring_origins + q[:, :3]
    moving_rotations = rotation_matrix(q[:, 3:])
    positions = jnp.concatenate([jnp.zeros((1, 3), q.dtype), moving_positions])
    rotations = jnp.concatenate([jnp.eye(3, dtype=q.dtype)[None], moving_rotations])
    return positions, rotations


def attachment_points(brace: Brace, q):
    """World positions of both ends of every leg.

    Returns:
      lower (18, 3): base joints (on body k for SGP k+1),
      upper (18, 3): top joints (on body k+1).
    """
    positions, rotations = ring_poses(brace, q)
    lower = positions[:3, None, :] + jnp.einsum("kij,klj->kli", rotations[:3], brace.lower_points)
    upper = positions[1:, None, :] + jnp.einsum("kij,klj->kli", rotations[1:], brace.upper_points)
    return lower.reshape(N_LEGS, 3), upper.reshape(N_LEGS, 3)


def leg_vectors(brace: Brace, q):
    """(18, 3) vectors from each leg's base joint to its top joint (m)."""
    lower, upper = attachment_points(brace, q)
    return upper - lower


def leg_lengths(brace: Brace, q):
    """(18,) leg lengths (m) at pose q (18,): the inverse kinematics of the brace."""
    return jnp.linalg.norm(leg_vectors(brace, q), axis=-1)


def leg_directions(brace: Brace, q):
    """(18, 3) unit vectors along the legs, from base joint to top joint."""
    v = leg_vectors(brace, q)
    return v / jnp.linalg.norm(v, axis=-1, keepdims=True)


def leg_geometry(brace: Brace, q):
    """Leg ends, directions and their analytic Jacobians, the shared core of J, M and C.

    Each leg of SGP k joins body k (base) to body k+1 (top). Jacobians are with respect
    to the 6 coordinates of that body (a zero block for the fixed ring A):
    d(point)/d(dp, dtheta) = [I, -skew(R r) @ left_jacobian(theta)].

    Returns a dict with lower, upper, s (18, 3), length (18,),
    jac_lower, jac_upper (18, 3, 6).
    """
    positions, rotations = ring_poses(brace, q)
    thetas = q.reshape(3, 6)[:, 3:]
    eye = jnp.eye(3, dtype=q.dtype)
    # Angular part of the point Jacobian of body k+1: -skew(R r) @ J_l.
    jl = left_jacobian(thetas)  # (3, 3, 3) for bodies 1..3
    lower_arm = jnp.einsum("kij,klj->kli", rotations[:3], brace.lower_points)  # (3, 6, 3)
    upper_arm = jnp.einsum("kij,klj->kli", rotations[1:], brace.upper_points)
    lower = positions[:3, None, :] + lower_arm
    upper = positions[1:, None, :] + upper_arm

    def point_jac(arm, jl_body):
        ang = -skew(arm) @ jl_body[:, None]  # (3, 6, 3, 3)
        lin = jnp.broadcast_to(eye, ang.shape)
        return jnp.concatenate([lin, ang], axis=-1)  # (3, 6, 3, 6)

    jac_upper = point_jac(upper_arm, jl)
    # Base joints of SGP 1 are on the fixed ring: zero Jacobian.
    jac_lower = point_jac(lower_arm, jnp.concatenate([jnp.zeros((1, 3, 3), q.dtype), jl[:2]]))
    jac_lower = jac_lower.at[0].set(0.0)
    lower, upper = lower.reshape(N_LEGS, 3), upper.reshape(N_LEGS, 3)
    v = upper - lower
    length = jnp.linalg.norm(v, axis=-1)
    return dict(
        lower=lower,
        upper=upper,
        s=v / length[:, None],
        length=length,
        jac_lower=jac_lower.reshape(N_LEGS, 3, 6),
        jac_upper=jac_upper.reshape(N_LEGS, 3, 6),
    )


def scatter_leg_rows(rows):
    """(18, 12) per-leg rows over [base body, top body] coordinates -> (18, 18) over q."""
    full = jnp.zeros((3, 6, 24), rows.dtype)
    rows = rows.reshape(3, 6, 12)
    for k in range(3):
        full = full.at[k, :, 6 * k : 6 * k + 12].set(rows[k])
    return full.reshape(N_LEGS, 24)[:, 6:]


def jacobian(brace: Brace, q):
    """(18, 18) leg Jacobian J = d leg_lengths / dq; generalised actuator force is J^T tau.

    dl/dt = s . (d upper/dt - d lower/dt). SGP 2 and 3 legs depend on two rings, so J
    is block lower-bidiagonal.
    """
    g = leg_geometry(brace, q)
    rows = jnp.concatenate(
        [-jnp.einsum("li,lij->lj", g["s"], g["jac_lower"]),
         jnp.einsum("li,lij->lj", g["s"], g["jac_upper"])],
        axis=-1,
    )
    return scatter_leg_rows(rows)


def platform_condition_numbers(brace: Brace, q):
    """(3,) condition numbers of each platform's 6x6 leg Jacobian block.

    Rotational columns are multiplied by the platform's RMS joint radius, so that
    the numbers are dimensionless and do not depend on the choice of units.
    """
    jac = jacobian(brace, q)
    conds = []
    for k in range(3):
        block = jac[6 * k : 6 * k + 6, 6 * k : 6 * k + 6]
        radius = jnp.sqrt(jnp.mean(jnp.sum(brace.upper_points[k] ** 2, axis=-1)))
        scale = jnp.concatenate([jnp.ones(3), jnp.full(3, 1.0 / radius)])
        conds.append(jnp.linalg.cond(block * scale))
    return jnp.stack(conds)


class FKResult(NamedTuple):
    """Result of `forward_kinematics`: the pose found and how the Newton iteration ended."""

    q: jax.Array  # (18,) pose found
    status: jax.Array  # () int: FK_CONVERGED, FK_NOT_CONVERGED or FK_SINGULAR
    iterations: jax.Array  # () int
    residual: jax.Array  # () max |leg_lengths(q) - lengths| (m)


def forward_kinematics(brace: Brace, lengths, q0=None, tol=1e-12, max_iter=50, max_condition=1e8):
    """Pose whose leg lengths are `lengths` (18,), by Newton's method from q0 (default home).

    Never returns silently wrong numbers: `status` says whether the residual reached
    `tol` (m), the iteration cap was hit, or the Jacobian was singular (condition
    number above `max_condition`, or non-finite) at some iterate.
    """
    if q0 is None:
        q0 = jnp.zeros(N_DOF, dtype=jnp.asarray(lengths).dtype)

    def residual_of(q):
        return leg_lengths(brace, q) - lengths

    def cond_fn(carry):
        _, r, it, status = carry
        return (jnp.max(jnp.abs(r)) > tol) & (it < max_iter) & (status == FK_CONVERGED)

    def body_fn(carry):
        q, r, it, status = carry
        jac = jacobian(brace, q)
        singular = ~(jnp.linalg.cond(jac) < max_condition)
        q_new = q - solve(jac, r)
        q_new = jnp.where(singular, q, q_new)
        status = jnp.where(singular, FK_SINGULAR, status)
        return q_new, residual_of(q_new), it + 1, status

    init = (q0, residual_of(q0), jnp.asarray(0), jnp.asarray(FK_CONVERGED))
    q, r, it, status = jax.lax.while_loop(cond_fn, body_fn, init)
    res = jnp.max(jnp.abs(r))
    status = jnp.where((status == FK_CONVERGED) & ~(res <= tol), FK_NOT_CONVERGED, status)
    return FKResult(q=q, status=status, iterations=it, residual=res)
