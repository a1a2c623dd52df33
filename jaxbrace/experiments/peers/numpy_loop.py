"""The closed loop of `jb.simulate` in plain NumPy, one Python-level step at a time.

What a researcher writes first: the same equations as the JAX model (rings plus limb
bodies, Eq. (1); IDC, PIC, PIC with force tracking and NPIC with RLS; semi-implicit Euler
plant; zero-order hold of tau over dt), written leg by leg and ring by ring with small
NumPy arrays and `np.linalg.solve`. It is also the source of the Numba peer
(`numba_loop.py` compiles these very functions with `numba.njit`), so it sticks to the
NumPy subset Numba compiles: no einsum, 1-D/2-D products, explicit loops, tuples of
arrays for the parameters.

Not covered (the benchmark does not need them): force noise (asserted zero), the RK4
plant, divergence freezing and the status bookkeeping. `tests/test_bench_peers.py` checks
that it reproduces `jb.simulate` to 1e-9 over a few hundred steps.

Units: SI throughout (m, rad, kg, N, s); q (18,) rings B, C, D x [displacement, rotation
vector], qd = dq/dt, as in jaxbrace/_types.py.
"""

import numpy as np

CONTROLLER_CODES = {"idc": 0, "pic": 1, "pic_force": 2, "npic": 3}
_SMALL_ANGLE_SQ = 1e-4  # as jaxbrace/_rotation.py


def _cross(a, b):
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


def _skew(v):
    k = np.zeros((3, 3))
    k[0, 1], k[0, 2] = -v[2], v[1]
    k[1, 0], k[1, 2] = v[2], -v[0]
    k[2, 0], k[2, 1] = -v[1], v[0]
    return k


def _rodrigues(x):
    """A, B, C of jaxbrace/_rotation.py at x = |theta|^2 and dB/dx, dC/dx."""
    if x < _SMALL_ANGLE_SQ:
        a = 1.0 - x / 6.0 + x**2 / 120.0 - x**3 / 5040.0
        b = 0.5 - x / 24.0 + x**2 / 720.0 - x**3 / 40320.0
        c = 1.0 / 6.0 - x / 120.0 + x**2 / 5040.0 - x**3 / 362880.0
        db = -1.0 / 24.0 + 2.0 * x / 720.0 - 3.0 * x**2 / 40320.0
        dc = -1.0 / 120.0 + 2.0 * x / 5040.0 - 3.0 * x**2 / 362880.0
        return a, b, c, db, dc
    t = np.sqrt(x)
    st, ct = np.sin(t), np.cos(t)
    a = st / t
    b = (1.0 - ct) / x
    c = (t - st) / (x * t)
    db = (0.5 * t * st - (1.0 - ct)) / (x * x)
    dc = ((1.0 - ct) * t - 3.0 * (t - st)) / (2.0 * x * x * t)
    return a, b, c, db, dc


def ring_rotation(theta, theta_dot):
    """R (3, 3), left Jacobian J_l (3, 3) and dJ_l/dt (3, 3) of one ring."""
    x = theta @ theta
    a, b, c, db, dc = _rodrigues(x)
    k = _skew(theta)
    k2 = k @ k
    eye = np.eye(3)
    rot = eye + a * k + b * k2
    jl = eye + b * k + c * k2
    x_dot = 2.0 * (theta @ theta_dot)
    kd = _skew(theta_dot)
    jl_dot = db * x_dot * k + b * kd + dc * x_dot * k2 + c * (kd @ k + k @ kd)
    return rot, jl, jl_dot


