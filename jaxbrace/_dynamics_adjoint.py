"""The reverse-mode adjoint of `brace_terms`, written out.

Given the cotangents (M_bar, b_bar, J_bar, l_bar) of `brace_terms`' outputs, returns those
of q and qd, stage by stage in the reverse order of the forward pass
(`_dynamics._brace_terms_forward`, whose intermediates it reuses): the assembly over the
rings (blocks read out of the matrix cotangents, no pads), the legs' 6 x 6 blocks
(`_pair_blocks_cotangents`), the point forces and leg-direction rows, the rings' inertia,
the per-leg kinematics (`_leg_kinematics_cotangents`), the joint points' motion and the
rings' rotations. Every bilinear step uses the same identities, for vectors and 3 x 3
matrices:
    d<a x b, c> = <da, b x c> + <db, c x a>,     <C, skew(y)> = y . vex(C),
    d<C, A X B> = <dX, A^T C B^T> + <dA, C (X B)^T> + <dB, (A X)^T C>.

Why written out: JAX's transposes of brace_terms' stacks, slices and broadcasts ran as ~190
small XLA kernels per backward step (pads, concatenates, reductions over the (3, 6, 3) leg
arrays), 41 % of the NPIC gradient's time. Two XLA CPU habits shape the code here:
  * a fusion computes each output element on its own, recomputing whatever it fused, so an
    elementwise chain consumed by a reduction over the legs is evaluated once per output
    element. The ring-level 3 x 3 contractions are therefore written as reductions
    (`_mv`, `_mm`: a reduction's output is materialised), and the rotations' cotangent is
    a dot (`_outer_sum`), which reads its materialised operands once;
  * `lax.optimization_barrier` does not stop fusion on CPU (it is removed before fusion),
    and a sum over a stacked axis is rewritten into adds (the same operations, bit for bit).
The tests (tests/test_dynamics_adjoint.py) check every output cotangent against JAX's own
reverse mode of the same function to ~1e-15 relative.
"""

import jax
import jax.numpy as jnp

from ._linalg import cross_unrolled as _cross
from ._linalg import outer as _outer


def _t(m):
    return jnp.swapaxes(m, -1, -2)


def _mv(a, x):
    """(..., 3, 3) @ (..., 3) as one reduction (see the module docstring)."""
    return jnp.sum(a * x[..., None, :], axis=-1)


