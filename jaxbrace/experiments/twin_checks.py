"""Jobs of the twin report that check the dynamics: MuJoCo C / MJX against the JAX core, and
throughput. They return rows and series; `twin_report` writes the files.

Only the public API is used (`jaxbrace`, `jaxbrace.twin`).
"""

import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxbrace as jb
from jaxbrace import State, twin
from jaxbrace.twin import (
    build_model, jax_closed_loop, leg_pd_policy, massless_limbs, mjx_batched_rollout, mjx_model,
    mjx_rollout, mujoco_closed_loop, mujoco_forward_dynamics, mujoco_rollout,
)

DT, N = 1e-3, 1000


def random_state(rng, rot=3e-2):
    """(q (18,), qd (18,)): mm-scale translations, `rot`-rad rotations, 0.05 m/s, 0.5 rad/s."""
    q = rng.normal(size=18) * np.tile([5e-3] * 3 + [rot] * 3, 3)
    qd = rng.normal(size=18) * np.tile([0.05] * 3 + [0.5] * 3, 3)
    return q, qd


def _err(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))))


def cross_check(full, torso, quick=False):
    """Dynamics cross-check of the tendon-leg twin. Returns (rows, series, facts).

    full: the brace config (with limbs); the exact comparison uses `massless_limbs(full)`.
    rows: dicts (check, value, unit, note); series: {name: (err_stage, err_step, err_limb)}
    per time step; facts: the numbers the report prose quotes. quick: without the MJX
    rollout (its compile takes ~30 s).
    """
    brace = massless_limbs(full)
    torso0 = torso._replace(mass=jnp.zeros((3, 6)))
    rows, facts = [], {}
    rng = np.random.default_rng(0)
    m0, mt = build_model(brace), build_model(brace, torso)
    fd = jax.jit(jb.forward_dynamics)

    def add(check, value, unit, note, key=None):
        rows.append(dict(check=check, value=float(value), unit=unit, note=note))
        if key:
            facts[key] = float(value)

    rel, rel_mass0, rel_mass, limb = [], [], [], []
    for _ in range(20):
        q, qd = random_state(rng)
        tau = rng.normal(size=18) * 20.0
        ours = np.asarray(fd(brace, torso0, q, qd, tau))
        rel.append(_err(mujoco_forward_dynamics(m0, brace, torso0, q, qd, tau), ours) / np.abs(ours).max())
        withl = np.asarray(fd(full, torso0, q, qd, tau))
        limb.append(np.abs(withl - ours) / np.abs(ours).max())
        q0 = q.copy()
        q0[3::6] = q0[4::6] = q0[5::6] = 0.0
        ours_m = np.asarray(fd(brace, torso, q0, qd, tau))
        rel_mass0.append(_err(mujoco_forward_dynamics(mt, brace, torso, q0, qd, tau), ours_m) / np.abs(ours_m).max())
        ours_m = np.asarray(fd(brace, torso, q, qd, tau))
        rel_mass.append(_err(mujoco_forward_dynamics(mt, brace, torso, q, qd, tau), ours_m) / np.abs(ours_m).max())
    add("qdd, massless legs, no torso mass (20 random states)", max(rel), "relative", "max |dqdd| / max |qdd|", "qdd_rel")
    add("qdd, torso mass as armature, theta = 0", max(rel_mass0), "relative", "exact for translations", "qdd_mass0_rel")
    add("qdd, torso mass as armature, |theta| ~ 3e-2 rad", max(rel_mass), "relative", "rotational M_T in body frame",
        "qdd_mass_rel")
    limb = np.max(np.stack(limb), axis=0)
    i_max = int(limb.argmax())
    add("limb masses: qdd change at random states (max over DOFs)", limb.max(), "relative",
        f"largest at q index {i_max} (ring {'BCD'[i_max // 6]}, coordinate {i_max % 6})", "limb_qdd_rel")
    m_full = np.asarray(jb.mass_matrix(full, jnp.zeros(18)))
    m_zero = np.asarray(jb.mass_matrix(brace, jnp.zeros(18)))
    diag = np.diag(m_full) / np.diag(m_zero) - 1
    add("limb masses: max relative change of a diagonal entry of M(0)", float(diag.max()), "relative",
        f"q index {int(diag.argmax())}", "limb_diag_rel")
    facts["limb_diag_index"] = int(diag.argmax())
    add("limb masses: ||M_full - M_massless|| / ||M_massless|| at q = 0",
        float(np.linalg.norm(m_full - m_zero) / np.linalg.norm(m_zero)), "relative", "Frobenius", "limb_frob_rel")
    facts["limb_mass_kg"] = float(np.sum(full.cylinder_mass) + np.sum(full.piston_mass))
    facts["ring_mass_kg"] = float(np.sum(full.ring_mass))

    s0 = State(jnp.asarray(rng.normal(size=18) * 1e-3), jnp.asarray(rng.normal(size=18) * 0.05))
    t = np.arange(N) * DT
    amp, freq = rng.uniform(2, 10, 18), rng.uniform(0.5, 5, 18)
    forced = 8.0 + amp * np.sin(2 * np.pi * freq * t[:, None] * (1 + t[:, None]))
    series, stage_err, step_err = {}, [], []
    for name, taus in (("free motion under gravity", np.zeros((N, 18))), ("recorded force history", forced)):
        ref = jb.rollout(brace, torso0, s0, jnp.asarray(taus), DT)
        stage = mujoco_rollout(brace, torso0, s0, taus, DT, torso_mode="stage")
        step = mujoco_rollout(brace, torso0, s0, taus, DT, torso_mode="step")
        withl = jb.rollout(full, torso0, s0, jnp.asarray(taus), DT)
        stage_err.append(_err(stage.q, ref.q))
        step_err.append(_err(step.q, ref.q))
        add(f"{name}: MuJoCo C RK4, torso per stage, max |dq| over 1 s", stage_err[-1], "m or rad", f"dt = {DT * 1e3:g} ms")
        add(f"{name}: same, max |dqd|", _err(stage.qd, ref.qd), "m/s or rad/s", "")
        add(f"{name}: torso as xfrc_applied held over the step, max |dq|", step_err[-1], "m or rad",
            "zero-order hold, first order in dt")
        add(f"{name}: limb masses (jb full vs MuJoCo massless), max |dq|", _err(stage.q, withl.q), "m or rad",
            f"motion range {float(np.abs(np.asarray(ref.q)).max()):.3g}")
        series[name] = (np.abs(np.asarray(stage.q) - np.asarray(ref.q)).max(1),
                        np.abs(np.asarray(step.q) - np.asarray(ref.q)).max(1),
                        np.abs(np.asarray(stage.q) - np.asarray(withl.q)).max(1))
    facts.update(stage_err_min=min(stage_err), stage_err_max=max(stage_err),
                 step_err_min=min(step_err), step_err_max=max(step_err))
    ref = jb.rollout(brace, torso, s0, jnp.asarray(forced), DT)
    got = mujoco_rollout(brace, torso, s0, forced, DT)
    add("recorded force history with torso mass M_T (armature): max |dq|", _err(got.q, ref.q), "m or rad",
        f"rotations up to {float(np.abs(np.asarray(ref.q)[:, 3::6]).max()):.2g} rad; translational M_T alone is exact")
    if quick:
        facts.update(chirp_rot_max=float("nan"), mjx_err=float("nan"))
    else:
        _mjx_rows(brace, torso0, s0, forced, add, facts)
    policy = leg_pd_policy(brace, jnp.tile(jnp.asarray([-12e-3, 0, 0, 0, 0, 0]), 3), move_duration=0.8)
    zero = State(jnp.zeros(18), jnp.zeros(18))
    got, tau_mj = mujoco_closed_loop(brace, torso0, policy, zero, N, DT)
    ref, tau_jb = jax_closed_loop(brace, torso0, policy, zero, N, DT)
    add("closed loop (JAX PD on leg lengths, MuJoCo plant vs jb.step plant), max |dq|", _err(got.q, ref.q),
        "m or rad", "1 s")
    add("closed loop, max |dtau|", _err(tau_mj, tau_jb), "N", f"max |tau| {float(np.abs(tau_jb).max()):.3g} N")
    return rows, series, facts


