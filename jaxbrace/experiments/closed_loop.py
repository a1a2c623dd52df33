"""`python -m jaxbrace.experiments.closed_loop`: PIC and NPIC closed around the FE torso, and
the controller's model mismatch on the analytic plant.

Writes to <out>/closed_loop/: fe_torso.csv (one row per moved ring and controller),
mismatch.csv, figures, summary.json and REPORT.md. Every number in the report is computed
in this run. Uses the public API only.

FE part: the twin's brace (massless legs, `twin.massless_limbs`) with force-controlled legs
presses the flexcomp torso through 18 pads (`jb.FEPlant`); the controller is the very
`controller_step` of `jb.simulate` (`jb.run_closed_loop`), its model the twin's brace, its
measured wrench the sum of each ring's pad forces. Cases: the paper's -12 mm x move on all
rings at once (`all_rings`) and on one ring at a time (`single_ring_B`, ...). Beside each
moved ring, the analytic steady state K_eff / (K_eff + K_d) from the FE torso's effective
stiffness K_eff, measured in the open-loop FE experiment of the same case (stiff PD drive
on the leg lengths, `twin.fe_torso.run_fe_experiment`, slope of the pads' force against the
ring's measured displacement).
"""

import time
from pathlib import Path

import numpy as np

import jaxbrace as jb
from jaxbrace import twin
from jaxbrace.twin import fe_torso

from . import fe_analysis
from .files import write_csv, write_json, write_text_atomic

RINGS = ("B", "C", "D")
FE_COLUMNS = ["case", "ring", "controller", "fe_effective_stiffness_n_per_m", "predicted_final_error_pct",
              "position_final_error_pct", "stiffness_estimate_n_per_m", "peak_pad_pressure_kpa", "status"]


def _cases():
    return [("all_rings", (0, 1, 2))] + [(f"single_ring_{RINGS[k]}", (k,)) for k in range(3)]


def _settings(quick):
    """FE mesh and timing: the twin's default mesh, 1 s move + 1 s hold at 2 ms (quick: a
    coarse mesh, 0.6 s + 0.6 s)."""
    if quick:
        return fe_torso.TorsoShape(n_cross=2, n_height=4), 0.6, 0.6, 2e-3
    return fe_torso.TorsoShape(), 1.0, 1.0, 2e-3


def fe_effective_stiffness(brace, shape, moving, move, hold, dt):
    """(3,) N/m slope of the pads' x force on the torso against each ring's measured x
    displacement, open loop (PD on the leg lengths), with the rings `moving` driven."""
    params = fe_torso.FEParams(move_duration=move, hold=hold, timestep=dt, moving_rings=tuple(moving))
    run = fe_torso.run_fe_experiment(brace, shape, params)
    return np.array([row[0] for row in fe_analysis.stiffness_table(run, against="measured")])


def run_fe_case(base, brace, shape, moving, controller, gains, move, hold, dt):
    """One closed loop around the FE torso: returns (ClosedLoopRun, Scenario)."""
    disp = np.zeros(18)
    for k in moving:
        disp[6 * k] = -0.012
    n = int(round((move + hold) / dt))
    params = base._replace(brace=brace, controller=jb.with_npic_gains(base.controller, gains),
                           reference=jb.make_reference(disp, move))
    scenario = jb.Scenario(controller=controller, n_steps=n, dt=dt)
    plant = jb.FEPlant(brace, dt, shape=shape)
    run = jb.run_closed_loop(plant, jb.make_controller(params, scenario), n, params.sensors,
                             scenario.sensors, params.seed)
    return run, scenario


def _final_error_pct(traj, ring, window):
    """|x_d - x| / 12 mm * 100 averaged over the last `window` records (the FE contact chatters)."""
    err = np.asarray(traj.x_desired)[-window:, ring] - np.asarray(traj.x)[-window:, ring]
    return float(np.abs(err.mean()) / 0.012 * 100)


