"""Regenerates results/mujoco/: cross-check tables, FE torso tables and figures, throughput.

Run `python -m jaxbrace.twin [--out DIR] [--quick]` (a few minutes on 2 CPU cores).
"""

import csv
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxbrace as jb
from jaxbrace import State, load_config, load_torso
from jaxbrace.twin import fe_torso as fe
from jaxbrace.twin import (
    build_model, jax_closed_loop, leg_pd_policy, massless_limbs, mjx_batched_rollout, mjx_model,
    mjx_rollout, mujoco_closed_loop, mujoco_forward_dynamics, mujoco_rollout,
)

from .paper import FE_MEAN_PRESSURE_KPA as PAPER_P
from .paper import IN_VIVO_STIFFNESS as INVIVO
from .paper import LEVELS
from .paper import TABLE3_FE_STIFFNESS as PAPER_T3
from .paper import TABLE4_EQ40_STIFFNESS as PAPER_T4

DT, N = 1e-3, 1000


def _write_csv(path, rows):
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})


def _random_state(rng, rot=3e-2):
    q = rng.normal(size=18) * np.tile([5e-3] * 3 + [rot] * 3, 3)
    qd = rng.normal(size=18) * np.tile([0.05] * 3 + [0.5] * 3, 3)
    return q, qd


def _err(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)))