def brace_terms(brace, q, qd):
    """M (18, 18), C qd + G (18,), J (18, 18) and leg lengths (18,) at (q, qd).

    brace: tuple (lower_points (3, 6, 3), upper_points (3, 6, 3), ring_origins (3, 3),
    ring_mass (3,), ring_inertia (3, 3, 3), cylinder_mass, cylinder_com, cylinder_inertia,
    piston_mass, piston_com, piston_inertia (18,) each, gravity (3,)).
    """
    (lower, upper, origins, ring_mass, ring_inertia, cyl_m, cyl_c, cyl_i,
     pis_m, pis_c, pis_i, gravity) = brace
    mass = np.zeros((18, 18))
    bias = np.zeros(18)
    jac = np.zeros((18, 18))
    lengths = np.zeros(18)
    eye = np.eye(3)
    # bodies 0..3 (0 = fixed ring A)
    pos = np.zeros((4, 3))
    vel = np.zeros((4, 3))
    omega = np.zeros((4, 3))
    alpha = np.zeros((4, 3))
    rots = np.zeros((4, 3, 3))
    jls = np.zeros((4, 3, 3))
    rots[0] = eye
    for i in range(3):
        o = 6 * i
        theta, theta_dot = q[o + 3:o + 6].copy(), qd[o + 3:o + 6].copy()
        rot, jl, jl_dot = ring_rotation(theta, theta_dot)
        pos[i + 1] = origins[i] + q[o:o + 3]
        vel[i + 1] = qd[o:o + 3]
        omega[i + 1] = jl @ theta_dot
        alpha[i + 1] = jl_dot @ theta_dot
        rots[i + 1], jls[i + 1] = rot, jl
        inertia_w = rot @ ring_inertia[i] @ rot.T
        for r in range(3):
            mass[o + r, o + r] += ring_mass[i]
        mass[o + 3:o + 6, o + 3:o + 6] += jl.T @ inertia_w @ jl
        i_w = inertia_w @ omega[i + 1]
        moment = inertia_w @ alpha[i + 1] + _cross(omega[i + 1], i_w)
        bias[o:o + 3] += -ring_mass[i] * gravity
        bias[o + 3:o + 6] += jl.T @ moment
    for leg in range(18):
        k, j = leg // 6, leg % 6
        ra = rots[k] @ lower[k, j]
        rb = rots[k + 1] @ upper[k, j]
        pa, pb = pos[k] + ra, pos[k + 1] + rb
        va = vel[k] + _cross(omega[k], ra)
        vb = vel[k + 1] + _cross(omega[k + 1], rb)
        aa = _cross(alpha[k], ra) + _cross(omega[k], _cross(omega[k], ra))
        ab = _cross(alpha[k + 1], rb) + _cross(omega[k + 1], _cross(omega[k + 1], rb))
        d, dd, ddd = pb - pa, vb - va, ab - aa
        length = np.sqrt(d @ d)
        s = d / length
        l_dot = s @ dd
        s_dot = (dd - s * l_dot) / length
        l_ddot = s_dot @ dd + s @ ddd
        s_ddot = (ddd - 2.0 * s_dot * l_dot - s * l_ddot) / length
        lengths[leg] = length
        # point Jacobians over [base body (6), top body (6)]
        ja = np.zeros((3, 12))
        jb = np.zeros((3, 12))
        if k > 0:
            ja[:, :3] = eye
            ja[:, 3:6] = -_skew(ra) @ jls[k]
        jb[:, 6:9] = eye
        jb[:, 9:12] = -_skew(rb) @ jls[k + 1]
        proj = (eye - np.outer(s, s)) / length
        js = proj @ (jb - ja)
        jc = ja + cyl_c[leg] * js
        jp = jb - pis_c[leg] * js
        inertia = cyl_i[leg] + pis_i[leg]
        m12 = cyl_m[leg] * (jc.T @ jc) + pis_m[leg] * (jp.T @ jp) + inertia * (js.T @ js)
        f12 = (jc.T @ (cyl_m[leg] * (aa + cyl_c[leg] * s_ddot - gravity))
               + jp.T @ (pis_m[leg] * (ab - pis_c[leg] * s_ddot - gravity))
               + js.T @ (inertia * s_ddot))
        row = s @ (jb - ja)
        # columns 0..5 belong to ring k - 1 (absent for k = 0), 6..11 to ring k
        first = 0 if k > 0 else 6
        for a_ in range(first, 12):
            qa = 6 * (k - 1) + a_
            bias[qa] += f12[a_]
            jac[leg, qa] = row[a_]
            for b_ in range(first, 12):
                mass[qa, 6 * (k - 1) + b_] += m12[a_, b_]
    return mass, bias, jac, lengths


