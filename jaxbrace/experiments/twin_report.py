"""Writes results/mujoco/: the twin's cross-check and FE torso tables, figures and REPORT.md.

`run_twin(out_root, config_dir, quick)` (or `jaxbrace twin`, `python -m jaxbrace.twin`) runs
the jobs of `twin_checks` and `fe_analysis` and writes their results; every number in the
report's prose comes from this run.
"""

import csv
import os
import time

import numpy as np

import jaxbrace as jb
from jaxbrace.twin import fe_torso as fe
from jaxbrace.twin.limbs import AXIAL_INERTIA_FRACTION

from . import fe_analysis as fa
from . import twin_checks as tc
from .files import write_csv, write_json, write_text_atomic
from .paper import (
    FE_MEAN_PRESSURE_PRINTED_KPA,
    IN_VIVO_STIFFNESS,
    LEVELS,
    LITERATURE_PRESSURE_RANGE_KPA,
    TABLE3_FE_STIFFNESS,
)


def _fmt(x, nd=3):
    return f"{x:.{nd}g}" if isinstance(x, float) else str(x)


def _md_table(rows, cols=None):
    cols = cols or list(rows[0].keys())
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(r[c], 4).replace("|", "\\|") for c in cols) + " |")
    return "\n".join(lines)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_cross_check(path, series, dt):
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    for ax, (name, (e_stage, e_step, e_limb)) in zip(axes, series.items()):
        tt = np.arange(len(e_stage)) * dt
        ax.semilogy(tt, e_stage + 1e-18, label="MuJoCo, torso per RK4 stage")
        ax.semilogy(tt, e_step + 1e-18, label="MuJoCo, xfrc_applied held per step")
        ax.semilogy(tt, e_limb + 1e-18, label="effect of limb masses (jb full)")
        ax.set_title(name)
        ax.set_xlabel("time (s)")
    axes[0].set_ylabel("max |q_MuJoCo - q_jb| (m or rad)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_fe_force_displacement(path, fer):
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.9))
    colors = ("C0", "C1", "C2")
    for k in range(3):
        for run, ax, style, lab in ((fer["base"], axes[0], "-", "1 s move"), (fer["slow_all"], axes[0], "--", "4 s ramp"),
                                    (fer["singles"][k], axes[1], "-", "1 s move"), (fer["slow_singles"][k], axes[1], "--", "4 s ramp")):
            ax.plot(-1e3 * run["q_des"][:, 6 * k], -fa.interaction_x(run)[:, k], style, color=colors[k],
                    label=f"{LEVELS[k]}, {lab}")
        axes[2].plot(fer["base"]["t"], -fa.interaction_x(fer["base"])[:, k], color=colors[k], label=f"{LEVELS[k]}")
        axes[2].plot(fer["preload"]["t"], -fa.interaction_x(fer["preload"])[:, k], ":", color=colors[k],
                     label=f"{LEVELS[k]}, 2 mm preload (first version)")
    x = np.linspace(0, 12, 2)
    for ax in axes[:2]:
        ax.plot(x, IN_VIVO_STIFFNESS[0] * x / 1e3, "k:", label=f"in vivo {IN_VIVO_STIFFNESS[0]:.0f} N/m")
        ax.set_xlabel("ring displacement -x (desired, mm)")
        ax.set_ylabel("force on torso -x (N)")
    axes[0].set_title("all rings -12 mm (paper's scenario)")
    axes[1].set_title("one ring at a time")
    axes[2].set_title("all rings: force vs time")
    axes[2].set_xlabel("time (s)")
    axes[2].set_ylabel("force on torso -x (N)")
    for ax in axes:
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_pad_forces(path, fer, angles):
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6), sharey=True)
    for ax, (run, title) in zip(axes, ((fer["slow_all"], "all rings, static (end of the 4 s ramp's hold)"),
                                       (fer["slow_singles"][0], "ring B alone, static"))):
        nf = fa.pad_normal_forces(run)
        width = 0.25
        for k in range(3):
            ax.bar(np.arange(6) + (k - 1) * width, nf[k], width, label=LEVELS[k])
        ax.set_xticks(np.arange(6), [f"{a:g} deg" for a in angles])
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("pad angle around the torso axis (0 = +x side)")
    axes[0].set_ylabel("pad normal force (N)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _read_numeric_csv(path, text_columns):
    """Rows of a CSV with every column but `text_columns` as float, or None if absent or empty."""
    if not os.path.exists(path):
        return None
    with open(path) as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for k, v in r.items():
            if k not in text_columns:
                r[k] = float(v)
    return rows or None


def read_convergence(path):
    """Rows of fe_convergence.csv (written by `python -m jaxbrace.experiments.fe_convergence`), or None."""
    return _read_numeric_csv(path, ("mesh",))


def read_static_convergence(path):
    """Rows of fe_static_convergence.csv (`python -m jaxbrace.experiments.fe_static_convergence`), or None."""
    return _read_numeric_csv(path, ("sequence", "mesh"))


def _richardson(h, k):
    """(k_inf, p) from three levels k(h) = k_inf + C h^p, or None when the differences
    change sign or do not shrink (h decreasing)."""
    d1, d2 = k[0] - k[1], k[1] - k[2]
    if d1 == 0 or d2 == 0 or (d1 > 0) != (d2 > 0) or abs(d2) >= abs(d1):
        return None
    # Solve d1 / d2 = (h0^p - h1^p) / (h1^p - h2^p) for p by bisection.
    f = lambda p: (h[0] ** p - h[1] ** p) / (h[1] ** p - h[2] ** p) - d1 / d2
    lo, hi = 0.05, 6.0
    if f(lo) * f(hi) > 0:
        return None
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(lo) * f(mid) > 0 else (lo, mid)
    p = 0.5 * (lo + hi)
    return k[2] - d2 / ((h[1] / h[2]) ** p - 1), p


def _static_convergence_text(rows, conv):
    """Section 3.1's static-FE part: the sequences, the verdict per sequence computed from
    the last two levels, the converged stiffness with its uncertainty, the flat-punch bound,
    and the E that matches the paper (k is proportional to E in the linear model)."""
    if rows is None:
        return ("Static FE: not in this run (`python -m jaxbrace.experiments.fe_static_convergence --out results` "
                "writes `fe_static_convergence.csv`).\n")
    names = ("T11", "T7", "T4")
    cols = ["sequence", "mesh", "n_vertices", "n_tets", "k_T11", "k_T7", "k_T4", "change_T11_pct", "change_T7_pct",
            "change_T4_pct", "k_bonded_T11", "k_bonded_T7", "k_bonded_T4", "k_all_T11", "k_all_T7", "k_all_T4",
            "runtime_s"]
    verdicts, worst = {}, {}
    for seq in ("uniform", "graded", "half"):
        rs = [r for r in rows if r["sequence"] == seq]
        if len(rs) < 2:
            continue
        worst[seq] = max(abs(rs[-1][f"change_{n}_pct"]) for n in names)
        verdicts[seq] = (rs[-2]["mesh"], rs[-1]["mesh"], worst[seq] < 5.0)
    lines = []
    for seq, (a, b, ok) in verdicts.items():
        line = (f"{seq}: largest one-ring change between the last two levels ({a} -> {b}) "
                f"{worst[seq]:.1f} %: {'converged (< 5 %)' if ok else 'NOT converged (>= 5 %)'}.")
        rs = [r for r in rows if r["sequence"] == seq]
        if len(rs) >= 3:  # is the change shrinking? (a geometric rate q leaves q / (1 - q) x the last change)
            q = [rs[-1][f"change_{n}_pct"] / rs[-2][f"change_{n}_pct"] for n in names]
            if min(q) < 0:
                line += " The change changes sign between the last levels (not monotone)."
            elif max(q) > 0.8:
                line += (" The change is not shrinking: the previous one was "
                         + ", ".join(f"{abs(rs[-2][f'change_{n}_pct']):.1f}" for n in names)
                         + " % (T11, T7, T4), the last " + ", ".join(f"{abs(rs[-1][f'change_{n}_pct']):.1f}"
                                                                   for n in names)
                         + " % (ratio " + ", ".join(f"{x:.2f}" for x in q) + "), so the last change understates "
                         "the distance to the limit (at a steady ratio q that distance is q / (1 - q) x the last "
                         "change).")
        lines.append(line)
    best = next((s for s in ("half", "graded") if s in verdicts), next(iter(verdicts), None))
    text = [_md_table(rows, cols), "",
            "Static FE (`twin/fe_static.py`): the same torso, material, weightless body and pinning, as linear "
            "elasticity on the same linear tetrahedra (scipy.sparse), each pad a rigid flat punch tied to the surface "
            "over its 2 x 3 cm footprint (a penalty over a quadrature of the footprint), unilateral point by point "
            "(a footprint point is in contact where the surface would penetrate the pad). k = x force of the ring's "
            "pads / its x move, one ring at a time (the others held home), frictionless pads (tangential free); "
            "k_bonded ties the tangential displacement too (no slip) on the same contact set; k_all moves every "
            "ring. \"uniform\" is the MuJoCo study's own meshes, pads and pinning; \"graded\" is locally refined "
            "(cells of h_fine over the pads and the surface under them, growing to h_coarse elsewhere; a node plane "
            "at the pinned height). \"half\" is the same graded meshes of the half z >= centre_z only: torso, pads "
            "(+-35, 0, 180, 145/215 deg) and the x load are mirror-symmetric about that plane, so u_z = 0 on it and "
            "the ring forces count twice (exact: a test checks it against the mirrored full mesh); half the unknowns, "
            "so one level finer (3.5 mm) fits. Its meshes are not those of \"graded\" (the grading starts at the "
            "plane, and the tetrahedra's split is not mirror-symmetric on a full mesh), so the two sequences differ "
            "level by level and converge to the same limit. change = against the previous level of the same "
            "sequence.", ""]
    text += lines
    if conv is not None:
        both = [(m, r) for m in conv for r in rows if r["sequence"] == "uniform" and r["mesh"] == m["mesh"]]
        if both:
            ratios = [r[f"k_{n}"] / m[f"k_static_{n}"] for m, r in both for n in names]
            text += ["", f"On the same uniform meshes ({both[0][0]['mesh']} to {both[-1][0]['mesh']}) the static FE "
                         f"gives {min(ratios):.2f} to {max(ratios):.2f} x the MuJoCo flex's static secant (one ring; "
                         f"contact with a 2 mm flex radius and dynamics there, a tied punch here): the same trend, "
                         f"not the same number."]
    if best is not None:
        last = [r for r in rows if r["sequence"] == best][-1]
        k_conv = [last[f"k_{n}"] for n in names]
        unc = [abs(last[f"change_{n}_pct"]) for n in names]
        a_eq = np.sqrt(fe.PAD_AREA / np.pi)
        k_pad = 2 * a_eq * fe.YOUNG / (1 - fe.POISSON**2)
        paper = [TABLE3_FE_STIFFNESS[k][0] for k in range(3)]
        e_paper = [fe.YOUNG * p / k / 1e3 for p, k in zip(paper, k_conv)]
        with_b = [r for r in rows if r["sequence"] == best and np.isfinite(r["k_bonded_T11"])]
        lb = with_b[-1] if with_b else last
        ratio_b = [lb[f"k_bonded_{n}"] / lb[f"k_{n}"] for n in names]  # bonded / frictionless
        e_bonded = [e / rb for e, rb in zip(e_paper, ratio_b)]
        e_invivo = [fe.YOUNG * IN_VIVO_STIFFNESS[0] / k / 1e3 for k in k_conv]
        status = "converged" if verdicts[best][2] else "finest, not converged"
        sh0 = fe.TorsoShape()
        study = f"{sh0.n_cross}x{sh0.n_cross}x{sh0.n_height}"
        study_row = next((m for m in (conv or []) if m["mesh"] == study), None)
        study_text = ("" if study_row is None else
                      f" The MuJoCo study mesh's ({study}) one-ring static secant is "
                      + ", ".join(f"{study_row[f'k_static_{n}'] / k:.2f}" for n, k in zip(names, k_conv))
                      + f" x these values (T11, T7, T4).")
        text += ["", f"One-ring stiffness ({last['mesh']}, {status}), frictionless: "
                     + ", ".join(f"{n} {k:.0f} +/- {u:.1f} %" for n, k, u in zip(names, k_conv, unc))
                     + f" N/m (the uncertainty is the last level's change); bonded pads are "
                     + ", ".join(f"{rb:.2f}" for rb in ratio_b)
                     + f" x stiffer (on {lb['mesh']}, the finest level with the bonded variant). Flat-punch bound 2aE/(1 - nu^2) = {k_pad:.0f} N/m per pad (a = {1e3 * a_eq:.1f} mm), "
                     f"{3 * k_pad:.0f} N/m for the three pressing pads of a ring on a half-space: the ring's stiffness "
                     f"is {min(k_conv) / (3 * k_pad):.2f} to {max(k_conv) / (3 * k_pad):.2f} x that (the free column "
                     f"bends and shears in series with the pads). k is exactly proportional to E in the linear model, "
                     f"so the paper's Table 3 values need E = " + ", ".join(f"{e:.0f}" for e in e_paper)
                     + " kPa (T11, T7, T4; bonded pads: " + ", ".join(f"{e:.0f}" for e in e_bonded)
                     + f" kPa) and the in-vivo {IN_VIVO_STIFFNESS[0]:.0f} N/m needs "
                     + ", ".join(f"{e:.0f}" for e in e_invivo) + " kPa, instead of the paper's 10 kPa." + study_text]
        kmat = [[last[f"k_{a}"] if a == b else last[f"K_{a}_{b}"] for b in names] for a in names]
        text += ["", f"Static level-stiffness matrix on {last['mesh']} (N/m; K[i, j] = force at ring i / move of "
                     f"ring j, frictionless): " + "; ".join(f"{a}: " + ", ".join(f"{v:.0f}" for v in row)
                                                          for a, row in zip(names, kmat))
                 + "; row sums " + ", ".join(f"{sum(row):.0f}" for row in kmat) + " against the all-rings run's "
                 + ", ".join(f"{last[f'k_all_{n}']:.0f}" for n in names)
                 + " (the contact set differs when every ring pushes, so superposition is not exact)."]
        for seq in dict.fromkeys(r["sequence"] for r in rows):  # the same levels with slower growth
            if not seq.startswith(best + " growth "):
                continue
            pairs = [(r, b) for r in rows if r["sequence"] == seq for b in rows
                     if b["sequence"] == best and b["h_fine_mm"] == r["h_fine_mm"]]
            if pairs:
                r, b = pairs[-1]
                text += ["", f"What the h_fine sequence does not refine: with cells growing at {seq.split()[-1]} "
                             f"instead of 0.3 per metre away from the pads (the transition region refined too; "
                             f"{r['mesh']}, {r['n_vertices']:.0f} vertices against {b['n_vertices']:.0f}) the one-ring "
                             f"stiffness changes by " + ", ".join(f"{100 * (r[f'k_{n}'] / b[f'k_{n}'] - 1):+.1f}"
                                                                  for n in names)
                         + " % (T11, T7, T4): a part of the discretisation error that the level-to-level change "
                           "does not contain."]
        rs = [r for r in rows if r["sequence"] == best]
        if len(rs) >= 3:
            ext = [_richardson([r["h_fine_mm"] for r in rs[-3:]], [r[f"k_{n}"] for r in rs[-3:]]) for n in names]
            if all(e is not None for e in ext):
                text += ["", f"Richardson extrapolation of the last three {best} levels (k = k_inf + C h^p, h = "
                             f"h_fine): k_inf = " + ", ".join(f"{n} {e[0]:.0f}" for n, e in zip(names, ext))
                         + " N/m, observed order p = " + ", ".join(f"{e[1]:.2f}" for e in ext)
                         + " (an estimate of where the sequence is going, not a converged level)."]
            else:
                text += ["", f"The last three {best} levels do not change monotonically at a steady rate: no "
                             "Richardson extrapolation."]
    text += ["", "![static FE convergence](fe_static_convergence.png)", ""]
    return "\n".join(text)


def _cross_check_text(cc, facts):
    f = facts
    return f"""## 1. The twin and the dynamics cross-check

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
comparison uses `massless_limbs(brace)`; the effect of the real limbs is measured below,
and section 2 checks the limb dynamics against a twin with rigid limb bodies.

{_md_table(cc)}

![cross-check](cross_check.png)

Reading: where the models are the same (massless legs, no torso mass or translational
torso mass) MuJoCo C agrees with `jb.forward_dynamics` to {f['qdd_rel']:.1e} relative and with
`jb.rollout` to {f['stage_err_min']:.1e} to {f['stage_err_max']:.1e} over 1 s at dt = {tc.DT * 1e3:g} ms (the RK4
truncation difference of two coordinate systems). Holding the torso wrench over the step
costs {f['step_err_min']:.1e} to {f['step_err_max']:.1e} m, so a per-step `xfrc_applied` loop is not an exact
cross-check at this dt. MJX (under jit, our RK4 with the torso per stage) over 1 s of the chirp force history (rotations to
{f['chirp_rot_max']:.2g} rad, lightly damped): {f['mjx_err']:.2g} m (section 2 says where the earlier 1.6e-6 m came from).
The closed loop is a JAX PD on the leg lengths (`leg_pd_policy`) with MuJoCo C as the plant
against the same loop on `jb.step`. The limb masses ({f['limb_mass_kg']:.2f} kg against {f['ring_mass_kg']:.1f} kg of
rings) raise single entries of M by up to {100 * f['limb_diag_rel']:.0f} % (q index {f['limb_diag_index']}), so
accelerations differ by up to {100 * f['limb_qdd_rel']:.0f} % in one coordinate at random forces, and 1-s
trajectories by the amount in the table: the tendon-leg twin is not a substitute for the
limb model, which is why its exact comparison is made on the massless brace.
"""


def _limb_text(lc, lf, gap_facts):
    f, g = lf, gap_facts
    d1, d2 = f["impedances"][-2:]
    gap = ""
    if g:
        gap = f"""
### Where the MJX-vs-MuJoCo gap came from

One RK4 step at a state with rotational velocities of ~0.5 rad/s (rows at the end of
`cross_check.csv`): `mjx.step` (mujoco-mjx's RK4) differs from MuJoCo C 4's `mj_step` by
{g['mjx_step_err_0.001']:.2g} at dt = 1 ms and {g['mjx_step_err_0.0005']:.2g} at 0.5 ms (ratio {g['mjx_order_ratio']:.1f}, i.e. a local error
O(dt^3): second order in the rotations), with or without the torso. MJX's RK4 combines the
stage body angular velocities directly in the quaternion update, which is exact only when
they commute; MuJoCo C 4 is fourth order there (its step matches `jb.step`, an RK4 in
rotation-vector coordinates, to O(dt^5)). The twin's own MJX RK4 (`twin.mjx_step`,
torso per stage) copied MJX's scheme, so the torso callback was never the cause: the
earlier "3e-12 per step" was this O(dt^3) term at the rollout's smaller rotation rates,
and it accumulated to the 1.6e-6 m of the chirp row. `twin.mjx_step` now integrates each
ring's rotation in a chart R = R0 exp([phi]) around the step's start, dphi/dt =
J_r(phi)^-1 w_body (classical RK4 in phi): one step now equals `mj_step` +
`mjcb_passive` to {g['ours_step_err_0.001']:.1g}, and the MJX chirp row above is the result. `mjx.step` itself
(used for `torso_mode="step"` and without a torso) keeps mujoco-mjx's second-order scheme.
"""
    return f"""## 2. The limb dynamics, checked independently (rigid-limb twin)

`twin.RigidLimbModel` (`jaxbrace/twin/limbs.py`): each leg is a cylinder body on a ball
joint at its base joint and a piston body on a slide joint in the cylinder, closed by an
equality `connect` between a site at the piston's top joint and the ring's top-joint
site, with a `motor` on the slide joint; masses, centres of mass and transverse inertias
from the same brace config as the JAX model. The legs' spin about their axis is a DOF here
(axial inertia {AXIAL_INERTIA_FRACTION:g} x transverse) that the JAX model leaves out; it starts at zero and no
force has a moment about the axis. States are written consistently (ball quaternion and
relative angular velocity, slide length and rate from q, qd). Compared with the full JAX
model (limb masses included): `jb.forward_dynamics` at random states and random leg forces
(no torso), and `jb.rollout` over a {f['free_motion_s']:g} s free motion (leg forces zero, gravity, the torso
spring-damper without mass), MuJoCo C RK4 at dt = {tc.DT * 1e3:g} ms.

{_md_table(lc)}

Tolerance. MuJoCo's equality constraints are soft: with impedance d (solimp) the solver
adds a regulariser R = (1 - d)/d x (diagonal of the constraint-space inverse inertia), so
a fraction ~(1 - d)/d of the constraint acceleration is left in the motion. The
acceleration error is proportional to it: {f['qdd_rel_0.99']:.3g}, {f['qdd_rel_0.999']:.3g}, {f['qdd_rel_0.9999']:.3g} relative at d = 0.99,
0.999, 0.9999 (= {f['qdd_rel_0.9999'] / ((1 - 0.9999) / 0.9999):.3g} (1 - d)/d; d <= 0.9999 in MuJoCo). Extrapolating linearly in (1 - d)/d
from d = {d1} and {d2} to a hard constraint leaves {f['qdd_rel_extrap']:.2g} relative (the O(((1 - d)/d)^2)
term), against {f['qdd_rel_massless']:.2g} for the massless-leg model: the limb dynamics (36 bodies) agree with
the JAX model to the limit MuJoCo's soft constraints allow. Over the {f['free_motion_s']:g} s free motion the
difference is {f['traj_err_0.9999']:.2g} m at d = 0.9999 ({f['traj_err_extrap']:.2g} m extrapolated) against a limb effect of
{f['traj_limb_effect']:.2g} m; the connect constraints drift by at most {f['viol_pos_0.9999']:.2g} m ({f['viol_vel_0.9999']:.2g} m/s),
and the legs' spin stays below {f['spin_max']:.2g} rad/s. Test: `tests/test_twin_limbs.py`.
{gap}"""


def _convergence_text(conv):
    if conv is None:
        return ("Not in this run: `python -m jaxbrace.experiments.fe_convergence --out results` writes\n"
                "`fe_convergence.csv` (several minutes per level on 2 cores), which this report then quotes.\n")
    names = ("T11", "T7", "T4")
    rows = []
    for i, r in enumerate(conv):
        row = dict(r)
        if i > 0:
            for n in names:
                row[f"change_{n}_pct"] = 100 * (r[f"k_fit_{n}"] / conv[i - 1][f"k_fit_{n}"] - 1)
        else:
            for n in names:
                row[f"change_{n}_pct"] = float("nan")
        rows.append(row)
    last = rows[-1]
    worst = max(abs(last[f"change_{n}_pct"]) for n in names) if len(rows) > 1 else float("nan")
    verdict = ("below 5 %: converged to that tolerance" if worst < 5 else
               "above the 5 % target: NOT converged; the change is the uncertainty of every FE stiffness below")
    n_fine = int(last["mesh"].split("x")[0])
    a, b = 0.15, 0.10  # TorsoShape defaults (the job uses them)
    perimeter = np.pi * (3 * (a + b) - np.sqrt((3 * a + b) * (a + 3 * b)))
    facet_w, facet_h = 100 * perimeter / (4 * n_fine), 100 * 0.5 / (2 * n_fine)
    cols = ["mesh", "n_vertices", "k_fit_T11", "k_fit_T7", "k_fit_T4", "change_T11_pct", "change_T7_pct",
            "change_T4_pct", "k_static_T11", "k_static_T7", "k_static_T4", "runtime_s"]
    return f"""{_md_table(rows, cols)}

MuJoCo flex: one ring at a time, the paper's 1 s cubic + 0.5 s hold, n x n x 2n meshes
(uniform refinement; the static FE below refines locally). Largest change of a ring's
stiffness between the last two levels ({conv[-2]['mesh'] if len(conv) > 1 else '-'} -> {last['mesh']}): {worst:.1f} %, {verdict}.
The stiffness falls with every refinement (linear tetrahedra lock: a coarse mesh is too
stiff); at the finest level a surface facet is about {facet_w:.1f} x {facet_h:.1f} cm (perimeter / 4n x
H / 2n) against the 2 x 3 cm pads, so the pads are still barely resolved. Run as its own
job (`python -m jaxbrace.experiments.fe_convergence`), not inside `jaxbrace twin`: the
finest level costs minutes per run on 2 cores.
"""


def _fe_text(fer, conv, static_conv=None):
    meta = fer["meta"]
    sh, pa = meta["shape"], meta["params"]
    t3, pr, t4, sens = fer["t3"], fer["pressure"], fer["t4"], fer["sensitivity"]
    ratios = [r["eq40_k"] / r["contact_k"] for r in t4 if abs(r["contact_k"]) > 200]
    lit = LITERATURE_PRESSURE_RANGE_KPA
    sd = fer["static_dynamic"]
    one = [r for r in sd if r["protocol"] == "one ring"]
    conc = [r["k_tangent_12mm"] / r["k_tangent_0mm"] for r in one]
    dyn_over_static = [r["k_fit_paper"] / r["k_static"] for r in one]
    c_old, c_new = fer["contact"]
    fix = fer["fixation"]
    fix_ratio = [fix[-1][f"one_ring_{n}"] / fix[0][f"one_ring_{n}"] for n in ("T11", "T7", "T4")]
    same = [r["fixation"] for r in fix[1:] if r["n_pinned"] == fix[0]["n_pinned"]]
    same_pins = (f"{', '.join(same)}: the mesh's layers are {sh['height'] / sh['n_height'] * 100:.2f} cm apart, so this "
                 f"height pins the same {fix[0]['n_pinned']} vertices as the default (an identical model): the "
                 f"fixation can only be varied in steps of one mesh layer here." if same else "")
    b = fer["bounds"]
    pp = fer["paper_pressure"]
    yr = fer["young"]
    mat = fer["matrix"]
    e_text = ""
    if "E_for_invivo_kPa" in yr[0]:
        e_paper = ", ".join(f"{r['E_for_paper_t3_kPa']:.0f}" for r in yr)
        e_invivo = ", ".join(f"{r['E_for_invivo_kPa']:.0f}" for r in yr)
        e_text = (f"By log-log interpolation of the one-ring stiffness over E, the paper's per-level values "
                  f"need E = {e_paper} kPa (T11, T7, T4) and the in-vivo "
                  f"{IN_VIVO_STIFFNESS[0]:.0f} N/m needs {e_invivo} kPa, at this mesh; "
                  f"k grows as E^{min(r['loglog_slope'] for r in yr):.2f} to E^{max(r['loglog_slope'] for r in yr):.2f} "
                  f"(below 1: the contact's own compliance does not scale with E). The mesh change of section 3.1 "
                  f"carries over to these moduli: a softer converged mesh needs a larger E.")
    study_mesh = f"{sh['n_cross']}x{sh['n_cross']}x{sh['n_height']}"
    factor_text = ""
    if conv is not None and len(conv) > 1 and any(r["mesh"] == study_mesh for r in conv):
        study = next(r for r in conv if r["mesh"] == study_mesh)
        fine = conv[-1]
        factors = [fine[f"k_fit_{n}"] / study[f"k_fit_{n}"] for n in ("T11", "T7", "T4")]
        factor_text = (f"The study mesh ({study_mesh}) is used for everything below (the finer meshes cost minutes "
                       f"per run); its one-ring stiffness is {', '.join(f'{1 / f:.2f}' for f in factors)} x that of the finest "
                       f"mesh ({fine['mesh']}) for T11, T7, T4: read every FE stiffness below as too high by that factor.")
        if "E_for_invivo_kPa" in fer["young"][0]:
            e_conv = [r["E_for_paper_t3_kPa"] * f ** (-1 / r["loglog_slope"]) for r, f in zip(fer["young"], factors)]
            factor_text += (f" Corrected by it (k ~ E^slope), the moduli that give the paper's Table 3 values on the "
                            f"finest mesh (itself not converged) are {', '.join(f'{e:.0f}' for e in e_conv)} kPa (T11, T7, T4).")
    return f"""## 3. MB-FE-style torso (paper Sections 2.1, 4.1, 4.2)

Torso (`fe_torso.TorsoShape`): elliptic cylinder along y, semi-axes a = {sh['half_width']} m (x),
b = {sh['half_depth']} m (z), height {sh['height']} m, axis at x = {sh['centre_x']} m, z = {sh['centre_z']} m (the rings'
centres); structured mesh {sh['n_cross']} x {sh['n_cross']} x {sh['n_height']} hexahedra mapped square -> ellipse, 6 linear
tetrahedra each ({meta['n_vertices']} vertices, {meta['n_tets']} tets), volume {meta['torso_volume_m3']:.4f} m^3, mass
{meta['torso_mass_kg']:.1f} kg (rho = 1250 kg/m^3). MuJoCo 3D flex, E = {pa['young']:g} Pa, nu = 0.394, damping
{pa['flex_damping']} s; {meta['n_pinned']} vertices below y = {sh['pinned_height']} m pinned (fixed to ring A). 18 box pads
(6 cm^2 faces, 1 cm thick), 6 per moving ring at {pa['pad_angles_deg']} deg around the axis, their
faces {1e3 * pa['pad_clearance']:g} mm off the mesh surface (the flex collision radius: they touch at home, section
3.4). Rings driven by MuJoCo `position` actuators on the leg tendons (kp = {pa['kp']:.3g} N/m, kv =
{pa['kv']:.3g} N s/m) tracking `jb.leg_lengths` of the cubic ({1e3 * pa['displacement']:g} mm in x, {pa['move_duration']} s, held
{pa['hold']} s: the paper's protocol), integrator "{pa['integrator']}", dt = {pa['timestep']} s, contact solref =
{pa['solref']}. Choices not in the paper: the shape and dimensions, the mesh, flex damping, pad
angles, drive gains, duration. The torso is weightless (its vertices carry an upward force
equal to their weight: rho g H / E = {meta['gravity_sag_ratio']:.2f}); the rings keep gravity. Force = contact
force of the pads on the torso, x component; "fit" = least-squares slope of force vs the
desired displacement over the run (the paper's linear fit). "all rings" is the paper's
scenario; "one ring" moves one ring while the other two hold home. FE part of this run:
{meta['fe_runtime_s']:.0f} s.

### 3.1 Mesh convergence

{_convergence_text(conv)}
{factor_text}

#### 3.1b Static linear FE: local refinement under the pads

{_static_convergence_text(static_conv, conv)}

### 3.2 Table 3 analogue (N/m, this run's mesh)

{_md_table(t3)}

ci95 is the line fit's 95 % interval, not the model's uncertainty: that is the mesh change
of 3.1.

### 3.3 Static vs dynamic stiffness

The paper protocol keeps the torso's {meta['torso_mass_kg']:.1f} kg of inertia (only gravity is cancelled) and
flex damping. Beside its fit: the secant F/x at the end of the move and of the hold, and a
{meta['slow_move_duration']:g} s ramp held {meta['slow_hold']:g} s (quasi-static): its fit, its static secant (mean force over
the last 0.2 s / -12 mm) and its tangent dF/dx at 0 and 12 mm (cubic fit of F(x) over the
ramp). N/m.

{_md_table(sd)}

One ring: the paper-protocol fit is {min(dyn_over_static):.3f} to {max(dyn_over_static):.3f} x the static secant, and the secant at
the end of the 1 s move {min(r['k_secant_end_of_move'] / r['k_static'] for r in one):.3f} to {max(r['k_secant_end_of_move'] / r['k_static'] for r in one):.3f} x (inertia and damping during the move); the static
curves are {'concave' if max(conc) < 1 else 'not uniformly concave'} (tangent at 12 mm / tangent at 0: {', '.join(f'{c:.2f}' for c in conc)}).
Curves: `fe_force_displacement.png` (solid: 1 s move, dashed: 4 s ramp).

### 3.4 Contact at home

{_md_table(fer['contact'])}

With the pads' faces on the mesh surface (the first version) the flex's collision radius made
every pad start in contact with contact.dist = {c_old['home_dist_min_mm']:.3g} to {c_old['home_dist_max_mm']:.3g} mm ({c_old['n_contacts_home']} contacts at
t = 0): a preload, force {c_old['force_home_T11_n']:.2g} N on T11 at zero displacement, and pads on both sides pressing
(the spikes at t = 0 of the first version's figure). With the pads {c_new['pad_clearance_mm']:g} mm out, the same
contacts are found at t = 0 but at dist {c_new['home_dist_min_mm']:.2g} to {c_new['home_dist_max_mm']:.2g} mm (touching), force {c_new['force_home_T11_n']:.2g} N.
T11's fit changes from {c_old['k_fit_T11']:.0f} to {c_new['k_fit_T11']:.0f} N/m, T7's from {c_old['k_fit_T7']:.0f} to {c_new['k_fit_T7']:.0f}, T4's from {c_old['k_fit_T4']:.0f} to
{c_new['k_fit_T4']:.0f}; T11's secant at the end of the move from {c_old['k_secant_T11']:.0f} to {c_new['k_secant_T11']:.0f} N/m; pads pressing at the
end of the move: {c_old['pads_pressing_end_of_move']} of 18 with the preload, {c_new['pads_pressing_end_of_move']} without (the preloaded pads on the trailing side
keep pushing back until they unload). Everything else in this report is without the preload.

### 3.5 Fixation height

{_md_table(fix)}

Pinned to ~L1 instead of below 7 cm, the one-ring stiffness changes by a factor
{', '.join(f'{r:.2f}' for r in fix_ratio)} (T11, T7, T4). {same_pins} Ring heights in {{A}}: {', '.join(f'{y:.3f}' for y in meta['ring_y_m'])} m; L1 and L3 taken as 2 and 4
vertebral levels (~3.5 cm each) below T11 (no scan: an assumption).

### 3.6 What the paper's number implies

Back-of-envelope per ring (N/m; E = {fe.YOUNG:g} Pa): flat punch on a half-space k = 2aE/(1 - nu^2)
per pad (a = radius of a 6 cm^2 disc), three pads pressing (six as an upper bound); shear
GA/L and bending 3EI/L^3 of the free segment between the pinned height and the ring; in
series.

{_md_table(b)}

E sweep (one-ring paper protocol, this mesh), N/m:

{_md_table(yr)}

{e_text}

### 3.7 Pressure, and the paper's inconsistency

{_md_table(pp)}

The paper's own stiffness x 12 mm / 6 cm^2 gives {min(r['implied_kpa'] for r in pp):.1f} to {max(r['implied_kpa'] for r in pp):.1f} kPa per level, yet it
prints {', '.join(f'{r["printed_kpa"]:g}' for r in pp)} kPa at T11, T7, T4 ({', '.join(f'{r["printed_over_implied"]:.2f}' for r in pp)} x the implied value), and
its printed mean {FE_MEAN_PRESSURE_PRINTED_KPA} kPa is not the mean of its three values ({sum(r['printed_kpa'] for r in pp) / 3:.2f}). The
printed pressures cannot come from its printed stiffness with one 6 cm^2 area per level.
Ours (kPa; "paper_style" = mean |F_x| / 6 cm^2 over the run, "peak_pad" = peak normal force of
one pad / 6 cm^2; literature {lit[0]:g}-{lit[1]:g} kPa):

{_md_table(pr)}

### 3.8 Per-pad forces and the level-stiffness matrix

![pad forces](fe_pad_forces.png)

Static level-stiffness matrix K[i, j] = force on the torso at ring i / displacement of
ring j (N/m; column j from the ring-j-alone ramp). The all-rings stiffness of a level is
the row sum (superposition; the last column is the all-rings ramp itself):

{_md_table(mat)}

Off-diagonal entries are {'negative' if all(mat[i][f"K_{LEVELS[j].split()[0]}"] < 0 for i in range(3) for j in range(3) if i != j) else 'of mixed sign'}: moving one ring drags the torso
along and the neighbouring rings' opposite pads take load, so a level's all-rings
stiffness (row sum) is much smaller than its one-ring stiffness and can be negative; the
per-pad forces show which pads carry it.

### 3.9 Section 4.2 pipeline (Table 4 analogue, N/m)

MuJoCo actuator forces tau fed to the analytical model of the brace MuJoCo simulates
(tendon legs: `massless_limbs`, consistent on both sides): F_e = J^T tau - M qdd - C qd - G
(Eq. 40), (q, qd, qdd) the desired cubic (as the paper) or the MuJoCo ring motion (finite
differences). contact_k is the slope of the true contact force; eq40_k_limb_brace feeds the
same forces to the brace with limb masses (the inconsistent first version). RMS residual of
Eq. (40) against the contact force, ring B, all rings, measured motion:
{meta['eq40_rms_residual_ringB_n']:.3g} N; at the held end point {100 * meta['eq40_end_relative_error_ringB']:.2g} %. Eq. (40) / contact slope ratios (rows with
|contact_k| > 200 N/m): {min(ratios):.3f} to {max(ratios):.3f} (the "discrete" integrator applies the actuators'
kv implicitly, so the recorded explicit actuator_force is not exactly what acted during the
move).

{_md_table(t4)}

### 3.10 Sensitivity (all rings, paper protocol)

{_md_table(sens)}

![force-displacement](fe_force_displacement.png)
"""


def write_report(out_dir, cc, facts, lc, lf, gap_facts, fer, conv, tp, wall, quick, static_conv=None):
    text = f"""# MuJoCo / MJX twin of the brace

Regenerate with `jaxbrace twin --out results{' --quick' if quick else ''}` ({wall:.0f} s on this machine, CPU-only JAX).
Code: `jaxbrace/twin/` (models, rollouts), `jaxbrace/experiments/twin_checks.py`,
`fe_analysis.py` (jobs), `twin_report.py` (this file); tests: `tests/test_twin_*.py`.

{_cross_check_text(cc, facts)}
{_limb_text(lc, lf, gap_facts)}
{_fe_text(fer, conv, static_conv)}
## 4. Throughput (CPU, this machine, one run)

{_md_table(tp) if tp else "Not in a --quick run."}

patient-steps/s = batch x steps / warm wall time (second call, compiled).
"""
    write_text_atomic(os.path.join(out_dir, "REPORT.md"), text)


def run_twin(out_root="results", config_dir=None, quick=False, log=print):
    """Run the twin's checks and FE experiments; write `<out_root>/mujoco/`.

    config_dir: a folder of TOML overrides (`jb.config_paths`); quick: the shorter variant
    set. Returns a dict of the headline facts.
    """
    out_dir = os.path.join(out_root, "mujoco")
    os.makedirs(out_dir, exist_ok=True)
    paths = jb.config_paths(config_dir)
    brace, torso = jb.load_config(paths["brace"]), jb.load_torso(paths["torso"])
    t0 = time.perf_counter()
    log("[1/4] dynamics cross-check")
    cc, series, facts = tc.cross_check(brace, torso, quick=quick)
    gap_facts = {}
    if not quick:
        gap_rows, gap_facts = tc.mjx_gap(brace, torso)
        cc = cc + gap_rows
    write_csv(os.path.join(out_dir, "cross_check.csv"), cc)
    plot_cross_check(os.path.join(out_dir, "cross_check.png"), series, tc.DT)
    log(f"[2/4] rigid-limb twin ({time.perf_counter() - t0:.0f} s)")
    lc, lf = tc.limb_check(brace, torso, **(dict(n_states=5, n_steps=300) if quick else {}))
    write_csv(os.path.join(out_dir, "limb_check.csv"), lc)
    log(f"[3/4] FE torso ({time.perf_counter() - t0:.0f} s)")
    fer = fa.fe_study(brace, quick=quick, log=log)
    write_csv(os.path.join(out_dir, "fe_table3_stiffness.csv"), fer["t3"])
    write_csv(os.path.join(out_dir, "fe_pressure.csv"), fer["pressure"])
    write_csv(os.path.join(out_dir, "fe_table4_eq40.csv"), fer["t4"])
    write_csv(os.path.join(out_dir, "fe_sensitivity.csv"), fer["sensitivity"])
    for name in ("static_dynamic", "matrix", "contact", "fixation", "young", "bounds", "paper_pressure"):
        write_csv(os.path.join(out_dir, f"fe_{name}.csv"), fer[name])
    plot_fe_force_displacement(os.path.join(out_dir, "fe_force_displacement.png"), fer)
    plot_pad_forces(os.path.join(out_dir, "fe_pad_forces.png"), fer, fer["meta"]["params"]["pad_angles_deg"])
    conv = read_convergence(os.path.join(out_dir, "fe_convergence.csv"))
    write_json(os.path.join(out_dir, "fe_meta.json"), fer["meta"], default=float)
    tp = None
    if not quick:
        log(f"[4/4] throughput ({time.perf_counter() - t0:.0f} s)")
        tp = tc.throughput(brace, torso)
        write_csv(os.path.join(out_dir, "throughput.csv"), tp)
    wall = time.perf_counter() - t0
    static_conv = read_static_convergence(os.path.join(out_dir, "fe_static_convergence.csv"))
    write_report(out_dir, cc, facts, lc, lf, gap_facts, fer, conv, tp, wall, quick, static_conv)
    log(f"wrote {out_dir}/ in {wall:.0f} s")
    return facts


def main(argv=None) -> int:
    """`python -m jaxbrace.experiments.twin_report`: the same as `jaxbrace twin` (flags and checks)."""
    from .cli import command_main

    return command_main("twin")(argv)


if __name__ == "__main__":
    raise SystemExit(main())
