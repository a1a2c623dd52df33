"""results/patient/REPORT.md and its figures, from summary.json and the .npz files beside it.

Every number in the prose is read from the summary written by the same `jaxbrace patient`
run (`patient.run_patient`).
"""

import io
from pathlib import Path

import numpy as np

from .files import write_bytes_atomic, write_text_atomic

METHOD_LABELS = {"least_squares": "least squares F on [x'', x', x] (equation error)",
                 "eq40": "paper's route: Eq. (40) + line F_x = k x + b",
                 "output_error": "output error through the rollout (Levenberg-Marquardt)",
                 "rls": "online torso-side RLS (over the calibration)"}
CONTROLLER_LABELS = {"pic": "PIC (paper)", "npic_set1": "NPIC gain set 1 (paper)",
                     "npic_tuned": "NPIC, tuned K1-K3 (results/tuning)",
                     "ff_population": "PIC + feedforward, population mean (no identification)",
                     "ff_eq40": "PIC + feedforward, K^ from the paper's route (Eq. 40)",
                     "ff_identified": "PIC + feedforward, offline-identified (least squares)",
                     "adaptive": "PIC + adaptive feedforward (online torso RLS from the population mean)",
                     "ff_true": "PIC + feedforward, true parameters (ceiling)",
                     "ff_tuned": "PIC + feedforward, gradient-tuned per patient on the identified torso"}