def cross_check(out_dir):
    """Dynamics cross-check rows and the error-vs-time figure."""
    full, torso = load_config(), load_torso()
    brace = massless_limbs(full)
    torso0 = torso._replace(mass=jnp.zeros((3, 6)))
    rows = []
    rng = np.random.default_rng(0)
    m0, mt = build_model(brace), build_model(brace, torso)
    fd = jax.jit(jb.forward_dynamics)

    def add(check, value, unit, note):
        rows.append(dict(check=check, value=float(value), unit=unit, note=note))

    # Accelerations at random states.
    rel, rel_mass0, rel_mass, limb = [], [], [], []
    for i in range(20):
        q, qd = _random_state(rng)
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
    add("qdd, massless legs, no torso mass (20 random states)", max(rel), "relative", "max |dqdd| / max |qdd|")
    add("qdd, torso mass as armature, theta = 0", max(rel_mass0), "relative", "exact for translations")
    add("qdd, torso mass as armature, |theta| ~ 3e-2 rad", max(rel_mass), "relative", "rotational M_T in body frame")
    limb = np.max(np.stack(limb), axis=0)
    add("limb masses: qdd change at random states (max over DOFs)", limb.max(), "relative",
        f"largest at q index {int(limb.argmax())} (ring {'BCD'[limb.argmax() // 6]}, coordinate {limb.argmax() % 6})")
    m_full = np.asarray(jb.mass_matrix(full, jnp.zeros(18)))
    m_zero = np.asarray(jb.mass_matrix(brace, jnp.zeros(18)))
    add("limb masses: max relative change of a diagonal entry of M(0)", float(np.max(np.diag(m_full) / np.diag(m_zero) - 1)), "relative", "")
    add("limb masses: ||M_full - M_massless|| / ||M_massless|| at q = 0",
        float(np.linalg.norm(m_full - m_zero) / np.linalg.norm(m_zero)), "relative", "Frobenius")

    # Trajectories (1 s).
    s0 = State(jnp.asarray(rng.normal(size=18) * 1e-3), jnp.asarray(rng.normal(size=18) * 0.05))
    t = np.arange(N) * DT
    amp, freq = rng.uniform(2, 10, 18), rng.uniform(0.5, 5, 18)
    forced = 8.0 + amp * np.sin(2 * np.pi * freq * t[:, None] * (1 + t[:, None]))
    series = {}
    for name, taus in (("free motion under gravity", np.zeros((N, 18))), ("recorded force history", forced)):
        ref = jb.rollout(brace, torso0, s0, jnp.asarray(taus), DT)
        stage = mujoco_rollout(brace, torso0, s0, taus, DT, torso_mode="stage")
        step = mujoco_rollout(brace, torso0, s0, taus, DT, torso_mode="step")
        withl = jb.rollout(full, torso0, s0, jnp.asarray(taus), DT)
        add(f"{name}: MuJoCo C RK4, torso per stage, max |dq| over 1 s", _err(stage.q, ref.q), "m or rad", "dt = 1 ms")
        add(f"{name}: same, max |dqd|", _err(stage.qd, ref.qd), "m/s or rad/s", "")
        add(f"{name}: torso as xfrc_applied held over the step, max |dq|", _err(step.q, ref.q), "m or rad", "zero-order hold, first order in dt")
        add(f"{name}: limb masses (jb full vs MuJoCo massless), max |dq|", _err(stage.q, withl.q), "m or rad",
            f"motion range {float(np.abs(np.asarray(ref.q)).max()):.3g}")
        series[name] = (np.abs(np.asarray(stage.q) - np.asarray(ref.q)).max(1),
                        np.abs(np.asarray(step.q) - np.asarray(ref.q)).max(1),
                        np.abs(np.asarray(stage.q) - np.asarray(withl.q)).max(1))
    ref = jb.rollout(brace, torso, s0, jnp.asarray(forced), DT)
    got = mujoco_rollout(brace, torso, s0, forced, DT)
    add("recorded force history with torso mass M_T (armature): max |dq|", _err(got.q, ref.q), "m or rad",
        f"rotations up to {float(np.abs(np.asarray(ref.q)[:, 3::6]).max()):.2g} rad; translational M_T alone is exact")
    m = mjx_model(brace, None, DT)
    t0 = time.perf_counter()
    mj = jax.jit(lambda s, u: mjx_rollout(m, brace, torso0, s, u))(s0, jnp.asarray(forced))
    mj.q.block_until_ready()
    ref = jb.rollout(brace, torso0, s0, jnp.asarray(forced), DT)
    add("MJX under jit, recorded force history, max |dq|", _err(mj.q, ref.q), "m or rad", f"incl. compile {time.perf_counter() - t0:.0f} s")
    add("MJX under jit, recorded force history, max |dqd|", _err(mj.qd, ref.qd), "m/s or rad/s", "")
    policy = leg_pd_policy(brace, jnp.tile(jnp.asarray([-12e-3, 0, 0, 0, 0, 0]), 3), move_duration=0.8)
    zero = State(jnp.zeros(18), jnp.zeros(18))
    got, tau_mj = mujoco_closed_loop(brace, torso0, policy, zero, N, DT)
    ref, tau_jb = jax_closed_loop(brace, torso0, policy, zero, N, DT)
    add("closed loop (JAX PD on leg lengths, MuJoCo plant vs jb.step plant), max |dq|", _err(got.q, ref.q), "m or rad", "1 s")
    add("closed loop, max |dtau|", _err(tau_mj, tau_jb), "N", f"max |tau| {float(np.abs(tau_jb).max()):.3g} N")
    _write_csv(os.path.join(out_dir, "cross_check.csv"), rows)

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    tt = np.arange(N + 1) * DT
    for ax, (name, (e_stage, e_step, e_limb)) in zip(axes, series.items()):
        ax.semilogy(tt, e_stage + 1e-18, label="MuJoCo, torso per RK4 stage")
        ax.semilogy(tt, e_step + 1e-18, label="MuJoCo, xfrc_applied held per step")
        ax.semilogy(tt, e_limb + 1e-18, label="effect of limb masses (jb full)")
        ax.set_title(name)
        ax.set_xlabel("time (s)")
    axes[0].set_ylabel("max |q_MuJoCo - q_jb| (m or rad)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "cross_check.png"), dpi=110)
    plt.close(fig)
    return rows


def _k_row(run):
    return fe.stiffness_table(run, against="desired")


def fe_experiments(out_dir, quick=False):
    brace = load_config()
    shape, params = fe.TorsoShape(), fe.FEParams()
    timings = {}
    t0 = time.perf_counter()
    base = fe.run_fe_experiment(brace, shape, params)
    timings["baseline"] = time.perf_counter() - t0
    singles = []
    for k in range(3):
        singles.append(fe.run_fe_experiment(brace, shape, params._replace(moving_rings=(k,))))
    k_sim = _k_row(base)
    k_sim_meas = fe.stiffness_table(base, against="measured")
    k_single = [_k_row(singles[k])[k] for k in range(3)]
    t3 = []
    for k in range(3):
        t3.append(dict(level=LEVELS[k], paper_k=PAPER_T3[k][0], paper_pm=PAPER_T3[k][1],
                       invivo_k=INVIVO[0], invivo_sd=INVIVO[1],
                       all_rings_k=k_sim[k][0], all_rings_ci95=k_sim[k][1],
                       all_rings_k_vs_measured_x=k_sim_meas[k][0],
                       one_ring_k=k_single[k][0], one_ring_ci95=k_single[k][1]))
    _write_csv(os.path.join(out_dir, "fe_table3_stiffness.csv"), t3)
    pr = fe.pressure_table(base)
    pr1 = [fe.pressure_table(singles[k])[k] for k in range(3)]
    prows = [dict(level=LEVELS[k], paper_kpa=PAPER_P[k],
                  all_rings_paper_style_kpa=pr[k]["paper_style_kpa"], all_rings_peak_pad_kpa=pr[k]["peak_pad_kpa"],
                  all_rings_peak_contact_mean_kpa=pr[k]["peak_contact_mean_kpa"], all_rings_peak_force_n=pr[k]["peak_force_n"],
                  one_ring_paper_style_kpa=pr1[k]["paper_style_kpa"], one_ring_peak_pad_kpa=pr1[k]["peak_pad_kpa"],
                  one_ring_peak_force_n=pr1[k]["peak_force_n"])
             for k in range(3)]
    _write_csv(os.path.join(out_dir, "fe_pressure.csv"), prows)
    # Section 4.2 pipeline: MuJoCo actuator forces into our analytical model (full brace).
    t4 = []
    for label, runs in (("all rings", [base] * 3), ("one ring", singles)):
        for motion in ("desired", "measured"):
            ks = []
            for k in range(3):
                w = fe.eq40_wrench(brace, None, runs[k], motion)
                ks.append(fe.fit_stiffness(runs[k]["q_des"][:, 6 * k], w[:, 6 * k]))
            direct = [fe.fit_stiffness(runs[k]["q_des"][:, 6 * k], fe.interaction_x(runs[k])[:, k]) for k in range(3)]
            for k in range(3):
                t4.append(dict(protocol=label, motion=motion, level=LEVELS[k], paper_k=PAPER_T4[k][0], paper_pm=PAPER_T4[k][1],
                               eq40_k=ks[k][0], eq40_ci95=ks[k][1], contact_k=direct[k][0]))
    _write_csv(os.path.join(out_dir, "fe_table4_eq40.csv"), t4)
    # Residual of Eq. (40) against the contact force MuJoCo applied (ring B, all rings).
    w = fe.eq40_wrench(brace, None, base, "measured")
    resid = float(np.sqrt(np.mean((w[:, 0] - fe.interaction_x(base)[:, 0]) ** 2)))

    # Sensitivity: contact softness and mesh.
    variants = [("baseline", shape, params)]
    for tc in (0.005, 0.02, 0.04):
        variants.append((f"solref timeconst {tc}", shape, params._replace(solref=(tc, 1.0))))
    variants.append(("solimp soft 0.5 0.9 0.005", shape, params._replace(solimp=(0.5, 0.9, 0.005, 0.5, 2.0))))
    variants.append(("mesh 3x3x6", shape._replace(n_cross=3, n_height=6), params))
    if not quick:
        variants.append(("mesh 6x6x12", shape._replace(n_cross=6, n_height=12), params))
    variants.append(("timestep 1 ms", shape, params._replace(timestep=1e-3)))
    srows = []
    for name, sh, pa in variants:
        t0 = time.perf_counter()
        run = base if name == "baseline" else fe.run_fe_experiment(brace, sh, pa, record_every=max(1, int(round(6e-3 / pa.timestep))))
        dt_run = timings["baseline"] if name == "baseline" else time.perf_counter() - t0
        ks = _k_row(run)
        p = fe.pressure_table(run)
        srows.append(dict(variant=name, solref=" ".join(map(str, pa.solref)), solimp=" ".join(map(str, pa.solimp[:3])),
                          mesh=f"{sh.n_cross}x{sh.n_cross}x{sh.n_height}", n_vertices=len(run["info"]["points"]),
                          k_T11=ks[0][0], k_T7=ks[1][0], k_T4=ks[2][0],
                          peak_force_T11_n=p[0]["peak_force_n"], peak_pad_T11_kpa=p[0]["peak_pad_kpa"], runtime_s=dt_run))
    _write_csv(os.path.join(out_dir, "fe_sensitivity.csv"), srows)

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for k in range(3):
        axes[0].plot(-1e3 * base["q_des"][:, 6 * k], -fe.interaction_x(base)[:, k], label=LEVELS[k])
        axes[1].plot(-1e3 * singles[k]["q_des"][:, 6 * k], -fe.interaction_x(singles[k])[:, k], label=LEVELS[k])
        axes[2].plot(base["t"], -fe.interaction_x(base)[:, k], label=LEVELS[k])
    x = np.linspace(0, 12, 2)
    for ax in axes[:2]:
        ax.plot(x, INVIVO[0] * x / 1e3, "k--", label="in vivo 2758 N/m")
        ax.set_xlabel("ring displacement -x (desired, mm)")
        ax.set_ylabel("force on torso -x (N)")
    axes[0].set_title("all rings -12 mm (paper's scenario)")
    axes[1].set_title("one ring at a time")
    axes[2].set_title("all rings: force vs time")
    axes[2].set_xlabel("time (s)")
    axes[2].set_ylabel("force on torso -x (N)")
    for ax in axes:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "fe_force_displacement.png"), dpi=110)
    plt.close(fig)
    info = base["info"]
    meta = dict(torso_mass_kg=info["mass"], torso_volume_m3=info["volume"], n_vertices=len(info["points"]),
                n_tets=len(info["tets"]), n_pinned=info["n_pinned"], shape=shape._asdict(), params=params._asdict(),
                eq40_rms_residual_ringB_n=resid, baseline_runtime_s=timings["baseline"])
    with open(os.path.join(out_dir, "fe_meta.json"), "w") as f:
        json.dump(meta, f, indent=1, default=float)
    return dict(t3=t3, pressure=prows, t4=t4, sensitivity=srows, meta=meta)


