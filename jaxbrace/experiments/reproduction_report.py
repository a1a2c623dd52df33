"""Writes results/REPRODUCTION.md from the numbers of `jaxbrace reproduce`.

Every number and every verdict in the report is computed from this run's results, so
the text cannot drift from the numbers when the model or the configs change.
"""

import numpy as np

from jaxbrace import CONTACT_AREA_M2

from . import reproduction_verdicts as V
from .files import write_text_atomic
from .paper import IN_VIVO_STIFFNESS as IN_VIVO
from .paper import TABLE4_EQ40_MEAN as PAPER_TABLE4


def _fmt(x, digits=3):
    if isinstance(x, str):
        return x
    if x != 0 and (abs(x) < 1e-2 or abs(x) >= 1e5):
        return f"{x:.{digits}e}"
    return f"{x:.{digits}g}" if abs(x) < 1 else f"{x:.{max(digits - 1, 1)}f}"


def _table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_fmt(c) if not isinstance(c, str) else c for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _row(table5, ring, controller, gain_set):
    return next(r for r in table5 if r["ring"] == ring and r["controller"] == controller
                and r["gain_set"] == gain_set)


def _window_section(summary):
    w = summary.get("window")
    if not w:
        return []
    lo, hi = V.paper_range("PIC", "set1", 0)
    nlo, nhi = V.paper_range("NPIC", "set1", 0)
    w_lo, w_hi = w["window_for_paper_pic_s"]
    n_lo, n_hi = w["window_for_paper_npic_s"]
    longer = w["longest_window_s"] > w["full_window_s"]
    text = ("Table 5's means are over the whole record, and the paper does not say how long its record was. "
            "The mean over [0, T] of our error, against T (PIC and NPIC set 1, every ring"
            + (f"; windows to {w['longest_window_s']:g} s from a longer run of the same scenario" if longer else "")
            + f"; the {w['full_window_s']:g} s window equals Table 5 to {w['check_vs_table5']:.1e} percentage points): "
            f"PIC {V.fmt(w['pic_at_full_window'], 5)} % over our {w['full_window_s']:g} s"
            + (f", {V.fmt(w['pic_at_longest_window'], 5)} % over {w['longest_window_s']:g} s (tending to the "
               f"steady-state bound {V.fmt(summary['steady_state_bound_pct'], 5)} %)" if longer else "") + ". ")
    if w_lo is not None and w_hi is not None:
        text += (f"The paper's PIC rows ({V.fmt(lo)}-{V.fmt(hi)} %) are our PIC over a window of {w_lo:.2f}-{w_hi:.2f} s "
                 f"(the move lasts {V.fmt(w['move_duration_s'])} s; a window equal to the move gives "
                 f"{V.fmt(w['pic_at_move_window'], 4)} %): a horizon effect can explain them if the paper's mean "
                 "is taken over a shorter time than our record. ")
    if n_lo is not None and n_hi is not None:
        text += (f"The paper's NPIC rows ({V.fmt(nlo)}-{V.fmt(nhi)} %) would need a window of {n_lo:.2f}-{n_hi:.2f} s, "
                 f"and at every window NPIC set 1 and PIC differ by at most {V.fmt(w['max_abs_npic_minus_pic'], 2)} "
                 "percentage points: no single window gives the paper's PIC and NPIC rows together.")
    return ["## The evaluation window", "", text, "",
            "Figure `reproduction/window_position.png`; numbers `reproduction/window_position.csv` (window_s, then "
            "the mean position error in % per controller and ring).", ""]


