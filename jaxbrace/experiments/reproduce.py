"""`jaxbrace reproduce`: the paper's Sections 4.2-4.3 on the analytical model.

Writes to results/reproduction/ (tables, figures) and results/REPRODUCTION.md.
PIC is run as NPIC with K1 = K2 = K3 = 0, which is the same controller (tested in
tests/test_closed_loop.py) and shares one compiled rollout with both gain sets.
"""

import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxbrace import STATUS_NAMES, X_INDICES, dynamics_terms, load_setup
from jaxbrace import simulate, with_npic_gains

from .files import write_csv, write_json
from .paper import IN_VIVO_STIFFNESS as IN_VIVO
from .paper import RINGS, SGP, TABLE4_EQ40_MEAN as PAPER_TABLE4
from .paper import TABLE5 as PAPER_TABLE5


def _with_gains(params, k):
    return params._replace(controller=with_npic_gains(params.controller, k))


def _np(tree):
    return jax.tree.map(np.asarray, tree)


def run_table5(params, gain_sets, scenario):
    """PIC, NPIC set 1, NPIC set 2 on the default configs: trajectories and metrics."""
    runs = {}
    for name, k in [("PIC", 0.0), ("NPIC set1", gain_sets["set1"]), ("NPIC set2", gain_sets["set2"])]:
        traj, metrics = simulate(_with_gains(params, k), scenario)
        runs[name] = (_np(traj), _np(metrics))
    return runs


def run_table4(params, scenario):
    """Section 4.2: stiffness per ring from Eq. (40) on an IDC-tracked -12 mm cubic.

    The interaction wrench is rebuilt from the recorded motion and actuator forces,
    F_e = J^T tau - M qdd - C qd - G, then F_x is fitted against the displacement.
    """
    sc = scenario._replace(controller="idc", record_full=True)
    traj, _ = simulate(params, sc)
    q, qd, qdd, tau = traj.full

    @jax.jit
    def interaction(q, qd, qdd, tau):
        terms = dynamics_terms(params.brace, q, qd)
        return terms.jacobian.T @ tau - terms.mass @ qdd - terms.bias

    wrench = np.asarray(jax.vmap(interaction)(q, qd, qdd, tau))
    x = np.asarray(q)[:, list(X_INDICES)]
    fx = wrench[:, list(X_INDICES)]
    rows = []
    for r in range(3):
        a = np.stack([x[:, r], np.ones_like(x[:, r])], axis=1)
        coef, res, *_ = np.linalg.lstsq(a, fx[:, r], rcond=None)
        dof = len(x) - 2
        sigma2 = float(res[0]) / dof if res.size else 0.0
        cov = sigma2 * np.linalg.inv(a.T @ a)
        rows.append(dict(ring=SGP[r], stiffness_n_per_m=float(coef[0]),
                         stderr_n_per_m=float(np.sqrt(cov[0, 0])), intercept_n=float(coef[1]),
                         through_origin_n_per_m=float(x[:, r] @ fx[:, r] / (x[:, r] @ x[:, r]))))
    return rows, dict(x=x, fx=fx, t=np.asarray(traj.t), full=(np.asarray(q), np.asarray(qd), np.asarray(qdd)))