def _mjx_rows(brace, torso0, s0, forced, add, facts):
    """MJX under jit (our stage RK4 with the torso) over the recorded force history."""
    m = mjx_model(brace, None, DT)
    t0 = time.perf_counter()
    mj = jax.jit(lambda s, u: mjx_rollout(m, brace, torso0, s, u))(s0, jnp.asarray(forced))
    mj.q.block_until_ready()
    ref = jb.rollout(brace, torso0, s0, jnp.asarray(forced), DT)
    facts["chirp_rot_max"] = float(np.abs(np.asarray(ref.q)[:, 3::6]).max())
    add("MJX under jit, recorded force history, max |dq|", _err(mj.q, ref.q), "m or rad",
        f"incl. compile {time.perf_counter() - t0:.0f} s", "mjx_err")
    add("MJX under jit, recorded force history, max |dqd|", _err(mj.qd, ref.qd), "m/s or rad/s", "")


def throughput(full, torso, batch=16, n_steps=200):
    """Patient-steps per second on this CPU: MJX batched twin vs vmapped jb.rollout."""
    brace = massless_limbs(full)
    torso0 = torso._replace(mass=jnp.zeros((3, 6)))
    s0 = State(jnp.zeros(18), jnp.zeros(18))
    taus = jnp.zeros((n_steps, 18))
    k = jnp.stack([torso0.stiffness * f for f in np.linspace(0.5, 1.5, batch)])
    m = mjx_model(brace, None, DT)
    jb_batched = jax.jit(jax.vmap(lambda kk: jb.rollout(brace, torso0._replace(stiffness=kk), s0, taus, DT)))
    rows = []
    for name, fn in (("MJX twin (RK4; torso per stage; vmap)", lambda: mjx_batched_rollout(m, brace, torso0, k, s0, taus)),
                     ("jb.rollout (RK4; vmap)", lambda: jb_batched(k))):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        warm = time.perf_counter() - t0
        rows.append(dict(method=name, batch=batch, steps=n_steps, first_call_s=first, warm_s=warm,
                         patient_steps_per_s=batch * n_steps / warm))
    return rows