def run_mismatch(base, scenario, gain_set1, log):
    """The analytic plant (full brace, limb masses) under controllers whose IDC model differs."""
    brace = base.brace
    perfect = jb.perfect_model(brace)
    scale = lambda f: brace._replace(ring_mass=brace.ring_mass * f, ring_inertia=brace.ring_inertia * f)
    heavy_torso = base.torso._replace(mass=base.torso.mass * 4.0)
    cases = [
        ("exact brace model, torso mass unknown (default)", base, perfect),
        ("IDC model without limb masses", base, perfect._replace(brace=twin.massless_limbs(brace))),
        ("ring masses and inertias +10 %", base, perfect._replace(brace=scale(1.1))),
        ("ring masses and inertias -10 %", base, perfect._replace(brace=scale(0.9))),
        ("torso mass known to the controller", base, perfect._replace(torso_mass=base.torso.mass)),
        ("plant torso mass x4 (2 kg), unknown", base._replace(torso=heavy_torso), perfect),
        ("assumed torso mass x10 the plant's", base, perfect._replace(torso_mass=10.0 * base.torso.mass)),
    ]
    desired = np.array([float(base.controller.desired_mass[0]), float(base.controller.desired_damping[0]),
                        float(base.controller.desired_stiffness[0])])
    rows = []
    for name, plant_params, model in cases:
        for ctrl_name, k in [("PIC", 0.0), ("NPIC set1", gain_set1)]:
            log(f"  mismatch: {name}, {ctrl_name}")
            p = plant_params._replace(model=model, controller=jb.with_npic_gains(base.controller, k))
            traj, m = jb.simulate(p, scenario)
            theta = np.asarray(traj.theta_hat[-1]).mean(axis=0)
            rows.append(dict(
                case=name, controller=ctrl_name, status=jb.STATUS_NAMES[int(m.status)],
                position_final_error_pct=float(np.mean(m.position_final_error_pct)),
                position_mpe=float(np.mean(m.position_mpe)),
                impedance_mpe=float(np.mean([np.mean(m.mass_mpe), np.mean(m.damping_mpe), np.mean(m.stiffness_mpe)])),
                final_impedance_error_pct=float(np.mean(np.abs(theta - desired) / desired) * 100),
                peak_actuator_force_n=float(m.peak_actuator_force)))
    return rows


def _plots(out, fe_runs, pad_area):
    import matplotlib.pyplot as plt

    cases = list(dict.fromkeys(c for c, _ in fe_runs))
    # position error over time
    fig, axes = plt.subplots(len(cases), 3, figsize=(11, 2.3 * len(cases)), sharex=True, squeeze=False)
    for i, case in enumerate(cases):
        for (c, ctrl), (run, moving) in fe_runs.items():
            if c != case:
                continue
            tr = run.trajectory
            for r in range(3):
                ax = axes[i, r]
                ax.plot(tr.t, 1e3 * (np.asarray(tr.x_desired)[:, r] - np.asarray(tr.x)[:, r]), label=ctrl)
                ax.set_title(f"{case}, ring {RINGS[r]}" + ("" if r in moving else " (held)"), fontsize=8)
        axes[i, 0].set_ylabel("x_d - x (mm)")
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "fe_position_error.png", dpi=80)
    plt.close(fig)

    # impedance estimates, all rings
    fig, axes = plt.subplots(3, 3, figsize=(11, 7), sharex=True)
    for ctrl in ("PIC", "NPIC set1"):
        tr = fe_runs[("all_rings", ctrl)][0].trajectory
        for r in range(3):
            for j, lab in enumerate(("M^ (kg)", "C^ (N s/m)", "K^ (N/m)")):
                axes[j, r].plot(tr.t, np.asarray(tr.theta_hat)[:, r, j], label=ctrl)
                axes[j, r].set_ylabel(lab)
                axes[0, r].set_title(f"all_rings, ring {RINGS[r]}", fontsize=8)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "fe_impedance_estimates.png", dpi=80)
    plt.close(fig)

    # peak pad pressure per pad
    fig, axes = plt.subplots(1, len(cases), figsize=(3.2 * len(cases), 3), sharey=True)
    for ax, case in zip(np.atleast_1d(axes), cases):
        for j, ctrl in enumerate(("PIC", "NPIC set1")):
            run = fe_runs[(case, ctrl)][0]
            peak = np.maximum(run.extras["pad_normal_force"], 0).max(axis=0) / pad_area / 1e3
            ax.bar(np.arange(18) + 0.4 * j, peak, width=0.4, label=ctrl)
        ax.set_xticks(range(0, 18, 6), [f"ring {r}" for r in RINGS], fontsize=7)
        ax.set_title(case, fontsize=8)
    np.atleast_1d(axes)[0].set_ylabel("peak pad pressure (kPa)")
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "fe_pad_pressure.png", dpi=80)
    plt.close(fig)

    # actuator forces
    fig, axes = plt.subplots(1, len(cases), figsize=(3.2 * len(cases), 3), sharey=True)
    for ax, case in zip(np.atleast_1d(axes), cases):
        for ctrl in ("PIC", "NPIC set1"):
            tr = fe_runs[(case, ctrl)][0].trajectory
            ax.plot(tr.t, tr.tau_abs_max, label=ctrl, lw=0.8)
        ax.set_title(case, fontsize=8)
        ax.set_xlabel("time (s)")
    np.atleast_1d(axes)[0].set_ylabel("max |actuator force| (N)")
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "fe_actuator_forces.png", dpi=80)
    plt.close(fig)