def throughput(out_dir, batch=16, n_steps=200):
    """Patient-steps per second on this CPU: MJX batched twin vs vmapped jb.rollout."""
    brace, torso = massless_limbs(load_config()), load_torso()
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
    _write_csv(os.path.join(out_dir, "throughput.csv"), rows)
    return rows


def _fmt(x, nd=3):
    return f"{x:.{nd}g}" if isinstance(x, float) else str(x)


def _md_table(rows, cols=None):
    cols = cols or list(rows[0].keys())
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(r[c], 4).replace("|", "\\|") for c in cols) + " |")
    return "\n".join(lines)


def write_report(out_dir, cc, fer, tp, wall):
    meta = fer["meta"]
    sh = meta["shape"]
    pa = meta["params"]
    t3, pr, t4, sens = fer["t3"], fer["pressure"], fer["t4"], fer["sensitivity"]
    text = f"""# MuJoCo / MJX twin of the brace (issue 5)

Regenerate with `PYTHONPATH=. python -m jaxbrace.twin` ({wall:.0f} s on this machine, 2 CPU
cores, CPU-only JAX). Code: `jaxbrace/twin/`; tests: `tests/test_twin_*.py`.

## 1. The twin and the dynamics cross-check

MJCF is generated from the `Brace` (`twin.brace_mjcf`): ring A = world body, rings B, C, D
free bodies with the Table 2 mass and inertia (explicit `<inertial>`, centre of mass at the
ring origin), 18 spatial tendons between sites at the joints with `motor` actuators (gear 1:
generalised force (dl/dq)^T tau, positive pushes the ends apart), gravity along -y, contacts
off, MuJoCo RK4. The torso spring-damper is the world wrench [-(C qd + K (q - chi_e))_trans,
-J_l^-T (C qd + K (q - chi_e))_rot] at the ring origin (the xfrc_applied form). Applied at
every RK4 stage (`torso_mode="stage"`, via `mjcb_passive` in MuJoCo C and our RK4 loop
around `mjx.forward` in MJX) the two models are the same ODE; held per step as
`xfrc_applied` (`"step"`) it is a zero-order hold, first order in dt. The torso mass M_T
is `dof_armature`: exact for the translations; for the rotations MuJoCo's dofs are the
body-frame angular velocity, so it equals diag(M_T) on dtheta/dt only at theta = 0
(O(|theta|) differences through velocity terms). The legs are massless tendons: the exact
comparison uses `massless_limbs(brace)`; the effect of the real limbs is measured below.

{_md_table(cc)}

![cross-check](cross_check.png)

Reading: where the models are the same (massless legs, no torso mass or translational
torso mass) MuJoCo C and MJX agree with `jb.forward_dynamics` to round-off and with
`jb.rollout` to the RK4 truncation difference of two coordinate systems (1e-13 to 1e-9 over
1 s at dt = 1 ms). Holding the torso wrench over the step costs 1e-4 to 3e-3 m, so a
per-step `xfrc_applied` loop is not an exact cross-check at this dt. MJX: our RK4 around
`mjx.forward` equals `mj_step` to 1e-15 per step without the torso, and a NumPy RK4 around
`mj_forward` with `xfrc_applied` per stage to 1e-16; with the torso wrench on, both differ
from `mj_step` + `mjcb_passive` (which matches jb to 1e-13 per step) by ~3e-12 per step, a
difference in stage bookkeeping we did not pin down; over 1 s of the chirp force history
(rotations to 0.16 rad, lightly damped) it grows to the MJX row above, 1e-8 m for a smooth
force history (test). The closed loop is a JAX PD on the leg lengths (`leg_pd_policy`)
with MuJoCo C as the plant against the same loop on `jb.step`. The limb masses (0.18 kg against
4.4 kg of rings) raise single entries of M by up to ~20 % (ring C's yaw, I_yy = 0.0117 kg m^2,
legs at ~0.23 m), so accelerations differ by ~10 % in that coordinate at random forces, and
1-s trajectories by the amount in the table: the massless-leg twin is not a substitute for
the limb model, which is exactly why the comparison is made on the massless brace.

## 2. MB-FE-style torso (paper Sections 2.1, 4.1, 4.2)

Torso (`fe_torso.TorsoShape`): elliptic cylinder along y, semi-axes a = {sh['half_width']} m (x),
b = {sh['half_depth']} m (z), height {sh['height']} m (the paper's interface frames span 0-507 mm), axis at
x = {sh['centre_x']} m, z = {sh['centre_z']} m (the rings' centres); structured mesh {sh['n_cross']} x {sh['n_cross']} x {sh['n_height']}
hexahedra mapped square -> ellipse, 6 linear tetrahedra each ({meta['n_vertices']} vertices, {meta['n_tets']} tets),
volume {meta['torso_volume_m3']:.4f} m^3, mass {meta['torso_mass_kg']:.1f} kg (rho = 1250 kg/m^3). MuJoCo 3D flex with
`<elasticity young="1e4" poisson="0.394" damping="{pa['flex_damping']}">`; {meta['n_pinned']} vertices below y = {sh['pinned_height']} m pinned
(hip and lumbar fixed to ring A, sitting posture). 18 box pads (6 cm^2 faces, 2 x 3 cm, 1 cm thick),
6 per moving ring at {pa['pad_angles_deg']} deg around the axis, touching the faceted surface at home.
Rings driven by MuJoCo `position` actuators on the leg tendons (kp = {pa['kp']:.3g} N/m, kv = {pa['kv']:.3g} N s/m)
tracking `jb.leg_lengths` of the cubic (-12 mm in x, {pa['move_duration']} s, held {pa['hold']} s), integrator
"discrete" (MuJoCo 4 refuses flex elasticity under implicit/implicitfast), dt = {pa['timestep']} s, contact
solref = {pa['solref']}, solimp = MuJoCo default. Choices not in the paper (all stated, none tuned to
match a printed number): the shape and dimensions, the mesh, flex damping, pad angles, drive
gains, duration. The torso is weightless (its vertices carry an upward force equal to their
weight: with E = 10 kPa it would otherwise sag ~30 % under gravity); the rings keep gravity.
Force = contact force of the pads on the torso (equal to the constraint force on the rings'
free joints), x component; stiffness = least-squares slope of force vs the desired ring
displacement over the whole run (the paper's linear fit), +/- = 95 % confidence half-width.

Two protocols: "all rings" is the paper's scenario (every ring -12 mm at once); "one ring"
moves one ring while the other two hold home (closer to the in-vivo protocol, which loads one
segment).

### Table 3 analogue (N/m)

{_md_table(t3)}

### In-brace pressure (kPa)

"paper_style" = mean over the run of |F_x| / 6 cm^2 (our reading of the paper's "mean
interaction force divided by the contact surface area (6 cm^2)"); "peak_pad" = peak normal
force of one pad / 6 cm^2; "peak_contact_mean" = peak total normal force / (pads in contact x 6 cm^2).
Literature range 1-112 kPa (paper refs [19-24]); paper mean 63.86 kPa.

{_md_table(pr)}

### Section 4.2 pipeline (Table 4 analogue, N/m)

MuJoCo actuator forces tau fed to our analytical model (full brace with limb masses, no torso
model): F_e = J^T tau - M qdd - C qd - G (Eq. 40), with (q, qd, qdd) the desired cubic (as the
paper) or the MuJoCo ring motion (finite differences); slope of F_e,x vs the desired
displacement. contact_k is the slope of the true contact force in the same run.
RMS residual of Eq. (40) against the contact force, ring B, all rings, measured motion:
{meta['eq40_rms_residual_ringB_n']:.3g} N (the "discrete" integrator applies the actuators' kv implicitly, so the
recorded explicit actuator_force is not exactly what acted; the residual scales with h kv:
1.6 N at kv = 1e3, 0.5 N at 300). The Eq. (40) slopes are therefore 4-10 % below the
direct contact slopes: the mismatch acts during the move, and the analytical model also
carries limb masses that the MuJoCo brace lacks (not separated here); at the held end
point Eq. (40) and the contact force agree to < 1 %.

{_md_table(t4)}

### Sensitivity to contact softness, mesh and time step (all rings protocol)

{_md_table(sens)}

![force-displacement](fe_force_displacement.png)

### Why these differ from the paper

* The measured stiffness is a property of our parametric torso, not of a patient: with
  E = 10 kPa a solid elliptic cylinder of these dimensions is a soft cantilever, and the
  numbers above follow from it. Nothing was tuned towards 2758 N/m. The paper's numbers
  come from a scanned torso, a reduced-order FE model and Simscape contact blocks whose
  stiffness/damping it does not print; it names those contact parameters as its main
  limitation, and the solref rows above show the same dependence here.
* In the paper's scenario all rings move together, so the torso above ring B is mostly
  carried along rigidly: ring B (T11) takes nearly all the load and rings C, D see small or
  even negative slopes (the torso, bent at B, leans into their opposite pads). A per-level
  stiffness near 2700-2900 N/m at all three levels, as Table 3 reports, is not what a
  continuous torso gives under a uniform translation; the one-ring protocol gives a local
  stiffness per level.
* Linear tetrahedra on a coarse mesh are too stiff (locking); refining lowers the force
  (mesh rows). Pressures are far below the paper's because the forces are.

## 3. Throughput (CPU, this machine, one run)

{_md_table(tp)}

patient-steps/s = batch x steps / warm wall time (second call, compiled). Both are dominated
by per-step overhead at this size on CPU; the numbers are a first point, not a benchmark.
"""
    with open(os.path.join(out_dir, "REPORT.md"), "w") as f:
        f.write(text)


def main(argv=None):
    import argparse

    parser = argparse.ArgumentParser(description="Regenerate results/mujoco/ (MuJoCo twin, issue 5).")
    parser.add_argument("--out", default="results/mujoco")
    parser.add_argument("--quick", action="store_true", help="skip the fine FE mesh")
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    t0 = time.perf_counter()
    cc = cross_check(args.out)
    print(f"cross-check done ({time.perf_counter() - t0:.0f} s)", flush=True)
    fer = fe_experiments(args.out, quick=args.quick)
    print(f"FE done ({time.perf_counter() - t0:.0f} s)", flush=True)
    tp = throughput(args.out)
    wall = time.perf_counter() - t0
    write_report(args.out, cc, fer, tp, wall)
    print(f"wrote {args.out}/ in {wall:.0f} s")