IMPEDANCES = (0.99, 0.999, 0.9999)


def _eps(d):
    return (1.0 - d) / d


def limb_check(full, torso, n_states=20, n_steps=N):
    """The rigid-limb twin (`twin.RigidLimbModel`) against the full JAX model (limb masses).

    Accelerations at random states (random leg forces, no torso) for the impedances in
    IMPEDANCES, their linear extrapolation to a hard constraint ((1 - d)/d -> 0), and a 1 s
    free motion (leg forces zero, gravity, torso spring-damper without mass). Returns
    (rows, facts).
    """
    zero = torso._replace(mass=jnp.zeros((3, 6)), stiffness=jnp.zeros((3, 6)), damping=jnp.zeros((3, 6)))
    torso0 = torso._replace(mass=jnp.zeros((3, 6)))
    massless = massless_limbs(full)
    fd = jax.jit(jb.forward_dynamics)
    rng = np.random.default_rng(1)
    states = [(*random_state(rng), rng.normal(size=18) * 20.0) for _ in range(n_states)]
    ref = [np.asarray(fd(full, zero, q, qd, tau)) for q, qd, tau in states]
    ref_ml = [np.asarray(fd(massless, zero, q, qd, tau)) for q, qd, tau in states]
    rows, facts, qdd = [], {}, {}

    def add(check, value, unit, note, key=None):
        rows.append(dict(check=check, value=float(value), unit=unit, note=note))
        if key:
            facts[key] = float(value)

    viol = []
    for d in IMPEDANCES:
        rl = twin.RigidLimbModel(full, impedance=d)
        out = [twin.rigid_limb_forward_dynamics(rl, q, qd, tau) for q, qd, tau in states]
        qdd[d] = [o[0] for o in out]
        viol += [o[1] for o in out]
        rel = max(_err(a, b) / np.abs(b).max() for a, b in zip(qdd[d], ref))
        add(f"qdd vs jb full, {n_states} random states, impedance d = {d}", rel, "relative",
            f"max |dqdd| / max |qdd|; / ((1-d)/d) = {rel / _eps(d):.3g}", f"qdd_rel_{d}")
    d1, d2 = IMPEDANCES[-2:]
    e1, e2 = _eps(d1), _eps(d2)
    ext = [(e1 * b - e2 * a) / (e1 - e2) for a, b in zip(qdd[d1], qdd[d2])]
    add("qdd vs jb full, linear extrapolation to a hard constraint", max(_err(a, b) / np.abs(b).max()
        for a, b in zip(ext, ref)), "relative", f"from d = {d1}, {d2}", "qdd_rel_extrap")
    add("qdd of the rigid-limb twin vs jb massless legs (the check's teeth)",
        max(_err(a, b) / np.abs(c).max() for a, b, c in zip(qdd[d2], ref_ml, ref)), "relative",
        "limb dynamics on", "qdd_rel_massless")
    add("constraint violation at the set states, position", max(v[0] for v in viol), "m", "max |efc_pos|-style, tip vs top joint")
    add("constraint violation at the set states, velocity", max(v[1] for v in viol), "m/s", "")

    s0 = State(jnp.asarray(rng.normal(size=18) * 1e-3), jnp.asarray(rng.normal(size=18) * 0.05))
    taus = np.zeros((n_steps, 18))
    T = n_steps * DT
    facts["free_motion_s"] = T
    ref_traj = np.asarray(jb.rollout(full, torso0, s0, jnp.asarray(taus), DT).q)
    ml_traj = np.asarray(jb.rollout(massless, torso0, s0, jnp.asarray(taus), DT).q)
    traj, diag = {}, {}
    for d in (d1, d2):
        st, diag[d] = twin.rigid_limb_rollout(twin.RigidLimbModel(full, impedance=d, timestep=DT), torso0, s0, taus)
        traj[d] = st.q
        add(f"{T:g} s free motion, impedance d = {d}: max |dq| vs jb full", _err(st.q, ref_traj), "m or rad",
            f"RK4, dt = {DT * 1e3:g} ms", f"traj_err_{d}")
        add(f"{T:g} s free motion, d = {d}: max constraint violation, position", diag[d]["violation_pos"].max(), "m",
            "max |efc_pos| of the connect rows", f"viol_pos_{d}")
        add(f"{T:g} s free motion, d = {d}: max constraint violation, velocity", diag[d]["violation_vel"].max(), "m/s",
            "", f"viol_vel_{d}")
    ext_traj = (e1 * traj[d2] - e2 * traj[d1]) / (e1 - e2)
    add(f"{T:g} s free motion, extrapolated to a hard constraint: max |dq| vs jb full", _err(ext_traj, ref_traj),
        "m or rad", "", "traj_err_extrap")
    add(f"{T:g} s free motion: effect of the limbs (jb full vs jb massless legs)", _err(ml_traj, ref_traj), "m or rad",
        f"motion range {float(np.abs(ref_traj).max()):.3g}", "traj_limb_effect")
    add(f"{T:g} s free motion: max leg spin about its axis", diag[d2]["spin"].max(), "rad/s",
        "starts at 0; the JAX model has no spin DOF", "spin_max")
    facts["impedances"] = IMPEDANCES
    return rows, facts