def _high_k3_section(summary):
    hk = summary.get("high_k3")
    if not hk:
        return []
    rows = hk["rows"]
    stable = [r for r in rows if r["status"] != "diverged"]
    good = [r for r in stable if r["position_mpe"] < V.POSITION_CRITERION_PCT]
    ref = hk["reference"]
    a4 = summary.get("table4_analyses")
    push = (summary["torso_stiffness_x"] * a4["move_m"] / CONTACT_AREA_M2 / 1e3
            if a4 and summary.get("torso_stiffness_x") else None)
    nlo, nhi = V.paper_range("NPIC", "set1", 0)
    lines = ["## Gains with K3 >= 1: the only way found to the paper's NPIC position numbers", "",
             f"The tuning study (`results/tuning/REPORT.md`, section 3, 3 s runs) found position errors near the paper's "
             f"NPIC rows ({V.fmt(nlo)}-{V.fmt(nhi)} %) only with K3 >= {V.fmt(min(hk['k3_values']))} and K1 or K2 >= "
             f"{V.fmt(min(hk['partner_values']))}. Rerun here on the reproduction's "
             f"scenario ({len(rows)} points: K3 in {{{', '.join(V.fmt(k) for k in hk['k3_values'])}}}, one of K1, K2 in "
             f"{{{', '.join(V.fmt(k) for k in hk['partner_values'])}}}, the other 0, the same on every ring; "
             f"`reproduction/high_k3_gains.csv`): {len(rows) - len(stable)} diverge, {len(good)} get below "
             f"{V.POSITION_CRITERION_PCT:g} % (means over rings):", ""]
    lines.append(_table(["K1", "K2", "K3", "pos", "pos final", "mass", "damping", "stiffness", "K^ final (N/m)",
                         "F/e final (N/m)", "peak force / 6 cm^2 (kPa)", "peak actuator force (N)"],
                        [[r["k1"], r["k2"], r["k3"], r["position_mpe"], r["position_final_error_pct"], r["mass_mpe"],
                          r["damping_mpe"], r["stiffness_mpe"], r["stiffness_final_n_per_m"],
                          r["force_over_error_n_per_m"], r["peak_pressure_kpa"], r["peak_actuator_force_n"]]
                         for r in sorted(good, key=lambda r: r["position_mpe"])]))
    if "roundoff_probe" in hk:  # absent in a summary of before 2026-12-18
        amp = [r["roundoff_amplification"] for r in rows]
        sensitive = [r for r in rows if r["roundoff_amplification"] > hk["roundoff_sensitive"]]
        lines += ["", f"Round-off: rerun with every gain scaled by 1 + {hk['roundoff_probe']:.0e}, a row's "
                  f"numbers change by {V.span(amp, 2)} times that (`roundoff_amplification` in the CSV). "
                  f"{len(sensitive)} of the {len(rows)} rows amplify it more than {hk['roundoff_sensitive']:.0e} times "
                  f"({sum(r in good for r in sensitive)} of the {len(good)} in the table), so a round-off of 1e-15, "
                  "which another machine, XLA version or fusion brings, moves them by up to "
                  f"{max(amp) * 1e-15:.0e} relative (beyond the 1e-9 a rerun is held to): compare those rows "
                  "across such changes by their status and leading digits; the others are smooth in the gains."]
    if good:
        lines += ["", f"The cost: the stiffness estimate ends at {V.span([r['stiffness_final_n_per_m'] for r in good], 2)} "
                  f"N/m against K_d = {V.fmt(hk['desired_stiffness'])} N/m (errors "
                  f"{V.span([r['stiffness_mpe'] for r in good], 2)} %): a consistent estimator reports K^ = F/e "
                  f"(here K^ / (F/e) at the end is {V.span([r['stiffness_final_n_per_m'] / r['force_over_error_n_per_m'] for r in good], 3)}, "
                  "not settled in every run), and a small e makes it large; the mass and damping errors are "
                  f"{V.span([r['mass_mpe'] for r in good], 2)} % and {V.span([r['damping_mpe'] for r in good], 2)} %; "
                  f"the peak force over 6 cm^2 is {V.span([r['peak_pressure_kpa'] for r in good], 3)} kPa against PIC's "
                  f"{V.fmt(ref['pic_peak_pressure_kpa'])} kPa" + (f" (the torso spring's full push over the move, K_T x / 6 cm^2, is "
                  f"{V.fmt(push)} kPa)" if push else "") + ". "
                  "These gains make the loop a position controller through the estimator; they are not the paper's "
                  f"gains, and their stiffness errors are {V.span([r['stiffness_mpe'] / V.IMPEDANCE_CRITERION_PCT for r in good], 2)} "
                  f"times the paper's {V.IMPEDANCE_CRITERION_PCT:g} % impedance criterion."]
    return lines + [""]


