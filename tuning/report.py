"""Figures (small PNGs, units on every axis) and REPORT.md from summary.json."""

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jaxbrace as jb  # noqa: E402

DPI = 90


def _save(fig, out, name):
    fig.tight_layout()
    fig.savefig(Path(out) / name, dpi=DPI)
    plt.close(fig)


def plot_tuning(out, grad_hist, cma_hist, sets, labels):
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.4))
    for a, key, unit in ((ax[0], "rollouts", "rollouts"), (ax[1], "time_s", "wall time (s, compile excluded)")):
        a.plot([r[key] for r in grad_hist], [r["best_loss"] for r in grad_hist], "o-", ms=3,
               label="Adam, gradient (1 rollout + backward per step)")
        a.plot([r[key] for r in cma_hist], [r["best_loss"] for r in cma_hist], "s-", ms=3, label="CMA-ES (pycma)")
        for (name, d), col in zip(sets.items(), ("gray", "brown")):
            state = "" if d["status"] != "diverged" else ", diverged (+penalty)"
            if np.isfinite(d["loss"]):
                a.axhline(d["loss"], ls="--", lw=1, color=col, label=f"paper gain {name}{state}")
        a.set_xscale("log")
        a.set_yscale("log")
        a.set_xlabel(unit)
        a.set_ylabel("best loss so far (weighted %, see config)")
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=7)
    _save(fig, out, "loss_curves.png")
    fig, a = plt.subplots(figsize=(6, 3.4))
    it = [r["iteration"] for r in grad_hist]
    for lab in labels:
        a.plot(it, [r[lab] for r in grad_hist], label=lab)
    a.set_xlabel("iteration")
    a.set_ylabel("gain value (dimensionless)")
    a.legend(fontsize=6, ncol=3)
    a.grid(alpha=0.3)
    _save(fig, out, "gain_trajectories.png")


def plot_mc(out, per):
    keys = (("position_mpe", "position MPE (%)"), ("stiffness_mpe", "K^ MPE (%)"),
            ("peak_pressure_kpa", "peak pad pressure (kPa)"))
    fig, ax = plt.subplots(1, 3, figsize=(11, 3.2))
    for a, (k, lab) in zip(ax, keys):
        for name, d in per.items():
            ok = d["status"] != jb.STATUS_DIVERGED
            if ok.sum() == 0:  # say so in the legend instead of drawing nothing silently
                a.plot([], [], ls="none", label=f"{name} (all {ok.size} diverged, not drawn)")
                continue
            a.hist(d[k][ok], bins=30, histtype="step", label=f"{name} ({int((~ok).sum())} diverged)")
        a.set_xlabel(lab + ", mean over rings" if "pressure" not in k else lab + ", max over rings")
        a.set_ylabel("patients")
    ax[0].legend(fontsize=6)
    _save(fig, out, "mc_histograms.png")


def plot_sweep(out, res):
    fig, ax = plt.subplots(2, len(res), figsize=(4.6 * len(res), 7))
    for j, (name, d) in enumerate(res.items()):
        ext = [d["damping"][0], d["damping"][-1], d["stiffness"][0], d["stiffness"][-1]]
        for i, (k, lab) in enumerate((("position_mpe", "position MPE (%)"),
                                      ("impedance_mpe", "impedance MPE, mean of M^, C^, K^ (%)"))):
            a = ax[i, j]
            v = np.where(d["status"] == jb.STATUS_DIVERGED, np.nan, d[k])
            im = a.imshow(v, origin="lower", aspect="auto", extent=ext)
            fig.colorbar(im, ax=a, label=lab)
            a.set_title(name, fontsize=9)
            a.set_xlabel("torso x damping (N s/m)")
            a.set_ylabel("torso x stiffness (N/m)")
    _save(fig, out, "sweep_heatmaps.png")