def _table(columns, rows):
    fmt = lambda v: f"{v:.4g}" if isinstance(v, float) else str(v)
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r[c]) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def _report(path, summary):
    fe, mm = summary["fe_torso"], summary["mismatch"]
    s = summary["settings"]
    k_d = summary["desired_stiffness"]
    diffs = [abs(r["position_final_error_pct"] - r["predicted_final_error_pct"]) for r in fe
             if r["status"] != "diverged"]
    worst = max(diffs) if diffs else float("nan")
    cl = summary["fe_closed_loop_stiffness"]
    cl_gap = max(abs(r["predicted_from_closed_loop_pct"] - r["signed_final_error_pct"]) for r in cl)
    ref = {r["controller"]: r for r in mm if r["case"].startswith("exact brace model")}
    stable = [r for r in mm if r["status"] != "diverged"]
    pos_gap = max(abs(r["position_final_error_pct"] - ref[r["controller"]]["position_final_error_pct"]) for r in stable)
    imp_gap = max(abs(r["impedance_mpe"] - ref[r["controller"]]["impedance_mpe"]) for r in stable)
    diverged = sorted({r["case"] for r in mm if r["status"] == "diverged"})
    lines = [
        "# Closed loop around the FE torso, and the controller's model mismatch",
        "",
        "Generated by `python -m jaxbrace.experiments.closed_loop` (code: "
        f"`jaxbrace/experiments/closed_loop.py`) in {summary['seconds']:.0f} s; every number below comes "
        "from that run. Files: `fe_torso.csv`, `mismatch.csv`, `summary.json`, figures.",
        "",
        "The controller sees only measurements (plant -> sensors -> controller -> actuators -> plant): "
        "`jb.run_closed_loop` runs the same `controller_step` as `jb.simulate`, here around "
        "`jb.FEPlant`: the MuJoCo twin's brace (massless legs) with force-controlled legs pressing the "
        f"flexcomp torso (E = 10 kPa; mesh {s['n_cross']} x {s['n_height']} x {s['n_cross']} hexahedra) "
        "through 18 pads. The measured wrench of each ring is the sum of its six pads' contact forces "
        "(the moment channels read 0: a force sensor per ring). The controller's model is the twin's "
        f"brace; default sensors (ideal). Move: -12 mm in x over {s['move_s']:g} s, held {s['hold_s']:g} s, "
        f"control period {1e3 * s['dt']:g} ms. NPIC uses the paper's gain set 1.",
        "",
        "## FE torso: final position error against the analytic prediction",
        "",
        "K_eff is the FE torso's effective x stiffness at that ring, measured open loop in the same "
        "case (stiff PD drive on the leg lengths, least-squares slope of the pads' x force against the "
        "ring's measured x displacement). Predicted final error = K_eff / (K_eff + K_d) with "
        f"K_d = {k_d:g} N/m (stiff inner loop: K_d e = F = K_eff x). Measured final error: |x_d - x| / 12 mm "
        f"averaged over the last {1e3 * s['final_window_s']:g} ms. Stiffness estimate: the RLS K^ at the end "
        "(the estimator fits F = M e'' + C e' + K e on e = x_d - x, so for PIC it converges to the "
        "impedance the admittance filter imposes, K_d, not to the torso's K_eff).",
        "",
        _table(FE_COLUMNS, fe),
        "",
        f"Largest difference between measured and predicted final error: {worst:.2f} percentage points.",
        "",
        "Why they differ: the relation holds for the stiffness the closed loop actually meets. At the end "
        "of each closed-loop run the measured force over the ring's displacement, K_cl = F / x, put into "
        "the same relation, K_cl / (K_cl + K_d), gives the signed final error (x_d - x) / x_d to within "
        f"{cl_gap:.2f} percentage points in every case (table below; a negative value is a ring pulled "
        "past the target, where the torso's force falls as it moves): the "
        "controller does what the steady-state relation says; what changes is the torso's stiffness. "
        "The FE torso is not a per-ring spring: K_eff is a secant slope over the whole open-loop move "
        "under a stiff position drive, while the closed loop stops part of the way, under other forces "
        "at the other rings; in `all_rings` the torso, pinned only at its base, is pushed at three "
        "levels at once and largely moves with the brace, so rings C and D meet almost no stiffness "
        "(their K_eff is near zero or negative: the force falls while the ring moves on), and the "
        "prediction is not meaningful there.",
        "",
        _table(["case", "ring", "controller", "final_x_mm", "final_force_n", "closed_loop_stiffness_n_per_m",
                "predicted_from_closed_loop_pct", "signed_final_error_pct", "fe_effective_stiffness_n_per_m"],
               summary["fe_closed_loop_stiffness"]),
        "",
        "![position error](fe_position_error.png)",
        "",
        "![impedance estimates](fe_impedance_estimates.png)",
        "",
        "![peak pad pressure](fe_pad_pressure.png)",
        "",
        "![actuator forces](fe_actuator_forces.png)",
        "",
        "## Model mismatch on the analytic plant",
        "",
        "Plant: the full 18-DOF brace with limb masses and the analytic torso (configs), default "
        f"scenario ({summary['mismatch_scenario']['n_steps']} steps of {summary['mismatch_scenario']['dt']:g} s). "
        "Only the controller's IDC model changes (`SimParams.model`), except in the row where the "
        "plant's torso is 4x heavier and the controller is not told. `impedance_mpe`: mean of the Table 5 "
        "mass, damping and stiffness errors of the RLS estimates; `final_impedance_error_pct`: error of "
        "the final estimates against the desired impedance.",
        "",
        _table(["case", "controller", "status", "position_final_error_pct", "position_mpe", "impedance_mpe",
                "final_impedance_error_pct", "peak_actuator_force_n"], mm),
        "",
        f"Against the default row of the same controller, the stable rows move the final position error by "
        f"at most {pos_gap:.3f} percentage points and the mean impedance-estimate error by at most "
        f"{imp_gap:.2f} points: the position is set by K_T / (K_T + K_d), which no IDC model error changes, "
        "and the model errors show in the transients the RLS sees. "
        + (f"Diverged: {', '.join(diverged)} (the assumed torso mass enters the IDC as extra inertia while "
           "its inertial force is removed from the feed-forward one period late, an acceleration feedback "
           "that turns unstable when the assumed mass is large against the rings')." if diverged else
           "No row diverged."),
        "",
        "Regenerate: `python -m jaxbrace.experiments.closed_loop --out results` "
        "(`--quick`: coarse FE mesh, shorter runs).",
        "",
    ]
    write_text_atomic(path, "\n".join(lines))


