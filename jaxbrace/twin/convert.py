"""Conversions between our (q, qd) and MuJoCo's free-joint (qpos, qvel, qacc), and the torso
as an external wrench. Pure JAX functions (they also accept NumPy arrays).

MuJoCo free joint of ring k (documented in the MuJoCo "Computation"/"XML" chapters and
verified by finite differences in tests/test_twin_convert.py):
  qpos = [position of the body origin in {A} (3), unit quaternion (w, x, y, z) body -> {A}],
  qvel = [linear velocity of the body origin in {A} (3), angular velocity in the BODY frame (3)],
  qacc = d qvel / dt.
Ours: q = [p - p_home, theta] with R = exp(skew(theta)), qd = dq/dt, world angular velocity
w = J_l(theta) dtheta/dt, body angular velocity w_b = R^T w.
"""

import jax
import jax.numpy as jnp

from .._linalg import solve
from .._rotation import left_jacobian, rotation_matrix
from .._types import Brace, Torso

# (3, 3, 3) matrices, (3, 3) right-hand sides -> (3, 3): one 3 x 3 solve per ring, in plain
# XLA operations (a batched LAPACK call can deadlock on CPU; see jaxbrace/_linalg.py)
_solve3 = jax.vmap(solve)


def quat_from_rotvec(theta):
    """(..., 3) rotation vector -> (..., 4) unit quaternion (w, x, y, z), smooth at 0."""
    t2 = jnp.sum(theta * theta, axis=-1, keepdims=True)
    small = t2 < 1e-8
    t = jnp.sqrt(jnp.where(small, 1.0, t2))
    # sin(t/2)/t, Taylor below |theta| = 1e-4.
    s = jnp.where(small, 0.5 - t2 / 48.0, jnp.sin(t / 2) / t)
    c = jnp.where(small, 1.0 - t2 / 8.0, jnp.cos(t / 2))
    return jnp.concatenate([c, s * theta], axis=-1)


def rotvec_from_quat(quat):
    """(..., 4) quaternion (w, x, y, z), not necessarily unit -> (..., 3) rotation vector, |theta| <= pi."""
    quat = quat / jnp.linalg.norm(quat, axis=-1, keepdims=True)
    quat = jnp.where(quat[..., :1] < 0, -quat, quat)  # same rotation, w >= 0
    w, v = quat[..., :1], quat[..., 1:]
    n = jnp.linalg.norm(v, axis=-1, keepdims=True)
    small = n < 1e-8
    n_safe = jnp.where(small, 1.0, n)
    # theta = 2 atan2(|v|, w) v / |v|; for small |v|: 2 v / w (1 - |v|^2 / (3 w^2)).
    scale = jnp.where(small, 2.0 / w * (1.0 - n**2 / (3.0 * w**2)), 2.0 * jnp.arctan2(n, w) / n_safe)
    return scale * v


def q_to_qpos(brace: Brace, q):
    """(18,) q -> (21,) MuJoCo qpos of the three free joints."""
    q = jnp.asarray(q).reshape(3, 6)
    pos = brace.ring_origins + q[:, :3]
    return jnp.concatenate([pos, quat_from_rotvec(q[:, 3:])], axis=-1).reshape(21)


def qpos_to_q(brace: Brace, qpos):
    """(21,) MuJoCo qpos -> (18,) q."""
    qpos = jnp.asarray(qpos).reshape(3, 7)
    return jnp.concatenate(
        [qpos[:, :3] - brace.ring_origins, rotvec_from_quat(qpos[:, 3:])], axis=-1
    ).reshape(18)


def state_from_mujoco(brace: Brace, qpos, qvel):
    """(q (18,), qd (18,)) of a MuJoCo state (qpos (21,), qvel (18,) of the three free joints)."""
    q = qpos_to_q(brace, qpos)
    return q, qvel_to_qd(q, qvel)


def qd_to_qvel(q, qd):
    """(18,) q, qd -> (18,) MuJoCo qvel: w_b = R^T J_l(theta) dtheta/dt."""
    q, qd = jnp.asarray(q).reshape(3, 6), jnp.asarray(qd).reshape(3, 6)
    theta = q[:, 3:]
    w = jnp.einsum("kij,kj->ki", left_jacobian(theta), qd[:, 3:])
    w_b = jnp.einsum("kji,kj->ki", rotation_matrix(theta), w)
    return jnp.concatenate([qd[:, :3], w_b], axis=-1).reshape(18)


