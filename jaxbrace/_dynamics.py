"""Lagrangian dynamics of the brace: 3 rings plus 36 limb bodies (18 cylinders, 18 pistons).

The kinetic energy is written once, in `kinetic_energy`, as a sum over rigid bodies:

    T = sum_rings  1/2 m |dp/dt|^2 + 1/2 w^T R I R^T w,    w = left_jacobian(theta) dtheta/dt
      + sum_legs   1/2 m_c |dx_c/dt|^2 + 1/2 m_p |dx_p/dt|^2 + 1/2 (I_c + I_p) |ds/dt|^2

(x_c = a + c_1 s, x_p = b - c_2 s, s the leg's unit vector). It is exact for the stated
model and does not use the paper's closed-form limb equations (5)-(20), which are
garbled. A leg's spin about its own axis is a passive degree of freedom that nothing
couples to, so it is left out: the leg's angular velocity is s x ds/dt and only the
transverse inertia (Table 2's I_c1, I_c2 yy = zz entries) enters.

Production code uses the same energy through body Jacobians (fast, forward mode):
M = sum w J^T J and C qd = sum w J^T (dJ/dt qd) (+ the gyroscopic term of the rings).
`coriolis_matrix` builds C from the Christoffel symbols of M by autodiff; the tests
check that both routes, and the Euler-Lagrange equations of `kinetic_energy`, agree.
"""

import jax
import jax.numpy as jnp

from ._kinematics import leg_geometry, ring_poses
from ._rotation import left_jacobian
from ._types import Brace


def _leg_body_jacobians(brace: Brace, g):
    """Jacobians (18, 3, 12) over [base body, top body] coordinates of x_c, x_p and s."""
    s, length = g["s"], g["length"]
    eye = jnp.eye(3, dtype=s.dtype)
    proj = (eye - s[:, :, None] * s[:, None, :]) / length[:, None, None]
    ja, jb = g["jac_lower"], g["jac_upper"]
    jac_s = jnp.concatenate([-proj @ ja, proj @ jb], axis=-1)
    jac_ab = jnp.concatenate([ja, jnp.zeros_like(jb)], axis=-1)  # of the base joint a
    jac_bb = jnp.concatenate([jnp.zeros_like(ja), jb], axis=-1)  # of the top joint b
    jac_cyl = jac_ab + brace.cylinder_com[:, None, None] * jac_s
    jac_pis = jac_bb - brace.piston_com[:, None, None] * jac_s
    return jac_cyl, jac_pis, jac_s


def _leg_features(brace: Brace, q):
    """(3, 18, 3): cylinder and piston centres of mass and leg unit vectors."""
    g = leg_geometry(brace, q)
    cyl = g["lower"] + brace.cylinder_com[:, None] * g["s"]
    pis = g["upper"] - brace.piston_com[:, None] * g["s"]
    return jnp.stack([cyl, pis, g["s"]])


def _assemble_platform_blocks(per_sgp):
    """(3, 12, 12) per-platform blocks over [base, top] coordinates -> (18, 18) over q."""
    full = jnp.zeros((24, 24), per_sgp.dtype)
    for k in range(3):
        full = full.at[6 * k : 6 * k + 12, 6 * k : 6 * k + 12].add(per_sgp[k])
    return full[6:, 6:]


def _assemble_leg_vectors(vectors):
    """(18, 12) per-leg generalised forces over [base, top] -> (18,) over q."""
    per_sgp = vectors.reshape(3, 6, 12).sum(axis=1)
    full = jnp.zeros(24, vectors.dtype)
    for k in range(3):
        full = full.at[6 * k : 6 * k + 12].add(per_sgp[k])
    return full[6:]


def _ring_rotational(brace: Brace, q):
    """left_jacobian (3, 3, 3) and world inertia (3, 3, 3) of each moving ring."""
    _, rotations = ring_poses(brace, q)
    rotations = rotations[1:]
    jl = left_jacobian(q.reshape(3, 6)[:, 3:])
    inertia = rotations @ brace.ring_inertia @ jnp.swapaxes(rotations, -1, -2)
    return jl, inertia


def _ring_blocks_matrix(trans, rot):
    """Block-diagonal (18, 18) from per-ring translational (3, 3, 3) and rotational (3, 3, 3) blocks."""
    blocks = jnp.zeros((3, 6, 6), trans.dtype)
    blocks = blocks.at[:, :3, :3].set(trans).at[:, 3:, 3:].set(rot)
    return jax.scipy.linalg.block_diag(*blocks)


def mass_matrix(brace: Brace, q):
    """(18, 18) symmetric positive-definite mass matrix M(q) of the brace (no torso)."""
    g = leg_geometry(brace, q)
    jac_cyl, jac_pis, jac_s = _leg_body_jacobians(brace, g)
    leg_inertia = brace.cylinder_inertia + brace.piston_inertia
    # One Gram matrix per platform: rows are sqrt(weight) * body Jacobian rows of its
    # 6 legs x (cylinder, piston, direction) x 3 components.
    rows = jnp.stack(
        [
            jnp.sqrt(brace.cylinder_mass)[:, None, None] * jac_cyl,
            jnp.sqrt(brace.piston_mass)[:, None, None] * jac_pis,
            jnp.sqrt(leg_inertia)[:, None, None] * jac_s,
        ],
        axis=1,
    ).reshape(3, 6 * 3 * 3, 12)
    per_sgp = jnp.einsum("kni,knj->kij", rows, rows)
    jl, inertia = _ring_rotational(brace, q)
    eye = jnp.eye(3, dtype=q.dtype)
    rings = _ring_blocks_matrix(
        brace.ring_mass[:, None, None] * eye, jnp.swapaxes(jl, -1, -2) @ inertia @ jl
    )
    m = rings + _assemble_platform_blocks(per_sgp)
    return 0.5 * (m + m.T)