def run_sensitivity(params, gain_sets, scenario, log, quick=False):
    """Each unstated parameter varied alone; returns a list of result rows (quick: baseline only)."""
    ctrl = params.controller
    desired = jnp.stack([ctrl.desired_mass, ctrl.desired_damping, ctrl.desired_stiffness], -1)
    variants = [("baseline", "-", params, scenario)]
    variants.append(("integrator", "rk4", params, scenario._replace(integrator="rk4")))
    variants.append(("RLS theta(0)", "desired [50, 500, 3500]",
                     params._replace(controller=ctrl._replace(rls=ctrl.rls._replace(theta0=desired))), scenario))
    frozen = ctrl.rls._replace(theta0=desired, covariance0=ctrl.rls.covariance0 * 1e-8,
                               covariance_max_trace=ctrl.rls.covariance_max_trace * 1e-8)
    variants.append(("RLS theta(0) and P(0)", "desired, P(0) x1e-8 (estimator frozen)",
                     params._replace(controller=ctrl._replace(rls=frozen)), scenario))
    for f in (1e-2, 1e2):
        rls = ctrl.rls._replace(covariance0=ctrl.rls.covariance0 * f,
                                covariance_max_trace=ctrl.rls.covariance_max_trace * f)
        variants.append(("RLS P(0)", f"x{f:g}", params._replace(controller=ctrl._replace(rls=rls)), scenario))
    for lam in (0.99, 1.0):
        rls = ctrl.rls._replace(forgetting=jnp.asarray(lam))
        variants.append(("RLS lambda", f"{lam:g}", params._replace(controller=ctrl._replace(rls=rls)), scenario))
    for m in (0.0, 2.0):
        torso = params.torso._replace(mass=params.torso.mass.at[:, :3].set(m))
        variants.append(("torso mass M_T", f"{m:g} kg", params._replace(torso=torso), scenario))
    for d in (1.0, 3.0):
        ref = params.reference._replace(move_duration=jnp.asarray(d))
        variants.append(("move duration", f"{d:g} s", params._replace(reference=ref), scenario))
    variants.append(("e'' source", "difference", params, scenario._replace(acceleration_source="difference")))
    if quick:
        variants = variants[:1]
    rows = []
    for group, value, p, sc in variants:
        log(f"  sensitivity: {group} = {value}")
        for name, k in [("PIC", 0.0), ("NPIC set1", gain_sets["set1"]), ("NPIC set2", gain_sets["set2"])]:
            _, m = simulate(_with_gains(p, k), sc)
            m = _np(m)
            rows.append(dict(parameter=group, value=value, controller=name,
                             status=STATUS_NAMES[int(m.status)],
                             position_mpe=float(m.position_mpe.mean()),
                             position_final_error_pct=float(m.position_final_error_pct.mean()),
                             mass_mpe=float(m.mass_mpe.mean()), damping_mpe=float(m.damping_mpe.mean()),
                             stiffness_mpe=float(m.stiffness_mpe.mean())))
    return rows


def run_variants(params, scenario):
    """What does move the steady-state position: K_d and force tracking, with their force cost."""
    rows = []
    for k_d in (3500.0, 10000.0, 35000.0, 100000.0):
        c = params.controller._replace(desired_stiffness=jnp.full(3, k_d))
        _, m = simulate(_with_gains(params._replace(controller=c), 0.0), scenario)
        m = _np(m)
        rows.append(dict(variant=f"PIC, K_d = {k_d:g} N/m", status=STATUS_NAMES[int(m.status)],
                         position_final_error_pct=float(m.position_final_error_pct.mean()),
                         position_mpe=float(m.position_mpe.mean()),
                         final_force_n=float(m.final_force.mean()),
                         final_pressure_kpa=float(m.final_pressure_kpa.mean())))
    _, m = simulate(params, scenario._replace(controller="pic_force"))
    m = _np(m)
    f_ref = float(np.mean(params.controller.force_reference))
    rows.append(dict(variant=f"PIC with force tracking, F_ref = {f_ref:g} N", status=STATUS_NAMES[int(m.status)],
                     position_final_error_pct=float(m.position_final_error_pct.mean()),
                     position_mpe=float(m.position_mpe.mean()),
                     final_force_n=float(m.final_force.mean()),
                     final_pressure_kpa=float(m.final_pressure_kpa.mean())))
    return rows