def qvel_to_qd(q, qvel):
    """(18,) q, MuJoCo qvel -> (18,) qd: dtheta/dt = J_l(theta)^-1 R w_b."""
    q, qvel = jnp.asarray(q).reshape(3, 6), jnp.asarray(qvel).reshape(3, 6)
    theta = q[:, 3:]
    w = jnp.einsum("kij,kj->ki", rotation_matrix(theta), qvel[:, 3:])
    theta_dot = _solve3(left_jacobian(theta), w)
    return jnp.concatenate([qvel[:, :3], theta_dot], axis=-1).reshape(18)


def qacc_to_qdd(q, qd, qacc):
    """(18,) MuJoCo qacc at the state (q, qd) -> (18,) qdd = d^2 q / dt^2.

    World angular acceleration alpha = R dw_b/dt (the w x w term vanishes), and
    d^2 theta/dt^2 = J_l^-1 (alpha - (dJ_l/dt) dtheta/dt).
    """
    q, qd, qacc = (jnp.asarray(x).reshape(3, 6) for x in (q, qd, qacc))
    theta, theta_dot = q[:, 3:], qd[:, 3:]
    jl, jl_dot = jax.jvp(left_jacobian, (theta,), (theta_dot,))
    alpha = jnp.einsum("kij,kj->ki", rotation_matrix(theta), qacc[:, 3:])
    rhs = alpha - jnp.einsum("kij,kj->ki", jl_dot, theta_dot)
    theta_ddot = _solve3(jl, rhs)
    return jnp.concatenate([qacc[:, :3], theta_ddot], axis=-1).reshape(18)


def torso_world_wrench(torso: Torso, q, qd):
    """(3, 6) [force (N), torque (N m)] in {A} that the torso exerts on rings B, C, D.

    The spring-damper part of Eq. (26), F_e' = C_T qd + K_T (q - chi_e), is a generalised
    force on q; the torso pushes back with -F_e'. Translations: a force at the ring origin
    (= its centre of mass). Rotations: a generalised torque Q on theta comes from the world
    torque n with Q = J_l^T n, so n = -J_l^-T Q. The torso mass term M_T qdd is not here
    (see `mjcf.build_model`, armature).
    """
    q = jnp.asarray(q)
    gen = (torso.damping.reshape(-1) * qd + torso.stiffness.reshape(-1) * (q - torso.rest_pose)).reshape(3, 6)
    theta = q.reshape(3, 6)[:, 3:]
    torque = -_solve3(jnp.swapaxes(left_jacobian(theta), -1, -2), gen[:, 3:])
    return jnp.concatenate([-gen[:, :3], torque], axis=-1)


def torso_xfrc(brace: Brace, torso: Torso, qpos, qvel, nbody: int = 4):
    """(nbody, 6) MuJoCo xfrc_applied for the torso at the MuJoCo state (qpos (21,), qvel (18,)).

    xfrc_applied is a world-frame [force, torque] at each body's centre of mass, which for
    our rings is the frame origin. Rows 1..3 are rings B, C, D (MuJoCo body ids 1..3).
    """
    q = qpos_to_q(brace, qpos)
    qd = qvel_to_qd(q, qvel)
    out = jnp.zeros((nbody, 6), dtype=jnp.result_type(q.dtype, float))
    return out.at[1:4].set(torso_world_wrench(torso, q, qd))


def wrench_to_qfrc(qpos, wrench):
    """(3, 6) world [force, torque] at the ring origins -> (18,) MuJoCo generalised force.

    Free joint: linear dofs take the world force, rotational dofs the torque in the body
    frame (R^T n). Equal to what MuJoCo makes of the same xfrc_applied.
    """
    quat = jnp.asarray(qpos).reshape(3, 7)[:, 3:]
    rot = rotation_matrix(rotvec_from_quat(quat))
    torque_b = jnp.einsum("kji,kj->ki", rot, wrench[:, 3:])
    return jnp.concatenate([wrench[:, :3], torque_b], axis=-1).reshape(18)