def _table4_section(summary):
    t4 = summary["table4"]
    a = summary.get("table4_analyses")
    k_model = a["rows"][0]["model_k_n_per_m"] if a else IN_VIVO[0]
    move = f"-{1e3 * a['move_m']:.0f} mm " if a else ""
    lines = ["## Table 4: stiffness of the analytical model (Section 4.2)", "",
             f"Procedure: the brace tracks the {move}cubic under IDC; the interaction wrench is rebuilt from the "
             "recorded motion and actuator forces with Eq. (40), F_e = J^T tau - M qdd - C qd - G, and F_x is "
             "fitted against the ring displacement. The paper took its actuator forces from the Simscape MB-FE "
             "model; here they come from our own closed loop on the analytical model.", ""]
    if not a:
        return lines
    lines += [f"**This test is circular.** The same model generates the motion and inverts it: the plant's "
              "M, C, G are the ones Eq. (40) subtracts, so the rebuilt F_x equals the torso model's own force "
              f"(K_T x + C_T x' + M_T x'') to {a['circularity_residual_n']:.1e} N over the record. It checks the "
              "bookkeeping of Eq. (40) and the regression, not the brace dynamics or the torso stiffness, which is "
              "an input. Independent forces are in `results/mujoco/` (the MuJoCo twin).", "",
              f"Uncertainty: a parametric bootstrap over {a['n_records']} records with white force noise of "
              f"{V.fmt(a['noise_std_n'])} N ({a['noise_source']}; seed {a['seed']} + ring index), each refitted; the "
              "table gives the fit of the noise-free record +/- the bootstrap standard deviation [2.5 %, 97.5 %]. "
              f"The least-squares standard error of the slope ({V.span([r['stderr_n_per_m'] for r in t4], 2)} N/m, "
              "`table4_vs_paper.csv`) treats the residual as noise, but on a noise-free record the residual is the "
              "omitted damping and inertia terms.", ""]
    rows = []
    for r, t, p in zip(a["rows"], t4, PAPER_TABLE4):
        rows.append([r["ring"],
                     f"{r['linear_k_n_per_m']:.1f} +/- {r['linear_k_boot_std']:.1f} "
                     f"[{r['linear_k_boot_p2.5']:.1f}, {r['linear_k_boot_p97.5']:.1f}]",
                     t["through_origin_n_per_m"],
                     f"{r['impedance_k_n_per_m']:.2f} +/- {r['impedance_k_boot_std']:.1f} "
                     f"[{r['impedance_k_boot_p2.5']:.1f}, {r['impedance_k_boot_p97.5']:.1f}]",
                     f"{V.fmt(r['impedance_c_ns_per_m'], 4)} / {V.fmt(r['impedance_m_kg'], 4)}",
                     r["model_k_n_per_m"], p, f"{IN_VIVO[0]} +/- {IN_VIVO[1]}"])
    lines.append(_table(["ring", "F = k x + b: k (N/m)", "through origin (N/m)", "F = K x + C x' + M x'': K (N/m)",
                         "C (N s/m) / M (kg)", "model K_T (N/m)", "paper (N/m)", "in vivo (N/m)"], rows))
    lin = [r["linear_k_n_per_m"] for r in a["rows"]]
    imp = [r["impedance_k_n_per_m"] for r in a["rows"]]
    sd = [r["linear_k_boot_std"] for r in a["rows"]]
    lines += ["", f"The paper's procedure (slope against x alone) gives {V.span(lin, 5)} N/m, "
              f"{V.span([k_model - k for k in lin], 3)} N/m below the model's "
              f"{V.fmt(k_model, 6)} N/m: F_x also carries the torso damping and inertia, which correlate with x "
              f"during the move. That bias is {V.fmt((k_model - np.mean(lin)) / np.mean(sd), 2)} bootstrap standard "
              f"deviations. Regressing on [x, x', x''] returns the model's K to {V.fmt(max(abs(k - k_model) for k in imp), 2)} "
              f"N/m (and its C, M) on the noise-free record. The paper's {V.span(PAPER_TABLE4, 4)} N/m came from its "
              "Simscape forces, which we do not have; `reproduction/table4_regression.csv`.", ""]
    return lines