def cubic(displacement, move_duration, t):
    """q_d, qd_d, qdd_d (18,) of jaxbrace/_trajectory.py."""
    s = min(max(t / move_duration, 0.0), 1.0)
    moving = (t >= 0.0) and (t <= move_duration)
    shape = 3 * s**2 - 2 * s**3
    dshape = (6 * s - 6 * s**2) / move_duration if moving else 0.0
    ddshape = (6 - 12 * s) / move_duration**2 if moving else 0.0
    return shape * displacement, dshape * displacement, ddshape * displacement


def rollout(brace, torso, ctrl, scenario, n_steps):
    """The closed loop over n_steps periods from rest at the home pose.

    torso: (mass, damping, stiffness, rest_pose) each (18,).
    ctrl: (desired_mass, desired_damping, desired_stiffness, k1, k2, k3 (3,), idc_kp,
    idc_kd (18,), force_reference (3,), forgetting (), theta0 (3, 3), covariance0 (3, 3),
    covariance_max_trace (3,), force_filter_alpha ()).
    scenario: (controller code (CONTROLLER_CODES), dt, displacement (18,), move_duration,
    difference-acceleration flag (1 = "difference", 0 = "model")).
    Returns x (n, 3), force (n, 3), theta_hat (n, 3, 3), tau (n, 18), q (n, 18): per
    period, at its start (tau: the force held over it).
    """
    t_mass, t_damp, t_stiff, t_rest = torso
    (m_d, c_d, k_d, k1, k2, k3, kp, kd, f_ref, lam, theta0, cov0, cov_max, alpha) = ctrl
    kind, dt, disp, move_t, use_difference = scenario
    xi = np.array([0, 6, 12])
    q = np.zeros(18)
    qd = np.zeros(18)
    qd_prev = np.zeros(18)
    e_dot_prev = np.zeros(3)
    filtered = t_stiff * (q - t_rest)
    adm_err = np.zeros(3)
    adm_rate = np.zeros(3)
    theta = theta0.copy()
    cov = np.zeros((3, 3, 3))
    for r in range(3):
        for i in range(3):
            cov[r, i, i] = cov0[r, i]
    xs = np.zeros((n_steps, 3))
    forces = np.zeros((n_steps, 3))
    thetas = np.zeros((n_steps, 3, 3))
    taus = np.zeros((n_steps, 18))
    qs = np.zeros((n_steps, 18))
    for step in range(n_steps):
        t = step * dt
        q_d, qd_d, qdd_d = cubic(disp, move_t, t)
        qdd_prev = (qd - qd_prev) / dt
        # 1. measured wrench (low-pass filtered)
        wrench = t_mass * qdd_prev + t_damp * qd + t_stiff * (q - t_rest)
        filtered = filtered + alpha * (wrench - filtered)
        force = filtered[xi]
        # 2. regressor
        e = q_d[xi] - q[xi]
        e_dot = qd_d[xi] - qd[xi]
        if use_difference == 1:
            e_ddot = (e_dot - e_dot_prev) / dt
        else:
            e_ddot = qdd_d[xi] - qdd_prev[xi]
        # 3. RLS per ring, Eqs. (32)-(35) with the bounded covariance of jaxbrace/_rls.py
        for r in range(3):
            phi = np.array([e_ddot[r], e_dot[r], e[r]])
            p_phi = cov[r] @ phi
            gain = p_phi / (lam + phi @ p_phi)
            innovation = force[r] - phi @ theta[r]
            theta[r] = theta[r] + gain * innovation
            p = (cov[r] - np.outer(gain, p_phi)) / lam
            p = 0.5 * (p + p.T)
            scale = min(1.0, cov_max[r] / max(np.trace(p), 1e-300))
            cov[r] = p * scale
        # 4. outer loop
        q_ref, qd_ref, qdd_ref = q_d.copy(), qd_d.copy(), qdd_d.copy()
        if kind != 0:
            if kind == 1:
                force_in = force
            elif kind == 2:
                sh = min(max(t / move_t, 0.0), 1.0)
                force_in = force - f_ref * (3 * sh**2 - 2 * sh**3)
            else:
                force_in = (force + k1 * (m_d - theta[:, 0]) * e_ddot
                            + k2 * (c_d - theta[:, 1]) * e_dot + k3 * (k_d - theta[:, 2]) * e)
            acc = (force_in - c_d * adm_rate - k_d * adm_err) / m_d
            q_ref[xi] -= adm_err
            qd_ref[xi] -= adm_rate
            qdd_ref[xi] -= acc
            adm_rate = adm_rate + dt * acc
            adm_err = adm_err + dt * adm_rate
        # 5. inner loop: IDC, Eq. (29), and tau = J^-T F_tau
        mass, bias, jac, _ = brace_terms(brace, q, qd)
        command = qdd_ref + kd * (qd_ref - qd) + kp * (q_ref - q)
        f_tau = mass @ command + bias + filtered
        tau = np.linalg.solve(jac.T, f_tau)
        xs[step], forces[step], thetas[step], taus[step], qs[step] = q[xi], force, theta, tau, q
        # 6. plant: semi-implicit Euler on (M + M_T) qdd = J^T tau - C qd - G - C_T qd - K_T dq
        mass_total = mass + np.diag(t_mass)
        rhs = jac.T @ tau - bias - (t_damp * qd + t_stiff * (q - t_rest))
        qdd = np.linalg.solve(mass_total, rhs)
        qd_prev, e_dot_prev = qd, e_dot
        qd = qd + dt * qdd
        q = q + dt * qd
    return xs, forces, thetas, taus, qs