def coriolis_forces(brace: Brace, q, qd):
    """(18,) C(q, qd) qd: sum over bodies of J^T (mass * dJ/dt qd), plus w x I w for the rings."""
    g = leg_geometry(brace, q)
    jac_cyl, jac_pis, jac_s = _leg_body_jacobians(brace, g)

    # Velocity-product accelerations d^2/dh^2 f(q + h qd) of the leg features, forward mode.
    def velocity(q_):
        return jax.jvp(lambda x: _leg_features(brace, x), (q_,), (qd,))[1]

    bias = jax.jvp(velocity, (q,), (qd,))[1]  # (3, 18, 3)
    leg_inertia = brace.cylinder_inertia + brace.piston_inertia
    legs = (
        jnp.einsum("lik,li->lk", jac_cyl, brace.cylinder_mass[:, None] * bias[0])
        + jnp.einsum("lik,li->lk", jac_pis, brace.piston_mass[:, None] * bias[1])
        + jnp.einsum("lik,li->lk", jac_s, leg_inertia[:, None] * bias[2])
    )

    jl, inertia = _ring_rotational(brace, q)
    theta_dot = qd.reshape(3, 6)[:, 3:]
    omega = jnp.einsum("kij,kj->ki", jl, theta_dot)
    jl_dot = jax.jvp(left_jacobian, (q.reshape(3, 6)[:, 3:],), (theta_dot,))[1]
    alpha_bias = jnp.einsum("kij,kj->ki", jl_dot, theta_dot)
    moment = jnp.einsum("kij,kj->ki", inertia, alpha_bias) + jnp.cross(
        omega, jnp.einsum("kij,kj->ki", inertia, omega)
    )
    rings = jnp.concatenate(
        [jnp.zeros((3, 3), q.dtype), jnp.einsum("kji,kj->ki", jl, moment)], axis=-1
    ).reshape(18)
    return rings + _assemble_leg_vectors(legs)


def centre_of_mass_positions(brace: Brace, q):
    """(39, 3) centres of mass of 3 rings, 18 cylinders, 18 pistons in {A} (m)."""
    positions, _ = ring_poses(brace, q)
    features = _leg_features(brace, q)
    return jnp.concatenate([positions[1:], features[0], features[1]])


def _body_masses(brace: Brace):
    return jnp.concatenate([brace.ring_mass, brace.cylinder_mass, brace.piston_mass])


def potential_energy(brace: Brace, q):
    """Gravitational potential energy (J), zero at the origin of {A}."""
    return -jnp.sum(_body_masses(brace) * (centre_of_mass_positions(brace, q) @ brace.gravity))


def gravity_forces(brace: Brace, q):
    """(18,) G(q) = dV/dq, the generalised gravity load, as sum of -J_com^T m g."""
    g = leg_geometry(brace, q)
    jac_cyl, jac_pis, _ = _leg_body_jacobians(brace, g)
    legs = -(
        brace.cylinder_mass[:, None] * jnp.einsum("lik,i->lk", jac_cyl, brace.gravity)
        + brace.piston_mass[:, None] * jnp.einsum("lik,i->lk", jac_pis, brace.gravity)
    )
    rings = jnp.concatenate(
        [-brace.ring_mass[:, None] * brace.gravity, jnp.zeros((3, 3), q.dtype)], axis=-1
    ).reshape(18)
    return rings + _assemble_leg_vectors(legs)


def kinetic_energy(brace: Brace, q, qd):
    """Kinetic energy (J) of rings and limbs, from the body velocities (see module docstring).

    Written independently of `mass_matrix`: body velocities come from jvp of the body
    positions and of the ring rotation matrices (w from dR/dt R^T).
    """
    (_, rotations), (vel, rot_dot) = jax.jvp(
        lambda x: ring_poses(brace, x), (q,), (qd,)
    )
    rings = 0.0
    for k in range(1, 4):
        w_hat = rot_dot[k] @ rotations[k].T
        w = jnp.stack([w_hat[2, 1], w_hat[0, 2], w_hat[1, 0]])
        inertia = rotations[k] @ brace.ring_inertia[k - 1] @ rotations[k].T
        rings += 0.5 * brace.ring_mass[k - 1] * vel[k] @ vel[k] + 0.5 * w @ inertia @ w
    _, feat_dot = jax.jvp(lambda x: _leg_features(brace, x), (q,), (qd,))
    leg_inertia = brace.cylinder_inertia + brace.piston_inertia
    legs = 0.5 * jnp.sum(
        brace.cylinder_mass * jnp.sum(feat_dot[0] ** 2, -1)
        + brace.piston_mass * jnp.sum(feat_dot[1] ** 2, -1)
        + leg_inertia * jnp.sum(feat_dot[2] ** 2, -1)
    )
    return rings + legs


def mass_matrix_derivative(brace: Brace, q):
    """(18, 18, 18) dM[i, j, k] = d M_ij / d q_k."""
    return jax.jacfwd(mass_matrix, argnums=1)(brace, q)


def coriolis_matrix(brace: Brace, q, qd):
    """(18, 18) Coriolis/centrifugal matrix C(q, qd) from the Christoffel symbols of M.

    C_ij = sum_k 1/2 (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i) qd_k, which makes
    dM/dt - 2C skew-symmetric. Slow (a third derivative); for C qd use coriolis_forces.
    """
    dm = mass_matrix_derivative(brace, q)
    return 0.5 * (
        jnp.einsum("ijk,k->ij", dm, qd)
        + jnp.einsum("ikj,k->ij", dm, qd)
        - jnp.einsum("jki,k->ij", dm, qd)
    )