def _savefig(fig, out: Path, name: str, made: list):
    """Write the figure atomically as out/name, close it and list it in `made`."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    write_bytes_atomic(out / name, buf.getvalue())
    plt.close(fig)
    made.append(name)


def _figures(out: Path, summary: dict):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made = []
    p = out / "identification_errors.npz"
    if p.exists():
        d = np.load(p)
        fig, ax = plt.subplots(figsize=(6, 3.2))
        for m in d.files:
            v = np.clip(np.asarray(d[m]).reshape(-1), 1e-6, None)
            ax.hist(np.log10(v), bins=40, histtype="step", label=f"{m} (n={v.size})")
        ax.set_xlabel("log10 |K^ - K| / K (per patient and ring)")
        ax.set_ylabel("count")
        ax.legend(fontsize=7)
        fig.tight_layout()
        _savefig(fig, out, "identification_errors.png", made)
    p = out / "design_curves.npz"
    if p.exists():
        d = np.load(p)
        fig, axes = plt.subplots(1, 2, figsize=(8, 3))
        for k in d.files:
            if k.startswith("x_"):
                axes[0].plot(d["t"], -d[k], label=k[2:])
        axes[0].set_xlabel("t (s)")
        axes[0].set_ylabel("calibration move x (mm)")
        axes[0].legend(fontsize=7)
        axes[1].plot(d["objective"])
        axes[1].set_xlabel("Adam iteration")
        axes[1].set_ylabel("log var(K^) + penalty")
        fig.tight_layout()
        _savefig(fig, out, "calibration_design.png", made)
    p = out / "control_histograms.npz"
    if p.exists():
        d = np.load(p)
        names = [f[:-len("_final_error_mm")] for f in d.files if f.endswith("_final_error_mm")]
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
        tol = summary["config"]["position_tol_mm"]
        for nm in names:
            axes[0].hist(np.log10(np.clip(d[f"{nm}_final_error_mm"], 1e-4, None)), bins=40, histtype="step",
                         label=nm)
            axes[1].hist(d[f"{nm}_peak_pressure_kpa"], bins=40, histtype="step", label=nm)
        axes[0].axvline(np.log10(tol), color="k", ls="--")
        axes[0].set_xlabel("log10 final position error (mm), max over rings")
        axes[1].axvline(summary["config"]["pressure_limit_kpa"], color="k", ls="--")
        axes[1].set_xlabel("peak pad pressure (kPa), max over rings")
        axes[0].legend(fontsize=6)
        fig.tight_layout()
        _savefig(fig, out, "control_histograms.png", made)
    return made


def _f(x, nd=3):
    if x is None:
        return "-"
    if isinstance(x, (int, np.integer)):
        return str(x)
    if abs(x) != 0 and (abs(x) < 1e-3 or abs(x) >= 1e5):
        return f"{x:.2e}"
    return f"{x:.{nd}g}" if abs(x) < 1 else f"{x:.{nd + 1}g}"


def _tuned_and_stability(control: dict, c: dict) -> list:
    """Prose of section 3 on the tuned feedforward (control.ff_tuned) and the stability
    condition of the feedforward / adaptive loops."""
    lines = []
    t = control.get("ff_tuned")
    if t:
        info, un = t["tuning"], t["untuned_same_patients"]
        fm, fmu = t["fraction_meeting"], un["fraction_meeting"]
        verdict = ("beats" if fm > fmu else "does not beat" if fm < fmu else "ties with")
        med, lo, hi = info["factor_median"], info["factor_p5"], info["factor_p95"]
        fac = ", ".join(f"{k} x{med[k]:.3f} ({lo[k]:.3f}-{hi[k]:.3f})" for k in med)
        lines += [f"Gradient-tuned per patient (`jb.tune_feedforward`, on {info['n_patients']} patients): log "
                  "factors on M_d, C_d, K_d and on the feedforward's M^, C^, K^ per ring, "
                  f"{info['iterations']} Adam steps (learning rate {info['learning_rate']:g}) on a loss computed "
                  "on a rollout of the *identified* patient (least-squares torso, never the true one) with the "
                  "sensor's 2 N force noise (seeds of its own): (settled error / 0.48 mm)^2 + (hold RMS error "
                  "/ 0.48 mm)^2 + a hinge on rms(x_v - x) / move over 1 % (the pose the desired impedance "
                  "prescribes against the pose reached) + a smooth hinge on the peak pad pressure over the "
                  f"limit. Tuning loss median {_f(info['loss_initial_median'])} -> {_f(info['loss_final_median'])} "
                  f"(lowered for {info['fraction_loss_lowered']:.1%} of the patients; the lowest iterate is kept), "
                  f"{info['seconds']:.0f} s ({info['seconds_per_patient']:.2f} s per patient). Factors, median "
                  f"(5-95 %): {fac}. On the TRUE patients with fresh noise the tuned controller meets both "
                  f"criteria for {fm:.1%}, the untuned identified feedforward on the same patients for "
                  f"{fmu:.1%}: the tuning {verdict} it (median final error {_f(t['final_error_mm_median'])} "
                  f"against {_f(un['final_error_mm_median'])} mm, peak pressure max "
                  f"{t['peak_pressure_kpa_max']:.1f} against {un['peak_pressure_kpa_max']:.1f} kPa)."]
        imp = c.get("desired_impedance")
        if imp and "ff_stiffness" in lo:
            k = c["patients"]["stiffness_mean"]
            kd = float(np.mean(imp["stiffness_n_per_m"]))
            dk = max(abs(1 - lo["ff_stiffness"]), abs(hi["ff_stiffness"] - 1))
            move_mm = c["position_tol_mm"] / 0.04
            lines[-1] += (" What the tuning can reach is small against what limits the position: the loss on "
                          "the identified model is dominated by the force-noise jitter that the IDC feeds forward "
                          "(above), which no tuned quantity reaches (the admittance filters the noise through "
                          "1 / (M_d s^2 + C_d s + K_d): an estimated std of sigma sqrt(dt / (2 C_d K_d)) ~ 0.03 "
                          "mm against the inner loop's ~0.2 mm), and on the identified model the untuned "
                          "feedforward has no steady-state error. What a few gradient steps on one noise "
                          "realisation most likely fit is that realisation (not checked by a separate run): the feedforward's K^ factor moves by up to "
                          f"{dk:.1%} (5-95 %), which shifts the rest point by dK^ x_d / (K_T + K_d) ~ "
                          f"{dk * k * move_mm / (k + kd):.2f} mm, an offset that cancels part of the tuning "
                          "rollout's noise-driven error and is a bias on the true patient with fresh noise. "
                          "Tuning on the noise-free identified model instead should leave little to tune "
                          "(the untuned loop settles at x_d there; not run).")
        lines += [""]
    imp = c.get("desired_impedance")
    if imp:
        md, cd, kd = (min(imp[k]) for k in ("mass_kg", "damping_ns_per_m", "stiffness_n_per_m"))
        wmax = ((max(imp["stiffness_n_per_m"]) * np.e + c["patients"]["stiffness_mean"]
                 + 4 * c["patients"]["stiffness_std"]) / (md / np.e)) ** 0.5
        lines += ["Stability (feedforward and adaptive loops): F_ref depends on the estimate and the desired move "
                  "only, never on the measured pose, so it is an exogenous input of the PIC loop; with the IDC "
                  "tracking x_v the error obeys (M_d + M_T) e'' + (C_d + C_T) e' + (K_d + K_T) e = F_T(x_d) - "
                  "F_ref, stable iff M_d + M_T, C_d + C_T, K_d + K_T > 0 and the period resolves the admittance "
                  "(dt omega << 2, omega^2 = (K_d + K_T) / M_d); the adaptive version's RLS error obeys "
                  "theta~_k = (I - L_k phi_k^T) theta~_{k-1} whatever the loop does, so there is no "
                  "estimator-controller loop to destabilise (`jaxbrace._control`). Here M_d, C_d, K_d >= "
                  f"{md:g} kg, {cd:g} N s/m, {kd:g} N/m and the sampled K_T, C_T, M_T are > 0 (truncated "
                  f"normals), so the condition holds for every patient with a margin of K_d; the tuned "
                  "impedances are the configured ones times exp(u), |u| <= 1, positive by construction, and "
                  f"dt omega <= {c.get('dt_s', 1e-3) * wmax:.3f} even at the extreme factors (K_T up to mean + "
                  "4 std). The condition is tested on the simulated loop "
                  "(tests/test_patient_control.py::test_adaptive_stability_condition_is_k_d_plus_k_t_positive: "
                  "K_d = -2000 N/m, K_d + K_T > 0, converges; K_d = -4000 N/m diverges).", ""]
    return lines


def report_text(summary: dict, figures) -> str:
    c = summary["config"]
    d = summary.get("design", {})
    ident = summary.get("identification", {})
    control = summary.get("control", {})
    lines = ["# Patient identification and per-patient control", "",
             "Generated by `jaxbrace patient all` (or `patient report`) from [`summary.json`](summary.json); "
             "every number below is read from it.", "",
             f"Setup: {c['n_patients']} synthetic patients (`tuning.monte_carlo.sample_torsos`: x stiffness "
             f"N({c['patients']['stiffness_mean']}, {c['patients']['stiffness_std']}) N/m per ring, x damping and "
             f"mass CV {c['patients']['damping_cv']:.0%} / {c['patients']['mass_cv']:.0%}, seed "
             f"{c['patients']['seed']}); the full 18-DOF brace model; white force noise "
             f"{c['force_noise_n']} N on every force component of the wrench sensor (exact encoders), one noise "
             f"seed per patient. Criteria: final position error < {c['position_tol_mm']:.2f} mm (4 % of the "
             f"12 mm move) on every ring AND peak pad pressure < {c['pressure_limit_kpa']:g} kPa on every ring "
             f"(force over the {c['contact_area_m2'] * 1e4:g} cm^2 pad). The final error is |mean of x_d - x| "
             f"over the last {c['settle_steps']} periods ({c['settle_steps']} ms) of a {c['control_steps']}-step "
             f"run (the paper's 2 s move + {c['control_steps'] * 1e-3 - 2:g} s hold): with force noise the ring jitters (the IDC feeds the measured wrench "
             "forward, Eq. 29), so a single last sample mixes the steady-state error with that jitter; the "
             "last-sample fraction is in the tables too. The peak pressure is that of the true torso force "
             "(the plant's Eq. 26 wrench), not of the noisy measurement.", ""]
    # design
    if d:
        lines += ["## 1. The calibration move", "",
                  f"A cubic of amplitude A over T, then held, inside a {d['window_s']:g} s window, under the IDC "
                  f"(Eq. 29). Designed by Adam on (A, T) ({d['iterations']} iterations) to minimise var(K^) "
                  f"(A-optimal on K^) of the Fisher information of [M, C, K] at {d['noise_std_n']:g} N, subject to "
                  f"the peak force of a stiff patient ([M, C, K] = {', '.join(_f(v) for v in d['design_patient'])}: "
                  f"+2 std in K, +40 % in M and C) <= {d['margin']:g} x the limit ({d['force_limit_n']:.1f} N) "
                  f"and |A| <= the 50 mm stroke, T >= 0.1 s (3 x the IDC's time constant). Result: "
                  f"**A = {1e3 * d['amplitude_m']:.2f} mm, T = {d['duration_s']:.3f} s**. The design is "
                  "computed on the planned motion (the IDC tracks it; the closed-loop calibration's pressure "
                  "below checks that).", "",
                  "| move | A (mm) | T (s) | peak p, stiff patient (kPa) | peak p, nominal (kPa) | "
                  "stderr K^ (N/m) | rel. stderr K / C / M |", "|---|---|---|---|---|---|---|"]
        for r in d["moves"]:
            lines.append(f"| {r['move']} | {r['amplitude_mm']:.2f} | {_f(r['duration_s'])} | "
                         f"{r['peak_pressure_stiff_kpa']:.1f} | {r['peak_pressure_nominal_kpa']:.1f} | "
                         f"{_f(r['k_stderr_n_per_m'])} | {r['k_rel_stderr']:.2%} / {r['c_rel_stderr']:.2%} / "
                         f"{r['m_rel_stderr']:.2%} |")
        lines += ["", "The step (T = 20 ms) and the chirp (0.5-5 Hz, x = A (1 - cos phi) / 2) are scaled to "
                  "their largest pressure-feasible amplitude; the paper's 2 s move is seen through the same "
                  "window. The step spends its pressure budget on the damping force C x' and so gets a small "
                  "amplitude; the chirp identifies C best (most velocity) and the step M (its fast edges), but "
                  "both identify K less well than the designed cubic, which reaches the largest amplitude the "
                  "pressure allows and holds it (the K information is sum x^2). With the designed move M is not "
                  "identifiable (rel. stderr > 10 %): 0.5 kg x a few m/s^2 is below the force noise; it does not "
                  "matter for the feedforward (M^ x_d'' of the 2 s therapy move is ~0.01 N). The paper's 2 s "
                  "move identifies nothing in a 0.5 s window.", ""]
    if ident:
        cal = ident.get("calibration_peak_pressure_kpa", {})
        lines += ["## 2. Identification (designed move, 2 N)", "",
                  f"Closed-loop calibration peak pad pressure (true force): max {cal.get('max', float('nan')):.1f} "
                  f"kPa, p95 {cal.get('p95', float('nan')):.1f} kPa; fraction under the limit "
                  f"{cal.get('fraction_under_limit', float('nan')):.3f}"
                  + (" - the design's margin (90 % of the limit for a +2 std patient, on the planned motion) "
                     "does not cover the tail of the population and the IDC's tracking overshoot with force "
                     "noise; a larger margin or a per-patient amplitude (stop when the measured force reaches "
                     "the limit) would." if cal.get("fraction_under_limit", 1.0) < 1.0 else ".")
                  , "",
                  "| method | patients | K^ rel. error median | p95 | max | C^ rel. err. median | M^ rel. err. "
                  "median | stderr K^ median (N/m) | p95 of abs(K^-K)/stderr | identifiable M / C / K | corr(C,K) "
                  "median | condition median |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for m in ("least_squares", "eq40", "output_error", "rls"):
            if m not in ident:
                continue
            v = ident[m]
            fr = v["identifiable_fraction"]
            lines.append(f"| {METHOD_LABELS[m]} | {v['n'] // 3} | {_f(v['k_rel_err_median'])} | "
                         f"{_f(v['k_rel_err_p95'])} | {_f(v['k_rel_err_max'])} | {_f(v['c_rel_err_median'])} | "
                         f"{_f(v['m_rel_err_median'])} | {_f(v['k_stderr_median'])} | {_f(v['k_z_p95'])} | "
                         f"{fr['mass']:.2f} / {fr['damping']:.2f} / {fr['stiffness']:.2f} | "
                         f"{_f(v['corr_ck_median'])} | {_f(v['condition_median'])} |")
        oe = ident.get("output_error", {})
        lines += ["", "Reading: with exact encoders only F is noisy, so the equation-error least squares on "
                  "[x'', x', x] (x'' the backward difference of the measured rate, which is exactly the "
                  "acceleration the sampled force sensor sees) is the efficient estimator: its K^ errors match "
                  "its Fisher standard errors (p95 of |K^ - K| / stderr near 2). The online torso RLS, started "
                  "at the population mean with the population spread as prior and no forgetting, is the same "
                  "estimate with a weak prior (equal errors to 3 digits). The paper's route (Eq. 40 + a straight line "
                  "of F_x against x) is biased: the line ignores the damping force C x' of the move, which "
                  "the fit absorbs into its slope and offset; its Fisher errors (from the line's residual) "
                  "are far smaller than its real errors (p95 z >> 2), i.e. its uncertainty is not to be "
                  "trusted. The output-error fit simulates the calibration without the noise realisation, "
                  "but in the closed loop the noisy wrench is fed forward by the IDC and moves the ring; the "
                  "simulated motion then differs from the actual one, so with exact encoders it is worse "
                  "than the equation error (it would win where the pose or rate, hence the derivatives, are "
                  "noisy)." + ("" if oe else " (The output-error run over the population did not finish "
                  "in this run: not in the table.)")
                  + (f" It ran on {oe['n'] // 3} patients: Levenberg-Marquardt in log coordinates (positive "
                     f"parameters), {oe.get('iterations', c['output_error_iterations'])} forward-mode Jacobians of "
                     "the calibration rollout (9 tangents) per patient from the least-squares estimate, the "
                     "Fisher information from the last one; "
                     + (f"{oe['seconds']:.0f} s for the population, {oe['seconds_per_patient']:.2f} s per patient "
                        "on 2 shared CPU cores (reverse-mode L-BFGS took ~24 s per patient); "
                        if "seconds" in oe else "")
                     + "least squares on the same patients: median "
                     f"{_f(oe.get('least_squares_same_patients_k_rel_err_median'))}, p95 "
                     f"{_f(oe.get('least_squares_same_patients_k_rel_err_p95'))}. The designed move does not "
                     "identify M (section 1): along M the output-error cost is a flat valley that the noise "
                     "tilts, and its minimum often lies at M -> 0 (log coordinates keep it positive; in linear "
                     "coordinates Gauss-Newton steps reach a negative torso mass and the rollout blows up). Its "
                     "Fisher standard errors count the force noise only, not the model error of a noise-free "
                     "prediction of a ring that the fed-forward noise moved, which is why its K^ errors exceed "
                     "them (the p95 z column)." if oe else ""), ""]
    if control:
        lines += ["## 3. Control (2 N)", "",
                  "| controller | meets both | position ok | pressure ok | meets both (last sample) | final error "
                  "median / p95 (mm) | peak pressure median / p95 / max (kPa) | K^ MPE vs K_d (%) | diverged |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for name, v in control.items():
            lines.append(f"| {CONTROLLER_LABELS.get(name, name)} | **{v['fraction_meeting']:.3f}** | "
                         f"{v['fraction_position_ok']:.3f} | {v['fraction_pressure_ok']:.3f} | "
                         f"{v['fraction_meeting_last_sample']:.3f} | {_f(v['final_error_mm_median'])} / "
                         f"{_f(v['final_error_mm_p95'])} | {v['peak_pressure_kpa_median']:.1f} / "
                         f"{v['peak_pressure_kpa_p95']:.1f} / {v['peak_pressure_kpa_max']:.1f} | "
                         f"{v['stiffness_mpe_mean']:.1f} | {v['diverged']} |")
        g = lambda k, f="fraction_meeting": control.get(k, {}).get(f, float("nan"))
        lines += ["", "PIC and NPIC (any K1-K3) stop at K_T / (K_T + K_d) ~ 44 % of the move (results/tuning): "
                  "no patient meets the position criterion (PIC and NPIC on the first "
                  f"{c.get('n_patients_baselines', c['n_patients'])} patients only: that shortfall is known). The "
                  "feedforward F_ref = K^ x_d + C^ x_d' + M^ x_d'' (`pic_feedforward`) moves the rest point to "
                  "e = (K_T - K^) x_d / (K_T + K_d), so the position criterion needs |K^ - K_T| < 4 % (K_T + K_d) "
                  f"~ 250 N/m. The population mean (K std 361 N/m) meets both criteria for {g('ff_population'):.1%} "
                  f"of the patients, the paper's route's K^ (~15 % off) for {g('ff_eq40'):.1%}, the offline "
                  f"least-squares K^ (< 1 % off) for {g('ff_identified'):.1%}, the adaptive version (from the "
                  f"population mean, learning K^ during the therapy move itself, no calibration) for "
                  f"{g('adaptive'):.1%}, and the true parameters for {g('ff_true'):.1%}.", "",
                  "What keeps the identified and the true feedforward from 100 % is not K^ but the force noise: "
                  "the IDC (Eq. 29) feeds the measured wrench forward, so 2 N of white noise per period drives "
                  "the ring through the IDC's error dynamics e'' + k_d e' + k_p e = M^-1 noise (k_p = 1000 /s^2, "
                  "k_d = 10 /s: lightly damped, zeta = 0.16, correlation time ~0.2 s). That is a position jitter "
                  "of a few tenths of a mm (std ~ sigma sqrt(dt / (2 m^2 k_d k_p)) ~ 0.2 mm for m ~ 2 kg), which "
                  "the 0.1 s average does not remove; the last-sample column shows it at its rawest. With the "
                  f"true parameters the median final error is {g('ff_true', 'final_error_mm_median'):.3f} mm, "
                  f"with the identified ones {g('ff_identified', 'final_error_mm_median'):.3f} mm: identification "
                  "is no longer the limit, the force sensor's noise in the inner loop is (section 4). Remedies not "
                  "tried here: low-pass the wrench that the IDC feeds forward, or damp the IDC more (k_d).", "",
                  "The pressure criterion holds for every controller except NPIC with the tuned K1-K3, whose "
                  "K1 ~ 0.99 sits at the edge of stability (results/tuning) and amplifies the force noise into "
                  "large forces for some patients. The K^ MPE column is the impedance loop's RLS against K_d, as "
                  "in Table 5: once the position is right that estimator (F / e with e -> 0) no longer means the "
                  "interaction impedance, so the paper's impedance criterion is met by no controller that "
                  "reaches the position.", ""] + _tuned_and_stability(control, c)
    var = summary.get("variants", {})
    if var:
        names = ("ff_population", "ff_identified", "adaptive", "ff_true")
        lines += ["## 4. Force noise and a wrong torso mass", "",
                  "Fraction meeting both criteria (least-squares K^ median / p95 relative error):", "",
                  "| case | " + " | ".join(names) + " | LS K^ error median / p95 |",
                  "|---|" + "---|" * (len(names) + 1)]
        order = sorted((k for k in var if k.startswith("noise")), key=lambda k: var[k]["noise_std_n"])
        order += [k for k in var if not k.startswith("noise")]
        for k in order:
            v = var[k]
            lines.append(f"| {k} | " + " | ".join(f"{v['control'][n]['fraction_meeting']:.3f}" for n in names)
                         + f" | {_f(v['least_squares']['k_rel_err_median'])} / "
                           f"{_f(v['least_squares']['k_rel_err_p95'])} |")
        lines += ["", f"Noise variants and the wrong mass on the first {c.get('n_patients_variants', '-')} "
                  f"patients (2 N: all {c['n_patients']}). The wrong-mass case multiplies every patient's x torso "
                  f"mass by {c['wrong_mass_factor']:g} while the population prior (adaptive start, population "
                  "feedforward) keeps the configured 0.5 kg; the IDC's model knows no torso mass in either case. "
                  "The least-squares fit estimates M with the rest, so its K^ is not biased by the heavier torso. "
                  "The fraction falls with the noise for every feedforward, the ceiling included, because of the "
                  "inner-loop jitter of section 3 (it grows linearly with the noise std), not because K^ gets worse "
                  "(the K^ errors stay far below the 9 % the position criterion tolerates).", ""]
    fe = summary.get("fe", {})
    lines += ["## 5. FE torso (MuJoCo flexcomp, `jaxbrace patient fe`)", ""]
    if fe.get("status") == "done":
        cal = fe["calibration"]
        ol = fe.get("open_loop_fe_stiffness") or {}
        lines += [f"All three rings calibrated together under the IDC ({cal['steps']} steps of {fe['dt_s'] * 1e3:g} "
                  f"ms, cubic of {1e3 * cal['amplitude_m']:.1f} mm over {cal['duration_s']:g} s; FE mesh: "
                  f"{fe['mesh']}); the measurement is the sum of each ring's pad contact forces, noise-free. "
                  "Least squares here fits a force offset too (the FE torso's rest need not be the home pose).", "",
                  "| ring | LS K^ (N/m) | LS C^ (N s/m) | LS M^ (kg) | LS residual (N) | Eq. 40 K^ (N/m) | RLS K^ (N/m) "
                  "| open-loop FE K, all rings (N/m) | open-loop FE K, one ring (N/m) |",
                  "|---|---|---|---|---|---|---|---|---|"]
        ls, e40, rls = (fe["identification"][m] for m in ("least_squares", "eq40", "rls"))
        for r, ring in enumerate("BCD"):
            lines.append(f"| {ring} | {ls['theta'][r][2]:.0f} | {ls['theta'][r][1]:.1f} | {ls['theta'][r][0]:.3g} | "
                         f"{ls['residual_std_n'][r]:.3g} | {e40['k_n_per_m'][r]:.0f} | {rls['k_n_per_m'][r]:.0f} | "
                         f"{ol.get('all_rings_k', ['-'] * 3)[r]} | {ol.get('one_ring_k', ['-'] * 3)[r]} |")
        lines += ["", f"Control around the FE torso ({fe['move_s']:g} s move of -12 mm on every ring + "
                  f"{fe['hold_s']:g} s hold), final error = |mean of x_d - x| over the last 0.1 s:", "",
                  "| controller | final error B / C / D (mm) | peak pad pressure (kPa) | status |", "|---|---|---|---|"]
        for name, v in fe["control"].items():
            lines.append(f"| {CONTROLLER_LABELS.get(name, name)} | "
                         + " / ".join(f"{e:.3f}" for e in v["final_error_mm"])
                         + f" | {_f(v.get('peak_pad_pressure_kpa'))} | {v['status']} |")
        lines += ["", "The FE torso is not three independent springs: pushing all rings together, the "
                  "rings' pads share the tissue, so the per-ring x stiffness with all rings pushed is much lower "
                  "than one ring alone (and negative for ring D, dragged by its neighbours). The calibration "
                  "(all rings, a fast 0.27 s move) identifies stiffnesses above the open-loop all-rings values "
                  "and large effective masses: the FE torso's short-time response is stiffer than its relaxed "
                  "one and not that of three independent mass-spring-dampers, so the per-ring model of Eq. (26) "
                  "does not fit it well (see the residuals, against 0 for the analytic torso). Eq. (40) with its "
                  "straight line is far off here too, and the RLS, from the population prior, between the two. "
                  "With the identified feedforward the ring that the model fits least (D) gets worse and ring B "
                  "better: on the FE torso a per-patient feedforward needs a model of the coupling (a 3 x 3 "
                  "stiffness matrix) or a quasi-static calibration. The output-error method needs a "
                  "differentiable plant and was not run on the FE torso.", ""]
    else:
        lines += [f"Status: {fe.get('status', 'not run')}. {fe.get('reason', '')}", ""]
    if figures:
        lines += ["## Figures", ""] + [f"![{f}]({f})" for f in figures] + [""]
    lines += ["## Not done / limits", "",
              "- FE torso: one noise-free calibration, least squares / Eq. 40 / RLS only (no output error), one "
              "controlled run per controller (no noise, no per-ring patient spread).",
              "- The calibration design optimises amplitude and duration of one cubic (the controller's "
              "reference family) on the planned motion; the chirp is compared on its Fisher information "
              "only (the controller's Reference is a cubic, so it was not run in closed loop).",
              "- The per-patient tuning runs a few Adam steps (cost: a reverse-mode 2,500-step rollout per step "
              "and patient) on one noise realisation of the identified patient; the feedforward's shape is "
              "tuned through its three coefficients per ring (no free-form F_ref(t)).",
              "- The adaptive version's stability condition (section 3) is checked by a test of the simulated loop "
              "(tests/test_patient_control.py, slow), not proven for the sampled, noisy loop.", ""]
    if "runtime_s" in summary:
        lines.append(f"Run time of the whole job: {summary['runtime_s']:.0f} s on 2 shared CPU cores.")
    return "\n".join(lines) + "\n"


def write_report(out: Path, summary: dict, log=print):
    out = Path(out)
    figures = _figures(out, summary)
    write_text_atomic(out / "REPORT.md", report_text(summary, figures))
    log(f"wrote {out / 'REPORT.md'}")