def pack(params, scenario):
    """The tuples `rollout` takes, from jb.SimParams and jb.Scenario (NumPy float64)."""
    import jax

    import jaxbrace as jb

    brace, torso, c, ref = params.brace, params.torso, params.controller, params.reference
    f = lambda x: np.ascontiguousarray(np.asarray(x, dtype=np.float64))  # noqa: E731
    ideal = jb.ideal_sensors()
    if params.model is not None or not all(
            np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(
                jax.tree.leaves(params.sensors._replace(wrench=params.sensors.wrench._replace(filter_alpha=1.0))),
                jax.tree.leaves(ideal._replace(wrench=ideal.wrench._replace(filter_alpha=1.0))))):
        raise ValueError("numpy_loop: only ideal sensors (a low-pass on the wrench at most) and the "
                         "perfect controller model are implemented")
    if scenario.sensors != jb.SensorLayout() or scenario.integrator != "semi_implicit_euler":
        raise ValueError("numpy_loop: only ideal sensors and the semi-implicit Euler plant are implemented")
    if np.any(np.asarray(ref.initial_offset) != 0.0):
        raise ValueError("numpy_loop: starts at the home pose (initial_offset must be zero)")
    brace_t = (f(brace.lower_points), f(brace.upper_points), f(brace.ring_origins),
               f(brace.ring_mass), f(brace.ring_inertia), f(brace.cylinder_mass),
               f(brace.cylinder_com), f(brace.cylinder_inertia), f(brace.piston_mass),
               f(brace.piston_com), f(brace.piston_inertia), f(brace.gravity))
    torso_t = (f(torso.mass).reshape(18), f(torso.damping).reshape(18),
               f(torso.stiffness).reshape(18), f(torso.rest_pose))
    ctrl_t = (f(c.desired_mass), f(c.desired_damping), f(c.desired_stiffness), f(c.k1), f(c.k2),
              f(c.k3), f(c.idc_kp), f(c.idc_kd), f(c.force_reference), float(c.rls.forgetting),
              f(c.rls.theta0), f(c.rls.covariance0), f(c.rls.covariance_max_trace),
              float(params.sensors.wrench.filter_alpha))
    scen_t = (CONTROLLER_CODES[scenario.controller], float(scenario.dt), f(ref.displacement),
              float(ref.move_duration), int(scenario.acceleration_source == "difference"))
    return brace_t, torso_t, ctrl_t, scen_t