def plot_landscape(out, tied, pr, kd):
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
    k = tied["k"][:41]
    st = tied["status"][:41]
    bad = st == jb.STATUS_DIVERGED
    for key, lab in (("position_mpe", "position MPE"), ("position_final_error_pct", "final position error"),
                     ("stiffness_mpe", "K^ MPE")):
        v = np.where(bad, np.nan, tied[key][:41].mean(-1))
        ax[0].plot(k, v, "o-", ms=3, label=lab)
    for x in k[bad]:
        ax[0].axvspan(x - 0.05, x + 0.05, color="red", alpha=0.15, lw=0)
    ax[0].set_xlabel("K1 = K2 = K3 (all rings)")
    ax[0].set_ylabel("error (%), mean over rings")
    ax[0].set_title("NPIC gain landscape (red: diverged)", fontsize=9)
    ax[0].legend(fontsize=7)
    ax[0].grid(alpha=0.3)
    for c, d in kd.items():
        ok = d["status"] != jb.STATUS_DIVERGED
        ax[1].plot(d["kd"][ok], d["position_final_error_pct"].mean(-1)[ok], "o-", ms=3, label=f"{c}: final error")
    ax[1].plot(kd["PIC"]["kd"], kd["PIC"]["steady_state_pct"], "k--", label="K_T / (K_T + K_d)")
    ax[1].set_xscale("log")
    ax[1].set_xlabel("desired stiffness K_d (N/m)")
    ax[1].set_ylabel("final position error (%)")
    a2 = ax[1].twinx()
    for c, d in kd.items():
        a2.plot(d["kd"], d["peak_pressure_kpa"].max(-1), ":", label=f"{c}: peak pressure")
    a2.set_ylabel("peak pad pressure (kPa)")
    ax[1].legend(fontsize=6, loc="center left")
    a2.legend(fontsize=6, loc="center right")
    _save(fig, out, "landscape_tied_kd.png")
    pairs = [p for p in pr if p != "values"]
    fig, ax = plt.subplots(1, len(pairs), figsize=(4.2 * len(pairs), 3.5))
    v = pr["values"]
    for a, p in zip(ax, pairs):
        d = pr[p]
        z = np.where(d["status"] == jb.STATUS_DIVERGED, np.nan, d["position_mpe"][..., 0])
        im = a.imshow(z.T, origin="lower", extent=[v[0], v[-1], v[0], v[-1]], aspect="auto")
        fig.colorbar(im, ax=a, label="ring B position MPE (%)")
        a.contour(v, v, (d["status"] == jb.STATUS_DIVERGED).T.astype(float), levels=[0.5], colors="r")
        n1, n2 = p.split("-")
        a.set_xlabel(f"{n1.upper()} (all rings; third gain 0)")
        a.set_ylabel(n2.upper())
        a.set_title("red: stability boundary", fontsize=8)
    _save(fig, out, "landscape_pairs.png")


def plot_pareto(out, xs, ys, front, picks, points, steady, traced=(), final=None):
    fig, axs = plt.subplots(1, 2, figsize=(11, 4.2))
    a = axs[0]
    a.scatter(xs, ys, s=6, c="lightgray", label="evaluated gains (stable)")
    a.plot(xs[front], ys[front], "b.-", label="non-dominated front")
    a.plot(xs[picks], ys[picks], "go", mfc="none", label="weighted-sum minimisers (11 weights)")
    if traced:
        a.plot([t["position_mpe"] for t in traced], [t["impedance_mpe"] for t in traced], "m^",
               label="gradient-tuned, weight sweep")
    for name, p in points.items():
        if p["status"] != "diverged":
            a.plot(p["position_mpe"], p["impedance_mpe"], "*", ms=12, label=name)
    a.axvline(4.0, color="k", lw=0.8, ls=":", label="design criteria (4 %, 1 %)")
    a.axhline(1.0, color="k", lw=0.8, ls=":")
    a.set_xlabel("position MPE (%), mean over rings")
    a.set_ylabel("impedance MPE (%), mean of M^, C^, K^")
    a.set_yscale("log")
    a.set_xscale("log")
    a.legend(fontsize=6)
    a.grid(alpha=0.3)
    a.set_title("time-mean errors (paper's Table 5 sense)", fontsize=9)
    a = axs[1]
    if final is not None:
        fx, fy, eps, bound = final
        a.scatter(fx, fy, s=6, c="lightgray", label="evaluated gains, per ring (stable)")
        a.plot(eps, bound, "r-", label="steady state, consistent RLS: K^ = K_T (1-e)/e")
        for name, p in points.items():
            if p["status"] != "diverged":
                a.plot(p["final_error_pct"], p["final_stiffness_error_pct"], "*", ms=12, label=name)
        a.axvline(4.0, color="k", lw=0.8, ls=":", label="design criteria (4 %, 1 %)")
        a.axhline(1.0, color="k", lw=0.8, ls=":")
        a.axvline(steady, color="r", lw=0.8, ls="--", label=f"K_T/(K_T+K_d) = {steady:.1f} %")
        a.set_xscale("log")
        a.set_yscale("log")
        a.set_xlabel("final position error (%)")
        a.set_ylabel("final stiffness error |K_d - K^|/K_d (%)")
        a.legend(fontsize=6)
        a.grid(alpha=0.3)
        a.set_title("end of the run, against the steady-state relation", fontsize=9)
    _save(fig, out, "pareto.png")


def write_report(out, summary):
    """A short REPORT.md with the numbers of summary.json (the prose is in REPORT_NOTES.md
    if present: findings written by hand after looking at the numbers)."""
    out = Path(out)
    lines = ["# Tuning results (generated by `python -m tuning all`)", ""]
    notes = out / "REPORT_NOTES.md"
    if notes.exists():
        lines += [notes.read_text(), ""]
    lines += ["## Numbers", "", "```json", json.dumps(
        {k: v for k, v in summary.items() if k != "config"}, indent=1, default=str)[:60000], "```", ""]
    (out / "REPORT.md").write_text("\n".join(lines))