def mjx_gap(full, torso, dts=(1e-3, 5e-4)):
    """One-step differences that locate the MJX-vs-MuJoCo C gap (rows, facts).

    At a state with rotational velocities ~0.5 rad/s: `mjx.step` (mujoco-mjx's RK4) against
    MuJoCo C's mj_step without the torso, at two time steps (its order), and our stage
    RK4 (`twin.mjx_step`) with the torso against mj_step + mjcb_passive.
    """
    import mujoco
    from mujoco import mjx

    brace = massless_limbs(full)
    torso0 = torso._replace(mass=jnp.zeros((3, 6)))
    q, qd = random_state(np.random.default_rng(3))
    tau = np.random.default_rng(4).normal(size=18) * 10.0
    rows, facts = [], {}
    step_mjx = jax.jit(mjx.step)
    step_ours = jax.jit(twin.mjx_step)
    for dt in dts:
        m = build_model(brace, timestep=dt, integrator="RK4")
        d = mujoco.MjData(m)
        twin.set_state(brace, d, q, qd)
        d.ctrl[:] = tau
        qpos0, qvel0 = d.qpos.copy(), d.qvel.copy()
        mujoco.mj_step(m, d)
        mm = mjx.put_model(m)
        dj = mjx.make_data(mm).replace(qpos=jnp.asarray(qpos0), qvel=jnp.asarray(qvel0), ctrl=jnp.asarray(tau))
        e = float(np.abs(np.asarray(step_mjx(mm, dj).qpos) - d.qpos).max())
        rows.append(dict(check=f"one step, no torso: mjx.step vs MuJoCo C mj_step, dt = {dt * 1e3:g} ms", value=e,
                         unit="qpos", note="mujoco-mjx RK4"))
        facts[f"mjx_step_err_{dt}"] = e
        d = mujoco.MjData(m)
        twin.set_state(brace, d, q, qd)
        d.ctrl[:] = tau
        with twin.TorsoCallback(brace, torso0):
            mujoco.mj_step(m, d)
        ours = step_ours(mm, dj, brace, torso0, jnp.asarray(tau))
        e = float(np.abs(np.asarray(ours.qpos) - d.qpos).max())
        rows.append(dict(check=f"one step, torso per stage: twin.mjx_step vs mj_step + mjcb_passive, dt = {dt * 1e3:g} ms",
                         value=e, unit="qpos", note="RK4 in a rotation chart"))
        facts[f"ours_step_err_{dt}"] = e
    facts["mjx_order_ratio"] = facts[f"mjx_step_err_{dts[0]}"] / facts[f"mjx_step_err_{dts[1]}"]
    return rows, facts