def run_closed_loop(out_root="results", config_dir=None, quick=False, log=print):
    """Run the FE closed loops and the mismatch study, write <out_root>/closed_loop/; returns
    the summary dict (also summary.json)."""
    import matplotlib

    matplotlib.use("Agg")
    start = time.time()
    out = Path(out_root) / "closed_loop"
    out.mkdir(parents=True, exist_ok=True)
    setup = jb.load_setup(config_dir, controller="npic")
    base, scenario, cc = setup
    set1 = cc.gain_sets["set1"]
    k_d = float(base.controller.desired_stiffness[0])
    shape, move, hold, dt = _settings(quick)
    brace = twin.massless_limbs(base.brace)
    window = max(1, int(round(0.1 / dt)))

    fe_rows, fe_runs, keff, closed_rows = [], {}, {}, []
    for c, (case, moving) in enumerate(_cases()):
        log(f"[{c + 1}/5] FE torso, {case}: open-loop stiffness, then PIC and NPIC set 1")
        keff[case] = fe_effective_stiffness(brace, shape, moving, move, hold, dt)
        for ctrl, kind, gains in [("PIC", "pic", 0.0), ("NPIC set1", "npic", set1)]:
            run, _ = run_fe_case(base, brace, shape, moving, kind, gains, move, hold, dt)
            fe_runs[(case, ctrl)] = (run, moving)
            tr = run.trajectory
            status = jb.STATUS_NAMES[int(tr.status[-1])]
            normal = run.extras["pad_normal_force"].reshape(-1, 3, 6)
            for r in moving:
                k_eff = float(keff[case][r])
                fe_rows.append(dict(
                    case=case, ring=RINGS[r], controller=ctrl, fe_effective_stiffness_n_per_m=k_eff,
                    predicted_final_error_pct=100 * k_eff / (k_eff + k_d),
                    position_final_error_pct=_final_error_pct(tr, r, window),
                    stiffness_estimate_n_per_m=float(np.asarray(tr.theta_hat)[-1, r, 2]),
                    peak_pad_pressure_kpa=float(np.maximum(normal[:, r], 0).max() / fe_torso.PAD_AREA / 1e3),
                    status=status))
                x_end = float(np.asarray(tr.x)[-window:, r].mean())
                f_end = float(np.asarray(tr.force)[-window:, r].mean())
                k_cl = f_end / x_end if abs(x_end) > 1e-6 else float("nan")
                closed_rows.append(dict(case=case, ring=RINGS[r], controller=ctrl, final_x_mm=1e3 * x_end,
                                        final_force_n=f_end, closed_loop_stiffness_n_per_m=k_cl,
                                        predicted_from_closed_loop_pct=100 * k_cl / (k_cl + k_d),
                                        signed_final_error_pct=100 * (-0.012 - x_end) / -0.012,
                                        position_final_error_pct=fe_rows[-1]["position_final_error_pct"],
                                        fe_effective_stiffness_n_per_m=k_eff))
    write_csv(out / "fe_torso.csv", fe_rows, columns=FE_COLUMNS)

    log("[5/5] model mismatch on the analytic plant")
    mismatch_sc = scenario._replace(n_steps=2000) if quick else scenario
    mm_rows = run_mismatch(base, mismatch_sc, set1, log)
    write_csv(out / "mismatch.csv", mm_rows)
    _plots(out, fe_runs, fe_torso.PAD_AREA)

    summary = dict(
        fe_torso=fe_rows, fe_closed_loop_stiffness=closed_rows, mismatch=mm_rows, desired_stiffness=k_d,
        fe_effective_stiffness={k: v.tolist() for k, v in keff.items()},
        settings=dict(quick=quick, n_cross=shape.n_cross, n_height=shape.n_height, move_s=move, hold_s=hold,
                      dt=dt, final_window_s=window * dt),
        mismatch_scenario=dict(n_steps=mismatch_sc.n_steps, dt=mismatch_sc.dt, integrator=mismatch_sc.integrator),
        seconds=time.time() - start,
    )
    write_json(out / "summary.json", summary)
    _report(out / "REPORT.md", summary)
    log(f"done in {summary['seconds']:.0f} s: {out}/")
    return summary


def main(argv=None) -> int:
    """`python -m jaxbrace.experiments.closed_loop`: the same as `jaxbrace closed-loop` (flags and checks)."""
    from .cli import command_main

    return command_main("closed-loop")(argv)


if __name__ == "__main__":
    raise SystemExit(main())
