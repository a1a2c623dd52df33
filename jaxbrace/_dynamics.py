"""Lagrangian dynamics of the brace: 3 rings plus 36 limb bodies (18 cylinders, 18 pistons).

The kinetic energy is written once, in `kinetic_energy`, as a sum over rigid bodies:

    T = sum_rings  1/2 m |dp/dt|^2 + 1/2 w^T R I R^T w,    w = left_jacobian(theta) dtheta/dt
      + sum_legs   1/2 m_c |dx_c/dt|^2 + 1/2 m_p |dx_p/dt|^2 + 1/2 (I_c + I_p) |ds/dt|^2

(x_c = a + c_1 s, x_p = b - c_2 s, s the leg's unit vector). It is exact for the stated
model and does not use the paper's closed-form limb equations (5)-(20), which are
garbled. A leg's spin about its own axis is a passive degree of freedom that nothing
couples to, so it is left out: the leg's angular velocity is s x ds/dt and only the
transverse inertia (Table 2's I_c1, I_c2 yy = zz entries) enters.

`mass_matrix`, `coriolis_forces` and `gravity_forces` use the same energy through body
Jacobians (forward mode): M = sum w J^T J and C qd = sum w J^T (dJ/dt qd) (+ the
gyroscopic term of the rings). `brace_terms`, the rollout's hot path, writes each leg's
energy over the velocities of its two joint points instead (`_leg_weights`), which sums
the legs as 3 x 3 moments before any product with a ring's Jacobian: half the flops.
`coriolis_matrix` builds C from the Christoffel symbols of M by autodiff; the tests
check that these routes, and the Euler-Lagrange equations of `kinetic_energy`, agree.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.ad_checkpoint import checkpoint_name

from ._kinematics import leg_geometry, ring_poses
from ._layout_hints import reread
from ._dynamics_adjoint import brace_terms_cotangents
from ._linalg import contraction_tangents_on, cross_unrolled, mm, mv, outer, reverse_mode_variant, with_cotangents
from ._one_kernel import zero_cotangent
from ._rotation import left_jacobian, rotation_matrix, skew
from ._types import Brace

_LOWER_RIGHT_3X3 = np.pad(np.ones((3, 3), bool), ((3, 0), (3, 0)))  # a ring block's rotational part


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


class BraceTerms(NamedTuple):
    """Every state-dependent term of the brace at (q, qd), from one pass over the geometry."""

    mass: jax.Array  # (18, 18) M(q)
    bias: jax.Array  # (18,) C(q, qd) qd + G(q)
    jacobian: jax.Array  # (18, 18) J = d leg_lengths / dq
    lengths: jax.Array  # (18,) leg lengths (m)


# a x b; in contraction_tangents() (reverse mode), with its cotangents as cross products:
# d/da <a x b, c> = b x c, d/db <a x b, c> = c x a. On the 2000-step NPIC gradient (remat,
# 2 cores, alternating in one process, 15 pairs) the backward step 382 -> 314 XLA operations
# (dots 59 -> 21), the gradient 0.81x the time (3.8 -> 3.1 forward rollouts; vmapped over 16
# patients 0.91x; `jaxbrace bench`: 4.87 -> 3.48x), bit for bit the same gradient. (As a multiply-and-sum with skew(b)
# instead: 0.97x; `mv` in the same custom-cotangent form: 1.07x, `mm`: 1.06x, vmapped 1.14x.)
_cross = reverse_mode_variant(cross_unrolled, with_cotangents(
    cross_unrolled, cross_unrolled, lambda a, ct: cross_unrolled(ct, a)))  # b x ct, ct x a


def _leg_weights(brace: Brace, inv_length):
    """Per-leg coefficients (18,) w_aa, w_bb, w_ab of the legs' kinetic-energy weight W.

    With kappa = 1 / l and Q = I - s s^T, the cylinder's velocity is
    (I - c1 kappa Q) v_a + c1 kappa Q v_b, the piston's c2 kappa Q v_a + (I - c2 kappa Q) v_b
    and s' = kappa Q (v_b - v_a); summing m_c |.|^2, m_p |.|^2 and I_l |s'|^2 with Q^2 = Q:
      W_aa = m_c I + w_aa Q,  W_bb = m_p I + w_bb Q,  W_ab = W_ba = w_ab Q.
    """
    c1, c2, k = brace.cylinder_com, brace.piston_com, inv_length
    m_c, m_p = brace.cylinder_mass, brace.piston_mass
    i_l = brace.cylinder_inertia + brace.piston_inertia
    c1k, c2k, k2 = c1 * k, c2 * k, k * k
    w_aa = m_c * (c1k * c1k - 2.0 * c1k) + m_p * c2k * c2k + i_l * k2
    w_bb = m_c * c1k * c1k + m_p * (c2k * c2k - 2.0 * c2k) + i_l * k2
    w_ab = m_c * (c1k - c1k * c1k) + m_p * (c2k - c2k * c2k) - i_l * k2
    return w_aa, w_bb, w_ab


def _leg_pair_blocks(alpha, beta, arm_x, arm_y, s, jl_x, jl_y):
    """Sum over each platform's 6 legs of jx^T (alpha I + beta s s^T) jy, (n, 6, 6).

    jx = [I, -skew(arm_x) J_l,x] (3 x 6) maps the 6 coordinates of the ring that carries
    point x of a leg to the point's velocity (the arm rotates with the ring). Written out,
    with m = arm x s, the leg's term is
      [[alpha I + beta s s^T,                  (-alpha skew(arm_y) + beta s m_y^T) J_y],
       [J_x^T (alpha skew(arm_x) + beta m_x s^T),
        J_x^T (alpha ((arm_x . arm_y) I - arm_y arm_x^T) + beta m_x m_y^T) J_y]],
    so the legs are summed as four 3 x 3 moments (one reduction) before any product with J_l.
    Args: alpha, beta (n, 6); arm_x, arm_y, s (n, 6, 3); jl_x, jl_y (n, 3, 3).
    """
    return _blocks_of_moments(_leg_pair_moments(alpha, beta, arm_x, arm_y, s), jl_x, jl_y)


def _leg_pair_moments(alpha, beta, arm_x, arm_y, s):
    """The four 3 x 3 moments (tl, tr, bl, br), each (n, 3, 3), of `_leg_pair_blocks`."""
    eye = jnp.eye(3, dtype=s.dtype)
    m_x, m_y = reread(_cross(arm_x, s)), reread(_cross(arm_y, s))
    a, b = alpha[..., None, None], beta[..., None, None]
    dot = jnp.sum(arm_x * arm_y, axis=-1)[..., None, None]
    per_leg = jnp.stack([
        a * eye + b * outer(s, s),
        -a * skew(arm_y) + b * outer(s, m_y),
        a * skew(arm_x) + b * outer(m_x, s),
        a * (dot * eye - outer(arm_y, arm_x)) + b * outer(m_x, m_y),
    ], axis=2)  # (n, 6 legs, 4, 3, 3)
    return tuple(jnp.moveaxis(jnp.sum(per_leg, axis=1), 1, 0))


def _blocks_of_moments(moments, jl_x, jl_y):
    """(n, 6, 6) [[tl, tr J_y], [J_x^T bl, J_x^T br J_y]] from the moments of `_leg_pair_moments`."""
    tl, tr, bl, br = moments
    jl_x_t = jnp.swapaxes(jl_x, -1, -2)
    return jnp.concatenate([
        jnp.concatenate([tl, mm(tr, jl_y)], axis=-1),
        jnp.concatenate([mm(jl_x_t, bl), mm(mm(jl_x_t, br), jl_y)], axis=-1),
    ], axis=-2)


def _point_force_load(force, arm, jl):
    """Generalised force (n, 6) on each ring of point forces (n, 6, 3) at its arms (n, 6, 3):
    sum over the legs of jx^T f = [sum f; J_l^T sum arm x f]; and sum arm x f (n, 3)."""
    force = reread(force)  # read by the sum and by the cross product
    total, moment = jnp.moveaxis(jnp.sum(jnp.stack([force, _cross(arm, force)], axis=2), axis=1), 1, 0)
    return jnp.concatenate([total, mv(jnp.swapaxes(jl, -1, -2), moment)], axis=-1), moment


def _point_direction_rows(s, arm, jl):
    """(n, 6, 6) rows jx^T s = [s; J_l^T (arm x s)] of the leg directions (n, 6, 3)."""
    moment = _cross(arm, s)
    return jnp.concatenate([s, mv(jnp.swapaxes(jl, -1, -2)[:, None], moment)], axis=-1)


def brace_terms(brace: Brace, q, qd) -> BraceTerms:
    """M(q), C(q, qd) qd + G(q), J(q) and the leg lengths in one pass (the rollout's hot path).

    The same model as `mass_matrix`, `coriolis_forces`, `gravity_forces`, `jacobian` and
    `leg_lengths` (tests/test_dynamics.py checks them against each other to ~1e-13), but
    the leg geometry and the ring velocities are computed once and shared, the limbs enter
    through their joint points (`_leg_weights`, `_leg_pair_blocks`, `_point_force_load`)
    instead of 36 body Jacobians, and C qd comes from the closed-form velocity-product
    accelerations instead of a second-order jvp:

      joint point p = c + R r:   v = dc/dt + w x R r,   a_bias = alpha x R r + w x (w x R r),
                                 w = J_l(theta) dtheta/dt, alpha = dJ_l/dt dtheta/dt;
      leg d = b - a, l = |d|, s = d / l:
        dl/dt = s . dd/dt,  ds/dt = (dd/dt - s dl/dt) / l,
        d2l/dt2 = ds/dt . dd/dt + s . d2d/dt2,
        d2s/dt2 = (d2d/dt2 - 2 ds/dt dl/dt - s d2l/dt2) / l   (all at qdd = 0).

    Args:
      q: (18,) pose; qd: (18,) its time derivative.
    Returns:
      BraceTerms (SI units: kg, kg m, kg m^2 in M; N, N m in the bias; m in lengths).

    Inside `contraction_tangents()` (reverse mode), traced with its adjoint written out
    (`_dynamics_adjoint.brace_terms_cotangents`, a `jax.custom_vjp`: the same operations,
    rounded alike but for XLA's fusion (~1e-16); forward mode through it raises) instead of
    JAX's transposes of its stacks and slices.
    """
    return _brace_terms_reverse_or_plain(brace, q, qd)


def _ring_kinematics(thetas, theta_dot):
    """Rotations, left Jacobians J_l (3, 3, 3), w = J_l dtheta/dt and alpha = dJ_l/dt dtheta/dt
    (3, 3) of the three moving rings."""
    rot = reread(rotation_matrix(thetas))  # (3, 3, 3) rings B, C, D
    jl, jl_dot = jax.jvp(left_jacobian, (thetas,), (theta_dot,))
    jl = reread(jl)
    return rot, jl, reread(mv(jl, theta_dot)), reread(mv(jl_dot, theta_dot))


def _leg_kinematics(brace: Brace, d, dd, aa, ab):
    """Per leg (18, 3) d = b - a, its rate and the joint accelerations a_a, a_b at qdd = 0 ->
    (lengths (18,), s (18, 3), point forces g_a, g_b (18, 3) at the joints, weights
    w_aa, w_bb, w_ab (18,)), and the intermediates the adjoint reuses (a dict)."""
    ddd = ab - aa
    length = jnp.sqrt(jnp.sum(d * d, axis=-1))
    inv_l = 1.0 / length[:, None]
    s = d * inv_l
    l_dot = jnp.sum(s * dd, axis=-1, keepdims=True)
    s_dot = (dd - s * l_dot) * inv_l
    l_ddot = jnp.sum(s_dot * dd + s * ddd, axis=-1, keepdims=True)
    s_ddot = (ddd - 2.0 * s_dot * l_dot - s * l_ddot) * inv_l
    c1, c2 = brace.cylinder_com[:, None], brace.piston_com[:, None]
    gvec = brace.gravity
    leg_inertia = brace.cylinder_inertia + brace.piston_inertia
    force_cyl = brace.cylinder_mass[:, None] * (aa + c1 * s_ddot - gvec)
    force_pis = brace.piston_mass[:, None] * (ab - c2 * s_ddot - gvec)
    force_dir = leg_inertia[:, None] * s_ddot

    # The limbs through the velocities of their joint points, v_a (base) and v_b (top):
    # s' = P (v_b - v_a) with P = (I - s s^T) / l, so the cylinder moves at
    # v_a + c1 s', the piston at v_b - c2 s', and a leg's kinetic energy is
    # 1/2 [v_a; v_b]^T W [v_a; v_b] with every 3 x 3 block of W of the form
    # alpha I + beta s s^T (P^2 = P / l); see `_leg_weights`. Its generalised forces are
    # those of two point forces, g_a at a and g_b at b.
    weights = _leg_weights(brace, inv_l[:, 0])
    load = inv_l * (c1 * force_cyl - c2 * force_pis + force_dir)
    shear = load - s * jnp.sum(s * load, axis=-1, keepdims=True)  # P (c1 f_c - c2 f_p + f_s)
    saved = dict(d=d, dd=dd, ddd=ddd, inv_l=inv_l, s=s, l_dot=l_dot, s_dot=s_dot, l_ddot=l_ddot,
                 s_ddot=s_ddot, force_cyl=force_cyl, force_pis=force_pis, force_dir=force_dir, load=load)
    return (length, s, force_cyl - shear, force_pis + shear) + weights, saved


def _brace_terms_forward(brace: Brace, q, qd):
    """(BraceTerms, the intermediates of `_dynamics_adjoint.brace_terms_cotangents`)."""
    dtype = q.dtype
    q6, qd6 = q.reshape(3, 6), qd.reshape(3, 6)
    thetas, theta_dot = q6[:, 3:], qd6[:, 3:]
    rot, jl, omega, alpha = _ring_kinematics(thetas, theta_dot)
    zero3 = jnp.zeros((1, 3), dtype)

    # Bodies 0..3 (0 = fixed ring A); SGP k joins body k (base) and k + 1 (top).
    pos = jnp.concatenate([zero3, brace.ring_origins + q6[:, :3]])
    vel = jnp.concatenate([zero3, qd6[:, :3]])
    omega4 = jnp.concatenate([zero3, omega])
    alpha4 = jnp.concatenate([zero3, alpha])
    rot4 = jnp.concatenate([jnp.eye(3, dtype=dtype)[None], rot])
    arm_a = reread(mv(rot4[:3, None], brace.lower_points))  # (3, 6, 3)
    arm_b = reread(mv(rot4[1:, None], brace.upper_points))

    def point_motion(arm, k):
        w, al = omega4[k][:, None], alpha4[k][:, None]
        v = vel[k][:, None] + _cross(w, arm)
        acc = _cross(al, arm) + _cross(w, _cross(w, arm))
        return pos[k][:, None] + arm, v, acc

    a, va, aa = point_motion(arm_a, slice(0, 3))
    b, vb, ab = point_motion(arm_b, slice(1, 4))
    (length, s, g_a, g_b, w_aa, w_bb, w_ab), leg_saved = _leg_kinematics(
        brace, *(x.reshape(18, 3) for x in (b - a, vb - va, aa, ab)))
    sgp = (3, 6)
    w_aa, w_bb, w_ab = (w.reshape(sgp) for w in (w_aa, w_bb, w_ab))
    m_c, m_p = brace.cylinder_mass.reshape(sgp), brace.piston_mass.reshape(sgp)
    g_a, g_b = (x.reshape(3, 6, 3) for x in (g_a, g_b))
    s3 = s.reshape(3, 6, 3)
    jl_base, arm_a1 = jl[:2], arm_a[1:]  # SGP 2, 3: base ring B, C (SGP 1's base is ring A)
    # Each kind of 6 x 6 leg block: (alpha, beta, arm_x, arm_y, s, J_l,x, J_l,y) of _leg_pair_blocks.
    pairs = dict(
        top=(m_p + w_bb, -w_bb, arm_b, arm_b, s3, jl, jl),  # ring k, SGP k
        base=(m_c[1:] + w_aa[1:], -w_aa[1:], arm_a1, arm_a1, s3[1:], jl_base, jl_base),
        off=(w_ab[1:], -w_ab[1:], arm_a1, arm_b[1:], s3[1:], jl_base, jl[1:]),
    )
    moments = {k: _leg_pair_moments(*p[:5]) for k, p in pairs.items()}
    top, base, off = (_blocks_of_moments(moments[k], *pairs[k][5:]) for k in ("top", "base", "off"))
    top_gen, top_moment = _point_force_load(g_b, arm_b, jl)  # (3, 6)
    base_gen, base_moment = _point_force_load(g_a[1:], arm_a1, jl_base)  # (2, 6)

    # Rings: translational m, rotational J_l^T I_w J_l; bias -m g and J_l^T (I_w alpha + w x I_w w).
    gvec = brace.gravity
    inertia_w = mm(mm(rot, brace.ring_inertia), jnp.swapaxes(rot, -1, -2))
    rot_mass = mm(mm(jnp.swapaxes(jl, -1, -2), inertia_w), jl)
    i_w = mv(inertia_w, omega)
    moment = mv(inertia_w, alpha) + _cross(omega, i_w)
    ring_bias = jnp.concatenate(
        [-brace.ring_mass[:, None] * gvec, mv(jnp.swapaxes(jl, -1, -2), moment)], axis=-1)
    # m I (the brace's data) and J_l^T I_w J_l as one select of the two padded blocks: a
    # scatter into the constant part would copy it every step
    trans_mass = brace.ring_mass[:, None, None] * jnp.eye(3, dtype=dtype)
    ring_blocks = jnp.where(_LOWER_RIGHT_3X3, jnp.pad(rot_mass, ((0, 0), (3, 0), (3, 0))),
                            jnp.pad(trans_mass, ((0, 0), (0, 3), (0, 3))))

    # Assemble over q: ring i (0..2) is the top of SGP i and the base of SGP i + 1.
    z6 = jnp.zeros((6, 6), dtype)
    diag = ring_blocks + top + jnp.concatenate([base, z6[None]])
    mass = jnp.block([
        [diag[0], off[0], z6],
        [off[0].T, diag[1], off[1]],
        [z6, off[1].T, diag[2]],
    ])
    mass = 0.5 * (mass + mass.T)
    bias = (ring_bias + top_gen + jnp.concatenate([base_gen, jnp.zeros((1, 6), dtype)])).reshape(18)
    # dl/dq: leg l's row is [-u_a, u_b] over [base ring, top ring], u = [s; J_l^T (arm x s)].
    jj = _point_direction_rows(s3, arm_b, jl)  # (3, 6, 6) SGP k over its top ring
    jsub = -_point_direction_rows(s3[1:], arm_a1, jl_base)  # SGP k+1 over its base ring k
    jacobian = jnp.block([
        [jj[0], z6, z6],
        [jsub[0], jj[1], z6],
        [z6, jsub[1], jj[2]],
    ])
    terms = BraceTerms(mass=mass, bias=bias, jacobian=jacobian, lengths=length)
    saved = dict(thetas=thetas, theta_dot=theta_dot, omega=omega, alpha=alpha, rot=rot,
                 arm_a=arm_a, arm_b=arm_b, g_a=g_a, g_b=g_b, legs=leg_saved, pairs=pairs,
                 moments=moments, top_moment=top_moment, base_moment=base_moment,
                 inertia_w=inertia_w, i_w=i_w, moment=moment)
    return terms, saved


def _brace_terms_values(brace: Brace, q, qd) -> BraceTerms:
    """brace_terms' values: JAX's transposes outside contraction_tangents(), the written-out
    adjoint (as `_brace_terms_reverse`) inside."""
    return _brace_terms_forward(brace, q, qd)[0]


_brace_terms_reverse = jax.custom_vjp(_brace_terms_values)


def _primal_values(brace, q, qd):
    """(brace, q, qd, () if the brace is differentiated else None) of a custom_vjp forward
    rule's arguments (symbolic_zeros=True: every leaf arrives as a CustomVJPPrimal, its value
    and whether it is differentiated; the last item tells the backward pass by the
    residuals' structure)."""
    brace_perturbed = any(leaf.perturbed for leaf in jax.tree.leaves(brace, is_leaf=_is_primal))
    brace, q, qd = jax.tree.map(lambda leaf: leaf.value, (brace, q, qd), is_leaf=_is_primal)
    return brace, q, qd, () if brace_perturbed else None


def _forward_with_intermediates(brace, q, qd):
    """(BraceTerms, the intermediates of `brace_terms_cotangents`, the rings' pullback included)."""
    terms, saved = _brace_terms_forward(brace, q, qd)
    # the rings' kinematics linearised here, with the forward pass (XLA merges the two evaluations)
    saved["ring_pullback"] = jax.vjp(_ring_kinematics, saved["thetas"], saved["theta_dot"])[1]
    return terms, saved


def _brace_terms_reverse_fwd(brace, q, qd):
    brace, q, qd, brace_perturbed = _primal_values(brace, q, qd)
    terms, saved = _forward_with_intermediates(brace, q, qd)
    return terms, (brace, q, qd, saved, brace_perturbed)


def _instantiated(cotangents):
    """Cotangents with each symbolic zero (an output nothing depends on) as an array of zeros."""
    symbolic = lambda c: isinstance(c, jax.custom_derivatives.SymbolicZero)  # noqa: E731
    return jax.tree.map(lambda c: zero_cotangent(c) if symbolic(c) else c, cotangents, is_leaf=symbolic)


def _is_primal(leaf):
    return isinstance(leaf, jax.custom_derivatives.CustomVJPPrimal)


def _brace_terms_reverse_bwd(residuals, cotangents):
    brace, q, qd, saved, brace_perturbed = residuals
    cotangents = _instantiated(cotangents)
    q_bar, qd_bar = brace_terms_cotangents(
        brace, saved, cotangents, lambda inv_l: _leg_weights(brace, inv_l))
    return _with_brace_cotangent(brace_perturbed, brace, q, qd, cotangents, q_bar, qd_bar)


def _with_brace_cotangent(brace_perturbed, brace, q, qd, cotangents, q_bar, qd_bar):
    """The backward rules' result: (brace_bar or None, q_bar, qd_bar)."""
    if brace_perturbed is None:  # the rollouts' gradients (wrt gains, torso, ...): no brace cotangent
        return None, q_bar, qd_bar
    # The brace's own cotangent by JAX's transposes. Traced only where the brace is
    # differentiated: tracing it (and XLA dropping it again) was ~2 s of the 2000-step NPIC
    # gradient's 7-9 s trace and lowering.
    _, brace_pullback = jax.vjp(lambda b: _brace_terms_values(b, q, qd), brace)
    return brace_pullback(cotangents)[0], q_bar, qd_bar


_brace_terms_reverse.defvjp(_brace_terms_reverse_fwd, _brace_terms_reverse_bwd, symbolic_zeros=True)


_brace_terms_reverse_or_plain = reverse_mode_variant(_brace_terms_values, _brace_terms_reverse)