def write_report(path, summary, params, gain_sets, scenario):
    t5 = summary["table5"]
    bound = summary["steady_state_bound_pct"]
    ctrl, torso = params.controller, params.torso
    k_t, c_t = float(torso.stiffness[0, 0]), float(torso.damping[0, 0])
    imp = [float(ctrl.desired_mass[0]), float(ctrl.desired_damping[0]), float(ctrl.desired_stiffness[0])]
    idc = [float(ctrl.idc_kp[0]), float(ctrl.idc_kd[0]), float(ctrl.idc_kp[3]), float(ctrl.idc_kd[3])]
    same_k = all(np.allclose(a, a.reshape(-1)[0]) for a in (np.asarray(torso.stiffness[:, 0]), np.asarray(torso.damping[:, 0])))
    a4 = summary.get("table4_analyses")
    move_mm = 1e3 * a4["move_m"] if a4 else float("nan")
    crit = V.POSITION_CRITERION_PCT
    ok_final = [r["position_final_error_pct"] for r in t5 if r["status"] != "diverged"
                and not (r["controller"] == "PIC" and r["gain_set"] == "set2")]
    wrench_sensor = params.sensors.wrench
    noise, alpha = float(np.max(wrench_sensor.noise_std)), float(wrench_sensor.filter_alpha)
    lines = [
        "# Reproduction of the paper's Sections 4.2-4.3 on the analytical model",
        "",
        "Generated by `jaxbrace reproduce` (code: `jaxbrace/experiments/reproduce.py`, "
        "`reproduction_analyses.py`, verdicts in `reproduction_verdicts.py`); every number and verdict below "
        f"comes from that run ({summary['seconds']:.0f} s on this machine). Files: `results/reproduction/` "
        "(`table5.csv`, `table4.csv`, the same beside the paper's numbers in `table5_vs_paper.csv` and "
        "`table4_vs_paper.csv`, `table4_regression.csv`, `sensitivity.csv`, `position_variants.csv`, "
        "`window_position.csv`, `high_k3_gains.csv`, `summary.json`, figures).",
        "",
        f"Scenario: every moving ring follows a rest-to-rest cubic to -{move_mm:.0f} mm in x of {{A}} over "
        f"{float(params.reference.move_duration):g} s, every other DOF is held at 0 by the IDC; {scenario.n_steps} control "
        f"periods of {scenario.dt:g} s ({scenario.n_steps * scenario.dt:g} s), plant integrated with "
        f"{scenario.integrator.replace('_', ' ')}; {V.integrator_sentence(summary)}. "
        f"Torso: K_x = {V.fmt(k_t, 6)} N/m and C_x = {V.fmt(c_t)} N s/m" + (" at every level" if same_k else " at T11")
        + f"; the full 18-DOF brace with limb masses; desired impedance {V.fmt(imp[0])} kg, {V.fmt(imp[1])} N s/m, "
        f"{V.fmt(imp[2])} N/m; IDC gains {V.fmt(idc[0])}/{V.fmt(idc[1])} (translations) and "
        f"{V.fmt(idc[2])}/{V.fmt(idc[3])} (rotations).",
        "",
        "## Verdicts on the claims of Table 5",
        "",
        "Each claim is tested on the baseline and on every row of the sensitivity table below. 'holds' / 'does "
        "not hold': the same outcome in every run; an ordering claim whose order reverses inside the sensitivity "
        "table is 'no material difference'; another claim whose outcome changes 'depends on the unstated "
        "parameters'.",
        "",
        _table(["claim", "verdict", "why"], [(v["claim"], v["verdict"], v["why"]) for v in summary["verdicts"]]
               if "verdicts" in summary else V.verdicts(summary)),
        "",
        "## The steady-state relation (reading notes) on the full model",
        "",
        f"With a stiff inner loop PIC settles where K_d e = F_e = K_T x, i.e. a position error of "
        f"K_T/(K_T + K_d) = {bound:.3f} % of the move. Measured final errors on the 18-DOF model: "
        + ", ".join(f"{r['controller']} {r['gain_set']} {r['ring']}: {r['position_final_error_pct']:.3f} %"
                    for r in t5 if r["status"] == "ok" and not (r["controller"] == "PIC" and r["gain_set"] == "set2"))
        + (f". Every stable run ends within {V.fmt(max(abs(x - bound) for x in ok_final), 2)} percentage points of the "
           "bound. " if ok_final else ". ")
        + "`tests/test_closed_loop.py` checks it for three torso stiffnesses at once under vmap.",
        "",
        "## Table 5: mean percentage error, ours beside the paper's",
        "",
        "Definition: mean over all time steps of |desired - actual| / |desired| x 100; for the position the "
        f"denominator is the {move_mm:.0f} mm move (x_d(0) = 0 makes the paper's literal formula undefined). The "
        f"paper normalises the same way: its design criterion is \"smaller than 4% (0.48mm)\" (Section 4.3), "
        f"and 0.48 mm is 4 % of its 12 mm move (ours: {move_mm:.0f} mm). 'final' is the error at the last step. Over what time the paper "
        "averages is not stated: see 'The evaluation window'.",
        "",
    ]
    rows = []
    for r in t5:
        rows.append([r["ring"], r["controller"], r["gain_set"], r["status"],
                     r["position_mpe"], r["paper_position_mpe"], r["position_final_error_pct"],
                     r["mass_mpe"], r["paper_mass_mpe"], r["damping_mpe"], r["paper_damping_mpe"],
                     r["stiffness_mpe"], r["paper_stiffness_mpe"]])
    lines += [_table(["ring", "ctrl", "gains", "status", "pos", "pos (paper)", "pos final", "mass", "mass (paper)",
                      "damping", "damping (paper)", "stiffness", "stiffness (paper)"], rows), ""]
    lines += [
        "A diverged run's numbers are those of the state frozen at divergence (the rollout reports "
        "status instead of NaN); they are not comparable with the paper's.",
        "",
        "Figures: `reproduction/fig07_position_set1.png`, `fig11_position_set2.png` (x of the three rings, "
        "desired / PIC / NPIC), `fig08..10_estimates_set1_*.png`, `fig12..14_estimates_set2_*.png` "
        "(M^, C^, K^ against the desired values per ring).",
        "",
    ]
    lines += _window_section(summary)
    lines += _high_k3_section(summary)
    lines += _table4_section(summary)
    lines += [
        "## Unstated parameters and the values chosen",
        "",
        _table(["parameter", "value here", "where"], [
            ["move duration of the cubic", f"{float(params.reference.move_duration):g} s", "configs/scenario.toml"],
            ["simulated time, time step", f"{scenario.n_steps * scenario.dt:g} s, {scenario.dt:g} s", "configs/scenario.toml"],
            ["integrator", scenario.integrator, "configs/scenario.toml"],
            ["RLS forgetting factor lambda", _fmt(float(ctrl.rls.forgetting), 4), "configs/controller.toml"],
            ["RLS theta(0)", str(np.asarray(ctrl.rls.theta0[0]).tolist()), "configs/controller.toml"],
            ["RLS P(0) (diagonal)", str(np.asarray(ctrl.rls.covariance0[0]).tolist()), "configs/controller.toml"],
            ["RLS anti-wind-up", "trace(P) <= trace(P(0))", "jaxbrace/_rls.py"],
            ["e'' in the regressor", scenario.acceleration_source + " (plant acceleration of the previous period)"
             if scenario.acceleration_source == "model" else scenario.acceleration_source, "configs/controller.toml"],
            ["torso mass M_T", f"{V.fmt(float(torso.mass[0, 0]))} kg per translational DOF", "configs/torso.toml"],
            ["torso y, z and rotational stiffness/damping", "see configs/torso.toml", "configs/torso.toml"],
            ["measured wrench", ("exact, no noise or filter (options exist)" if noise == 0 and alpha == 1 else
                                 f"noise {V.fmt(noise)} N, filter coefficient {V.fmt(alpha)}"), "configs/sensors.toml"],
            ["Eq. (30) sign", "F_m - F_ref (the printed sign is inconsistent with Eq. (28))", "jaxbrace/_control.py"],
        ]),
        "",
        "## Sensitivity of the conclusions to the unstated parameters",
        "",
        "Each row changes one parameter from the defaults (means over the three rings, %).",
        "",
        _table(["parameter", "value", "controller", "status", "pos", "pos final", "mass", "damping", "stiffness"],
               [[r["parameter"], r["value"], r["controller"], r["status"], r["position_mpe"],
                 r["position_final_error_pct"], r["mass_mpe"], r["damping_mpe"], r["stiffness_mpe"]]
                for r in summary["sensitivity"]]),
        "",
        V.sensitivity_reading(summary) + " Gain set 2: see its status column.",
        "",
        "## What does move position tracking",
        "",
        f"The analytical model has no pads: its 'pressure' is the x force divided by the paper's "
        f"{CONTACT_AREA_M2 * 1e4:g} cm^2 contact area.",
        "",
        _table(["variant", "status", "pos final", "pos", "final force (N)", f"final force / {CONTACT_AREA_M2 * 1e4:g} cm^2 (kPa)"],
               [[r["variant"], r["status"], r["position_final_error_pct"], r["position_mpe"], r["final_force_n"],
                 r["final_pressure_kpa"]] for r in summary["variants"]]),
        "",
    ]
    e = crit / 100
    kd_needed = k_t * (1 - e) / e
    f_full = k_t * move_mm * 1e-3
    lines += [
        "A stiffer desired impedance or force tracking buys position accuracy with interaction force: a final "
        f"error below the {crit:g} % criterion needs K_d > K_T (1 - e)/e = {V.fmt(kd_needed)} N/m at e = {crit:g} % "
        f"({V.fmt(kd_needed / imp[2])} x the stated K_d; a position controller in all but name) or a force "
        f"reference, and the force then approaches what the torso spring needs at {move_mm:.0f} mm "
        f"({f_full:.1f} N, {f_full / CONTACT_AREA_M2 / 1e3:.0f} kPa as force / {CONTACT_AREA_M2 * 1e4:g} cm^2).",
        "",
    ]
    write_text_atomic(path, "\n".join(lines) + "\n")