def _plot_positions(runs, names, title, path):
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(10, 3.2), sharey=True)
    for r, ax in enumerate(axes):
        traj = runs[names[0]][0]
        ax.plot(traj.t, 1e3 * traj.x_desired[:, r], "k--", lw=1.2, label="desired")
        for name in names:
            tr, m = runs[name]
            label = name if int(m.status) == 0 else f"{name} ({STATUS_NAMES[int(m.status)]})"
            ax.plot(tr.t, 1e3 * tr.x[:, r], label=label)
        ax.set_title(f"ring {RINGS[r]}")
        ax.set_xlabel("time (s)")
        ax.set_ylim(-14, 2)
    axes[0].set_ylabel("x position (mm)")
    axes[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _plot_estimates(runs, names, ring, desired, title, path):
    import matplotlib.pyplot as plt

    labels = ("M^ (kg)", "C^ (N s/m)", "K^ (N/m)")
    fig, axes = plt.subplots(1, 3, figsize=(10, 3.2))
    for i, ax in enumerate(axes):
        t = runs[names[0]][0].t
        ax.axhline(desired[i], color="k", ls="--", lw=1.2, label="desired")
        for name in names:
            tr, m = runs[name]
            label = name if int(m.status) == 0 else f"{name} ({STATUS_NAMES[int(m.status)]})"
            ax.plot(t, tr.theta_hat[:, ring, i], label=label)
        ax.set_ylabel(labels[i])
        ax.set_xlabel("time (s)")
        lo, hi = -0.5 * desired[i], 2.0 * desired[i]
        ax.set_ylim(lo, hi)
    axes[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _plot_table4(data, rows, path):
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    for r in range(3):
        ax.plot(-1e3 * data["x"][:, r], -data["fx"][:, r], lw=1,
                label=f"{SGP[r]}: {rows[r]['stiffness_n_per_m']:.0f} N/m")
    xs = np.linspace(0, 12, 10)
    ax.plot(xs, IN_VIVO[0] * xs * 1e-3, "k--", lw=1, label="in vivo 2758 N/m")
    ax.set_xlabel("ring displacement -x (mm)")
    ax.set_ylabel("interaction force -F_x (N), Eq. (40)")
    ax.legend(fontsize=7)
    ax.set_title("Section 4.2: force vs displacement, analytical model", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _plot_window(rows, window, path):
    import matplotlib.pyplot as plt

    t = np.array([r["window_s"] for r in rows])
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for name, style in (("PIC", "-"), ("NPIC_set1", "--")):
        for r, s in enumerate(SGP):
            ax.plot(t, [row[f"{name}_{s}"] for row in rows], style, lw=1.2 if r == 0 else 0.8,
                    label=f"{name.replace('_', ' ')}" if r == 0 else None)
    lo, hi = (min(PAPER_TABLE5[(s, "PIC", "set1")][0] for s in SGP), max(PAPER_TABLE5[(s, "PIC", "set1")][0] for s in SGP))
    ax.axhspan(lo, hi, color="C1", alpha=0.2, label="paper PIC (set 1)")
    lo, hi = (min(PAPER_TABLE5[(s, "NPIC", "set1")][0] for s in SGP), max(PAPER_TABLE5[(s, "NPIC", "set1")][0] for s in SGP))
    ax.axhspan(lo, hi, color="C2", alpha=0.2, label="paper NPIC (set 1)")
    ax.axvline(window["full_window_s"], color="k", lw=0.8, ls=":", label="our horizon")
    ax.set_xlabel("averaging window T (s): mean over [0, T]")
    ax.set_ylabel("mean position error (% of the move)")
    ax.legend(fontsize=7)
    ax.set_title("Table 5's position MPE against the averaging window (three rings overlap)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def run_analyses(params, gain_sets, scenario, runs, t4data, out, log, quick=False):
    """Window study, NPIC with K3 >= 1, Table 4 regressions and bootstrap; writes their CSVs.

    quick: the window study uses the Table 5 runs only and the K3 >= 1 grid is skipped.
    Returns the summary entries (dict).
    """
    from . import reproduction_analyses as A

    log("  analyses: mean position error against the averaging window")
    window, window_rows = A.run_window_study(params, gain_sets, scenario, runs, quick=quick)
    write_csv(out / "window_position.csv", window_rows)
    _plot_window(window_rows, window, out / "window_position.png")
    high_k3 = None
    if not quick:
        log(f"  analyses: NPIC with K3 >= 1 ({len(A.high_k3_grid())} gain points, one vmapped batch)")
        high_k3 = A.run_high_k3_gains(params, scenario, runs["PIC"][1])
        write_csv(out / "high_k3_gains.csv", high_k3["rows"])
    log("  analyses: Table 4 regressions and bootstrap")
    t4 = A.run_table4_analyses(params, t4data)
    write_csv(out / "table4_regression.csv", t4["rows"])
    return dict(window=window, high_k3=high_k3, table4_analyses=t4,
                gain_sets={k: np.asarray(v).tolist() for k, v in gain_sets.items()},
                torso_stiffness_x=float(params.torso.stiffness[0, 0]),
                desired_stiffness_x=float(params.controller.desired_stiffness[0]))




def run_reproduce(out_root="results", config_dir=None, quick=False, log=print):
    """Run everything and write the files; returns a dict of the headline numbers.

    out_root: the results tree (writes `reproduction/` and `REPRODUCTION.md` in it);
    config_dir: a folder of TOML files overriding the packaged configs (`jb.config_paths`);
    quick: the sensitivity table keeps only its baseline row (~4x faster).
    """
    import matplotlib

    matplotlib.use("Agg")
    start = time.time()
    out_root = Path(out_root)
    out = out_root / "reproduction"
    out.mkdir(parents=True, exist_ok=True)
    params, scenario, controller_config = load_setup(config_dir, controller="npic")
    gain_sets = controller_config.gain_sets

    log(f"[1/5] Table 5 runs: PIC, NPIC set 1, NPIC set 2 ({scenario.n_steps} steps, {scenario.integrator})")
    runs = run_table5(params, gain_sets, scenario)
    table5 = []
    for r in range(3):
        for name, ctrl_name, sets in [("PIC", "PIC", ("set1", "set2")), ("NPIC set1", "NPIC", ("set1",)),
                                      ("NPIC set2", "NPIC", ("set2",))]:
            m = runs[name][1]
            for gs in sets:
                paper = PAPER_TABLE5[(SGP[r], ctrl_name, gs)]
                table5.append(dict(
                    ring=SGP[r], controller=ctrl_name, gain_set=gs,
                    position_mpe=float(m.position_mpe[r]), mass_mpe=float(m.mass_mpe[r]),
                    damping_mpe=float(m.damping_mpe[r]), stiffness_mpe=float(m.stiffness_mpe[r]),
                    position_final_error_pct=float(m.position_final_error_pct[r]),
                    status=STATUS_NAMES[int(m.status)],
                    paper_position_mpe=paper[0], paper_mass_mpe=paper[1],
                    paper_damping_mpe=paper[2], paper_stiffness_mpe=paper[3],
                ))
    table5_columns = ["ring", "controller", "gain_set", "position_mpe", "mass_mpe", "damping_mpe",
                      "stiffness_mpe", "position_final_error_pct"]
    write_csv(out / "table5.csv", [{k: r[k] for k in table5_columns} for r in table5])
    write_csv(out / "table5_vs_paper.csv", table5)

    log("[2/5] Table 4: stiffness from Eq. (40) on an IDC-tracked cubic")
    table4, t4data = run_table4(params, scenario)
    write_csv(out / "table4.csv", [dict(ring=r["ring"], stiffness_n_per_m=r["stiffness_n_per_m"])
                                    for r in table4])
    write_csv(out / "table4_vs_paper.csv", [dict(r, paper_n_per_m=p) for r, p in zip(table4, PAPER_TABLE4)])

    log("[3/5] figures 7-14")
    _plot_positions(runs, ["PIC", "NPIC set1"], "Fig. 7 analogue: x position, gain set 1", out / "fig07_position_set1.png")
    _plot_positions(runs, ["PIC", "NPIC set2"], "Fig. 11 analogue: x position, gain set 2", out / "fig11_position_set2.png")
    desired = [float(params.controller.desired_mass[0]), float(params.controller.desired_damping[0]),
               float(params.controller.desired_stiffness[0])]
    for r in range(3):
        _plot_estimates(runs, ["PIC", "NPIC set1"], r, desired,
                        f"Fig. {8 + r} analogue: RLS estimates, {SGP[r]}, gain set 1", out / f"fig{8 + r:02d}_estimates_set1_{SGP[r].lower()}.png")
        _plot_estimates(runs, ["PIC", "NPIC set2"], r, desired,
                        f"Fig. {12 + r} analogue: RLS estimates, {SGP[r]}, gain set 2", out / f"fig{12 + r}_estimates_set2_{SGP[r].lower()}.png")
    _plot_table4(t4data, table4, out / "table4_force_displacement.png")

    log("[4/5] sensitivity to the unstated parameters")
    sens = run_sensitivity(params, gain_sets, scenario, log, quick=quick)
    write_csv(out / "sensitivity.csv", sens)
    variants = run_variants(params, scenario)
    write_csv(out / "position_variants.csv", variants)
    analyses = run_analyses(params, gain_sets, scenario, runs, t4data, out, log, quick=quick)

    log("[5/5] report")
    k_t = float(params.torso.stiffness[0, 0])
    k_d = float(params.controller.desired_stiffness[0])
    summary = dict(
        steady_state_bound_pct=100 * k_t / (k_t + k_d),
        table5=table5, table4=table4, sensitivity=sens, variants=variants,
        scenario=dict(n_steps=scenario.n_steps, dt=scenario.dt, integrator=scenario.integrator,
                      move_duration=float(params.reference.move_duration)),
        seconds=time.time() - start,
    )
    summary.update(analyses)
    from .reproduction_verdicts import verdicts

    summary["verdicts"] = [dict(claim=c, verdict=v, why=w) for c, v, w in verdicts(summary)]
    write_json(out / "summary.json", summary)
    from .reproduction_report import write_report

    write_report(out_root / "REPRODUCTION.md", summary, params, gain_sets, scenario)
    log(f"done in {summary['seconds']:.0f} s: {out}/ and {out_root / 'REPRODUCTION.md'}")
    return summary