def _mm(a, b):
    """(..., 3, 3) @ (..., 3, 3) as one reduction."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def _outer_sum(u, v):
    """sum over the legs (axis 1) of u v^T: (n, 6, 3), (n, 6, 3) -> (n, 3, 3), as a dot."""
    return jnp.einsum("nia,nib->nab", u, v)


def _dot(u, v):
    return jnp.sum(u * v, axis=-1)


def _trace(m):
    return m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]


def _vex(m):
    """(..., 3, 3) -> (..., 3), with <m, skew(y)> = y . vex(m)."""
    return jnp.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                      m[..., 1, 0] - m[..., 0, 1]], axis=-1)


def _pair_blocks_cotangents(blocks_bar, moments, alpha, beta, arm_x, arm_y, s, jl_x, jl_y):
    """Cotangents of (alpha, beta (n, 6); arm_x, arm_y, s (n, 6, 3); jl_x, jl_y (n, 3, 3)) of
    `_dynamics._leg_pair_blocks` for the output cotangent blocks_bar (n, 6, 6).

    Per leg the moments are tl = a I + b s s^T, tr = -a skew(y) + b s m_y^T,
    bl = a skew(x) + b m_x s^T, br = a ((x . y) I - y x^T) + b m_x m_y^T (m = arm x s)."""
    _, tr, bl, br = moments
    g11, g12 = blocks_bar[:, :3, :3], blocks_bar[:, :3, 3:]
    g21, g22 = blocks_bar[:, 3:, :3], blocks_bar[:, 3:, 3:]
    jx_g22 = _mm(jl_x, g22)
    # cotangents of the summed moments, and of the left Jacobians
    c_tl, c_tr, c_bl, c_br = g11, _mm(g12, _t(jl_y)), _mm(jl_x, g21), _mm(jx_g22, _t(jl_y))
    jl_x_bar = _mm(bl, _t(g21)) + _mm(_mm(br, jl_y), _t(g22))
    jl_y_bar = _mm(_t(tr), g12) + _mm(_t(br), jx_g22)
    # per leg (each moment's cotangent is the same for the 6 legs it sums)
    c_tl, c_tr, c_bl, c_br = (c[:, None] for c in (c_tl, c_tr, c_bl, c_br))
    m_x, m_y = _cross(arm_x, s), _cross(arm_y, s)
    a, b = alpha[..., None], beta[..., None]
    vex_tr, vex_bl, trace_br = _vex(c_tr), _vex(c_bl), _trace(c_br)[..., None]
    br_x, br_my = _mv(c_br, arm_x), _mv(c_br, m_y)
    br_t_y, br_t_mx = _mv(_t(c_br), arm_y), _mv(_t(c_br), m_x)
    tl_s, bl_s, tr_my = _mv(c_tl, s), _mv(c_bl, s), _mv(c_tr, m_y)
    alpha_bar = (_trace(c_tl) - _dot(arm_y, vex_tr) + _dot(arm_x, vex_bl)
                 + _dot(arm_x, arm_y) * trace_br[..., 0] - _dot(arm_y, br_x))
    beta_bar = _dot(s, tl_s) + _dot(s, tr_my) + _dot(m_x, bl_s) + _dot(m_x, br_my)
    m_x_bar = b * (bl_s + br_my)
    m_y_bar = b * (_mv(_t(c_tr), s) + br_t_mx)
    arm_x_bar = a * (vex_bl + trace_br * arm_y - br_t_y) + _cross(s, m_x_bar)
    arm_y_bar = a * (-vex_tr + trace_br * arm_x - br_x) + _cross(s, m_y_bar)
    s_bar = (b * (tl_s + _mv(_t(c_tl), s) + tr_my + _mv(_t(c_bl), m_x))
             + _cross(m_x_bar, arm_x) + _cross(m_y_bar, arm_y))
    return alpha_bar, beta_bar, arm_x_bar, arm_y_bar, s_bar, jl_x_bar, jl_y_bar


def _force_load_cotangents(load_bar, moment_sum, force, arm, jl):
    """Cotangents of (force, arm (n, 6, 3), jl (n, 3, 3)) of `_dynamics._point_force_load`
    ([sum f; J^T sum arm x f], moment_sum = sum arm x f (n, 3)) for load_bar (n, 6)."""
    moment_bar = _mv(jl, load_bar[:, 3:])[:, None]
    return (load_bar[:, None, :3] + _cross(moment_bar, arm), _cross(force, moment_bar),
            _outer(moment_sum, load_bar[:, 3:]))


def _direction_rows_cotangents(rows_bar, s, arm, jl):
    """Cotangents of (s, arm (n, 6, 3), jl (n, 3, 3)) of `_dynamics._point_direction_rows`
    (rows [s; J^T (arm x s)]) for rows_bar (n, 6, 6)."""
    moment_bar = _mv(jl[:, None], rows_bar[..., 3:])
    jl_bar = jnp.sum(_outer(_cross(arm, s), rows_bar[..., 3:]), axis=1)
    return rows_bar[..., :3] + _cross(moment_bar, arm), _cross(s, moment_bar), jl_bar


def _ring_inertia_cotangents(mass_bar, bias_bar, saved, jl, ring_inertia):
    """Cotangents of (rot, jl, omega, alpha) of the rings' J^T I_w J (mass_bar (3, 3, 3)) and
    J^T (I_w alpha + w x I_w w) (bias_bar (3, 3)), I_w = R I R^T."""
    rot, omega, alpha = saved["rot"], saved["omega"], saved["alpha"]
    inertia_w, i_w, moment = saved["inertia_w"], saved["i_w"], saved["moment"]
    moment_bar = _mv(jl, bias_bar)
    jl_bar = _mm(_mm(inertia_w, jl), mass_bar + _t(mass_bar)) + _outer(moment, bias_bar)
    i_w_bar = _cross(moment_bar, omega)
    inertia_w_bar = _mm(_mm(jl, mass_bar), _t(jl)) + _outer(moment_bar, alpha) + _outer(i_w_bar, omega)
    omega_bar = _cross(i_w, moment_bar) + _mv(inertia_w, i_w_bar)
    alpha_bar = _mv(inertia_w, moment_bar)
    rot_bar = _mm(_mm(inertia_w_bar, rot), _t(ring_inertia)) + _mm(_mm(_t(inertia_w_bar), rot), ring_inertia)
    return rot_bar, jl_bar, omega_bar, alpha_bar


def _leg_kinematics_cotangents(brace, saved, outputs_bar, weights_pullback):
    """Cotangents of (d, dd, a_a, a_b) (18, 3) of `_dynamics._leg_kinematics` for those of
    its outputs (lengths, s, g_a, g_b, w_aa, w_bb, w_ab)."""
    length_bar, s_bar, g_a_bar, g_b_bar = outputs_bar[:4]
    s, inv_l, dd, ddd = saved["s"], saved["inv_l"], saved["dd"], saved["ddd"]
    l_dot, s_dot, l_ddot, load = saved["l_dot"], saved["s_dot"], saved["l_ddot"], saved["load"]
    c1, c2 = brace.cylinder_com[:, None], brace.piston_com[:, None]
    m_c, m_p = brace.cylinder_mass[:, None], brace.piston_mass[:, None]
    leg_inertia = (brace.cylinder_inertia + brace.piston_inertia)[:, None]

    def dot(u, v):
        return jnp.sum(u * v, axis=-1, keepdims=True)

    # g_a = f_c - shear, g_b = f_p + shear, shear = P load, load = (c1 f_c - c2 f_p + f_s) / l
    shear_bar = g_b_bar - g_a_bar
    s_shear_bar = dot(s, shear_bar)
    load_bar = shear_bar - s * s_shear_bar
    f_c_bar = g_a_bar + inv_l * c1 * load_bar
    f_p_bar = g_b_bar - inv_l * c2 * load_bar
    # f_c = m_c (a_a + c1 s'' - g), f_p = m_p (a_b - c2 s'' - g), f_s = I_l s''
    s_ddot_bar = m_c * c1 * f_c_bar - m_p * c2 * f_p_bar + leg_inertia * inv_l * load_bar
    # s'' = (d''' - 2 s' l' - s l'') / l, with d''' = a_b - a_a, l'' = s' . d' + s . d'''
    u = s_ddot_bar * inv_l
    l_ddot_bar = -dot(s, u)
    s_dot_bar = -2.0 * l_dot * u + l_ddot_bar * dd
    ddd_bar = u + l_ddot_bar * s
    # s' = (d' - s l') / l, l' = s . d'
    v = s_dot_bar * inv_l
    l_dot_bar = -2.0 * dot(s_dot, u) - dot(s, v)
    dd_bar = l_ddot_bar * s_dot + v + l_dot_bar * s
    aa_bar = m_c * f_c_bar - ddd_bar
    ab_bar = m_p * f_p_bar + ddd_bar
    # k = 1 / l multiplies load, s'' and s' (each the product of k with what it saved divided by
    # k) and enters the weights
    inv_l_bar = (dot(c1 * saved["force_cyl"] - c2 * saved["force_pis"] + saved["force_dir"], load_bar)
                 + dot(saved["s_ddot"], s_ddot_bar) / inv_l + dot(s_dot, s_dot_bar) / inv_l
                 + weights_pullback(tuple(outputs_bar[4:]))[0][:, None])
    s_bar = (s_bar - dot(s, load) * shear_bar - s_shear_bar * load - l_ddot * u + l_ddot_bar * ddd
             - l_dot * v + l_dot_bar * dd)
    # s = d / l, l = |d|
    length_total_bar = length_bar[:, None] - inv_l * inv_l * (inv_l_bar + dot(saved["d"], s_bar))
    d_bar = inv_l * s_bar + length_total_bar * s
    return d_bar, dd_bar, aa_bar, ab_bar


def _point_motion_cotangents(x_bar, v_bar, acc_bar, arm_bar, arm, omega, alpha, points):
    """Cotangents of (rot, pos, vel, omega, alpha) (n, ...) of a ring's joint points
    x = p + R r, v = vel + w x R r, acc = alpha x R r + w x (w x R r) (all (n, 6, 3)), given
    theirs and arm_bar, the cotangent of arm = R r through the other terms."""
    w, al = omega[:, None], alpha[:, None]
    w_arm = _cross(w, arm)
    w_arm_bar = _cross(acc_bar, w)
    omega_bar = jnp.sum(_cross(arm, v_bar) + _cross(w_arm, acc_bar) + _cross(arm, w_arm_bar), axis=1)
    alpha_bar = jnp.sum(_cross(arm, acc_bar), axis=1)
    arm_total = arm_bar + x_bar + _cross(v_bar, w) + _cross(acc_bar, al) + _cross(w_arm_bar, w)
    rot_bar = _outer_sum(arm_total, points)
    return rot_bar, jnp.sum(x_bar, axis=1), jnp.sum(v_bar, axis=1), omega_bar, alpha_bar


def brace_terms_cotangents(brace, saved, terms_bar, leg_weights):
    """(q_bar, qd_bar) (18,) for the cotangents terms_bar (a BraceTerms) of
    `_dynamics.brace_terms`, from the intermediates `saved` of `_brace_terms_forward`.
    saved["ring_pullback"]: the VJP of `_dynamics._ring_kinematics`; leg_weights: 1 / l ->
    `_dynamics._leg_weights` (their cotangents by JAX: elementwise, ring-level)."""
    arm_a, arm_b = saved["arm_a"], saved["arm_b"]
    pairs, moments = saved["pairs"], saved["moments"]
    jl = pairs["top"][5]

    def block(m, i, j):
        return m[6 * i:6 * i + 6, 6 * j:6 * j + 6]

    # Assembly (M = sym(blocks), rows of J per SGP) read backwards.
    mass_bar = 0.5 * (terms_bar.mass + terms_bar.mass.T)
    diag_bar = jnp.stack([block(mass_bar, i, i) for i in range(3)])
    off_bar = 2.0 * jnp.stack([block(mass_bar, i, i + 1) for i in range(2)])
    bias_bar = terms_bar.bias.reshape(3, 6)
    top_rows_bar = jnp.stack([block(terms_bar.jacobian, i, i) for i in range(3)])
    base_rows_bar = -jnp.stack([block(terms_bar.jacobian, i + 1, i) for i in range(2)])

    top, base, off = (_pair_blocks_cotangents(blocks_bar, moments[k], *pairs[k])
                      for k, blocks_bar in (("top", diag_bar), ("base", diag_bar[:2]), ("off", off_bar)))
    g_b_bar, arm_b_load, jl_load_top = _force_load_cotangents(
        bias_bar, saved["top_moment"], saved["g_b"], arm_b, jl)
    g_a_bar, arm_a_load, jl_load_base = _force_load_cotangents(
        bias_bar[:2], saved["base_moment"], saved["g_a"][1:], arm_a[1:], jl[:2])
    s3 = pairs["top"][4]
    s_rows_top, arm_b_rows, jl_rows_top = _direction_rows_cotangents(top_rows_bar, s3, arm_b, jl)
    s_rows_base, arm_a_rows, jl_rows_base = _direction_rows_cotangents(
        base_rows_bar, s3[1:], arm_a[1:], jl[:2])

    def from_sgp_1(x):  # SGP 2, 3 -> all three (SGP 1's base is the fixed ring A)
        return jnp.concatenate([jnp.zeros_like(x[:1]), x])

    def to_rings(top_side, base_side):  # ring k is the top of SGP k, the base of SGP k + 1
        return top_side + jnp.concatenate([base_side, jnp.zeros_like(base_side[:1])])

    legs_bar = (
        terms_bar.lengths,
        (top[4] + s_rows_top + from_sgp_1(base[4] + off[4] + s_rows_base)).reshape(18, 3),
        from_sgp_1(g_a_bar).reshape(18, 3),
        g_b_bar.reshape(18, 3),
        from_sgp_1(base[0] - base[1]).reshape(18),  # alpha = m_c + w_aa, beta = -w_aa
        (top[0] - top[1]).reshape(18),
        from_sgp_1(off[0] - off[1]).reshape(18),
    )
    _, weights_pullback = jax.vjp(leg_weights, saved["legs"]["inv_l"][:, 0])
    d_bar, dd_bar, aa_bar, ab_bar = (x.reshape(3, 6, 3) for x in _leg_kinematics_cotangents(
        brace, saved["legs"], legs_bar, weights_pullback))

    omega, alpha = saved["omega"], saved["alpha"]
    top_side = _point_motion_cotangents(
        d_bar, dd_bar, ab_bar, top[2] + top[3] + arm_b_load + arm_b_rows + from_sgp_1(off[3]),
        arm_b, omega, alpha, brace.upper_points)
    base_side = _point_motion_cotangents(
        -d_bar[1:], -dd_bar[1:], aa_bar[1:], base[2] + base[3] + off[2] + arm_a_load + arm_a_rows,
        arm_a[1:], omega[:2], alpha[:2], brace.lower_points[1:])
    rot_bar, pos_bar, vel_bar, omega_bar, alpha_bar = (to_rings(t, b) for t, b in zip(top_side, base_side))
    jl_bar = to_rings(top[5] + top[6] + from_sgp_1(off[6]) + jl_load_top + jl_rows_top,
                      base[5] + base[6] + off[5] + jl_load_base + jl_rows_base)
    rings = _ring_inertia_cotangents(diag_bar[:, 3:, 3:], bias_bar[:, 3:], saved, jl, brace.ring_inertia)
    theta_bar, theta_dot_bar = saved["ring_pullback"](
        (rot_bar + rings[0], jl_bar + rings[1], omega_bar + rings[2], alpha_bar + rings[3]))
    q_bar = jnp.concatenate([pos_bar, theta_bar], axis=-1).reshape(18)
    qd_bar = jnp.concatenate([vel_bar, theta_dot_bar], axis=-1).reshape(18)
    return q_bar, qd_bar
