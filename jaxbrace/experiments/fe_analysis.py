"""Analysis of the FE torso experiment (`jaxbrace.twin.fe_torso`): stiffness fits, pressures,
the Eq. (40) pipeline, and the FE job of the twin report (runs and tables, no files).

Only the public API is used (`jaxbrace`, `jaxbrace.twin`).
"""

import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxbrace as jb
from jaxbrace import twin
from jaxbrace.twin import fe_torso as fe

from .paper import FE_MEAN_PRESSURE_KPA as PAPER_P
from .paper import IN_VIVO_STIFFNESS as INVIVO
from .paper import LEVELS
from .paper import TABLE3_FE_STIFFNESS as PAPER_T3
from .paper import TABLE4_EQ40_STIFFNESS as PAPER_T4


def fit_stiffness(displacement, force):
    """Least-squares line force = k displacement + c (the paper's linear fit in MATLAB's CFT).

    Args: displacement (T,) m, force (T,) N, both signed along x (force on the torso).
    Returns (k N/m, half-width of its 95 % confidence interval N/m, c N).
    """
    x, f = np.asarray(displacement, float), np.asarray(force, float)
    if x.shape != f.shape or x.ndim != 1 or len(x) < 3:
        raise ValueError(f"need two equal (T,) arrays with T >= 3, got {x.shape}, {f.shape}")
    if np.ptp(x) == 0.0:  # a ring that did not move: no slope
        return float("nan"), float("nan"), float(np.mean(f))
    a = np.stack([x, np.ones_like(x)], axis=1)
    coef, *_ = np.linalg.lstsq(a, f, rcond=None)
    dof = len(x) - 2
    sigma2 = float(np.sum((a @ coef - f) ** 2)) / dof
    cov = sigma2 * np.linalg.inv(a.T @ a)
    return float(coef[0]), float(1.96 * np.sqrt(cov[0, 0])), float(coef[1])


def interaction_x(run):
    """(T, 3) x force (N) that the brace exerts on the torso at rings B, C, D (= -pads' force)."""
    t = len(run["t"])
    return -run["pad_force"].reshape(t, 3, 6, 3).sum(axis=2)[..., 0]


def stiffness_table(run, against="measured"):
    """Per ring (3,) of (k, ci95, c) from force on the torso vs ring x displacement.

    against: "measured" (ring displacement in MuJoCo) or "desired" (the cubic, as the paper).
    """
    f = interaction_x(run)
    x = run["q"][:, 0::6] if against == "measured" else run["q_des"][:, 0::6]
    return [fit_stiffness(x[:, k], f[:, k]) for k in range(3)]


def pressure_table(run):
    """Per ring: paper-style pressure mean_t |F_x| / 6 cm^2, peak pad pressure (peak normal
    force of one pad / 6 cm^2) and peak mean pressure over the pads in contact (kPa)."""
    t = len(run["t"])
    normals = np.array([p[2] for p in run["info"]["pads"]]).reshape(3, 6, 3)
    pf = run["pad_force"].reshape(t, 3, 6, 3)
    normal_force = np.einsum("tkpi,kpi->tkp", pf, normals)  # >= 0 when pressed
    fx = np.abs(interaction_x(run))
    rows = []
    for k in range(3):
        n_contact = np.maximum((normal_force[:, k] > 1e-3).sum(axis=1), 1)
        rows.append(dict(
            paper_style_kpa=float(fx[:, k].mean() / fe.PAD_AREA / 1e3),
            peak_pad_kpa=float(normal_force[:, k].max() / fe.PAD_AREA / 1e3),
            peak_contact_mean_kpa=float((normal_force[:, k].sum(axis=1) / (n_contact * fe.PAD_AREA)).max() / 1e3),
            peak_force_n=float(fx[:, k].max()),
        ))
    return rows


def _eq40_one(brace, q, qd, qdd, tau):
    return (jb.jacobian(brace, q).T @ tau - jb.mass_matrix(brace, q) @ qdd
            - jb.coriolis_forces(brace, q, qd) - jb.gravity_forces(brace, q))


_eq40_batch = jax.jit(jax.vmap(_eq40_one, in_axes=(None, 0, 0, 0, 0)))


def eq40_wrench(brace, run, motion="desired"):
    """Paper Eq. (40): F_e = J^T tau - M qdd - C qd - G from the MuJoCo actuator forces.

    brace: the analytical model the forces are fed to (use the one MuJoCo simulated:
    `twin.massless_limbs(brace)` for the tendon-leg FE model).
    motion: "desired" (the cubic q, qd, qdd, as the paper) or "measured" (MuJoCo ring poses,
    qd and qdd by central differences). Returns (T, 18) generalised wrench on the torso.
    """
    t = jnp.asarray(run["t"])
    if motion == "desired":
        # The cubic is exactly recovered from its end point and duration.
        q, qd, qdd = jb.cubic_trajectory(jnp.asarray(run["q_des"][-1]), float(run["move_duration"]), t)
    elif motion == "measured":
        q = jnp.asarray(run["q"])
        qd = jnp.gradient(q, t, axis=0)
        qdd = jnp.gradient(qd, t, axis=0)
    else:
        raise ValueError(f"motion must be 'desired' or 'measured', got {motion!r}")
    return np.asarray(_eq40_batch(brace, q, qd, qdd, jnp.asarray(run["tau"])))


def _k_desired(run):
    return stiffness_table(run, against="desired")


def _ring_y(brace):
    return [float(brace.ring_origins[k][1]) for k in range(3)]


def tangent_stiffness(run, k, at, move_duration):
    """Tangent stiffness dF/dx (N/m) of ring k at displacement `at` (m) from a cubic
    polynomial fitted to force vs desired displacement over the move (t <= move_duration)."""
    sel = run["t"] <= move_duration + 1e-12
    x, f = run["q_des"][sel, 6 * k], interaction_x(run)[sel, k]
    return float(np.polyval(np.polyder(np.polyfit(x, f, 3)), at))


def force_at(run, t):
    """(3,) x force on the torso (N) at the sample closest to time t (s)."""
    return interaction_x(run)[int(np.argmin(np.abs(run["t"] - t)))]


def pad_normal_forces(run, index=-1):
    """(3, 6) normal force (N, >= 0 pressing) of each pad at sample `index`."""
    normals = np.array([p[2] for p in run["info"]["pads"]]).reshape(3, 6, 3)
    pf = run["pad_force"][index].reshape(3, 6, 3)
    return np.einsum("kpi,kpi->kp", pf, normals)


def analytic_bounds(brace, shape, young=fe.YOUNG, poisson=fe.POISSON, pad_area=fe.PAD_AREA):
    """Back-of-envelope stiffness per ring (N/m): flat punch on a half-space per pad,
    k = 2 a E / (1 - nu^2) (a = radius of a disc of the pad's area); shear G A / L and
    bending 3 E I / L^3 of the free segment between the pinned height and the ring (elliptic
    section, bending about the sagittal axis), in series; and everything in series."""
    a_pad = np.sqrt(pad_area / np.pi)
    k_pad = 2 * a_pad * young / (1 - poisson**2)
    g = young / (2 * (1 + poisson))
    area = np.pi * shape.half_width * shape.half_depth
    inertia = np.pi * shape.half_width**3 * shape.half_depth / 4
    rows = []
    for k, y in enumerate(_ring_y(brace)):
        length = y - shape.pinned_height
        k_shear, k_bend = g * area / length, 3 * young * inertia / length**3
        k_seg = 1 / (1 / k_shear + 1 / k_bend)
        rows.append(dict(level=LEVELS[k], free_length_m=length, k_punch_one_pad=k_pad, k_punch_three_pads=3 * k_pad,
                         k_punch_six_pads=6 * k_pad, k_shear=k_shear, k_bending=k_bend, k_segment=k_seg,
                         k_series_three_pads=1 / (1 / (3 * k_pad) + 1 / k_seg),
                         k_series_six_pads=1 / (1 / (6 * k_pad) + 1 / k_seg)))
    return rows


def paper_pressure_check():
    """The paper's k x 12 mm / 6 cm^2 (kPa) per level against its printed pressures."""
    rows = []
    for k in range(3):
        implied = PAPER_T3[k][0] * 12e-3 / fe.PAD_AREA / 1e3
        rows.append(dict(level=LEVELS[k], paper_k=PAPER_T3[k][0], implied_kpa=implied, printed_kpa=PAPER_P[k],
                         printed_over_implied=PAPER_P[k] / implied))
    return rows


def _interp_young(youngs, ks, target):
    """E (Pa) where k(E) = target, by log-log interpolation (extrapolation flagged by the caller)."""
    lx, ly = np.log(np.asarray(youngs)), np.log(np.maximum(np.asarray(ks), 1e-9))
    slope = np.polyfit(lx, ly, 1)
    return float(np.exp((np.log(target) - slope[1]) / slope[0])), float(slope[0])


def fe_study(brace, quick=False, log=print):
    """The FE experiments of the twin report (runs and tables, no files).

    brace: the brace config; the FE model's legs are tendons, so Eq. (40) is fed
    `massless_limbs(brace)` (and the full brace for contrast). quick: fewer variants.
    Returns a dict of row lists, facts and the runs the figures need.
    """
    shape, params = fe.TorsoShape(), fe.FEParams()
    slow = params._replace(move_duration=4.0, hold=1.0)
    t0 = time.perf_counter()
    run = lambda sh, pa, every=3: fe.run_fe_experiment(brace, sh, pa, record_every=every)
    base = run(shape, params)
    base_runtime = time.perf_counter() - t0
    singles = [run(shape, params._replace(moving_rings=(k,))) for k in range(3)]
    log(f"  FE paper protocol, all rings and one ring ({time.perf_counter() - t0:.0f} s)")
    slow_all = run(shape, slow, 5)
    slow_singles = [run(shape, slow._replace(moving_rings=(k,)), 5) for k in range(3)]
    log(f"  FE slow ramps ({time.perf_counter() - t0:.0f} s)")
    preload = run(shape, params._replace(pad_clearance=0.0))
    x_end = params.displacement

    # Static vs dynamic stiffness, per ring, both protocols.
    sd = []
    for label, dyn, qs in (("all rings", [base] * 3, [slow_all] * 3), ("one ring", singles, slow_singles)):
        for k in range(3):
            sd.append(dict(protocol=label, level=LEVELS[k],
                           k_fit_paper=_k_desired(dyn[k])[k][0],
                           k_secant_end_of_move=float(force_at(dyn[k], params.move_duration)[k] / x_end),
                           k_secant_end_of_hold=float(static_force(dyn[k])[k] / x_end),
                           k_fit_slow_ramp=_k_desired(qs[k])[k][0],
                           k_static=float(static_force(qs[k])[k] / x_end),
                           k_tangent_0mm=tangent_stiffness(qs[k], k, 0.0, slow.move_duration),
                           k_tangent_12mm=tangent_stiffness(qs[k], k, x_end, slow.move_duration)))
    # Level-stiffness matrix (static): K[i, j] = force on the torso at ring i / displacement of ring j.
    kmat = np.array([[float(static_force(slow_singles[j])[i] / x_end) for j in range(3)] for i in range(3)])
    k_all = static_force(slow_all) / x_end
    matrix = [dict(level=LEVELS[i], **{f"K_{LEVELS[j].split()[0]}": float(kmat[i, j]) for j in range(3)},
                   row_sum=float(kmat[i].sum()), all_rings_static=float(k_all[i])) for i in range(3)]

    # Contact at home: preload (pads on the mesh surface) vs none (pads at the flex radius).
    k_pre, k_new = _k_desired(preload), _k_desired(base)
    contact = [dict(variant=name, pad_clearance_mm=1e3 * clear, home_dist_min_mm=1e3 * float(r["home_dist"].min()),
                    home_dist_max_mm=1e3 * float(r["home_dist"].max()), n_contacts_home=len(r["home_dist"]),
                    force_home_T11_n=float(interaction_x(r)[0, 0]),
                    k_fit_T11=ks[0][0], k_fit_T7=ks[1][0], k_fit_T4=ks[2][0],
                    k_secant_T11=float(force_at(r, params.move_duration)[0] / x_end),
                    pads_pressing_end_of_move=int((pad_normal_forces(
                        r, int(np.argmin(np.abs(r["t"] - params.move_duration)))) > 1e-3).sum()))
               for name, clear, r, ks in (("pads on the mesh surface (first version)", 0.0, preload, k_pre),
                                          ("pads at the flex radius (now)", params.pad_clearance, base, k_new))]

    # Fixation height: pinned below 7 cm (default), to about L3 and about L1 (ring B = T11;
    # lumbar vertebrae taken as ~3.5 cm, so L1 ~ 2 and L3 ~ 4 levels below T11).
    y_b = _ring_y(brace)[0]
    heights = [("hip (default)", shape.pinned_height), ("to ~L3", y_b - 0.14), ("to ~L1", y_b - 0.07)]
    if quick:
        heights = heights[:1] + heights[2:]
    fixation = []
    for name, h in heights:
        sh = shape._replace(pinned_height=h)
        rs = [singles[k] if h == shape.pinned_height else run(sh, params._replace(moving_rings=(k,))) for k in range(3)]
        rb = base if h == shape.pinned_height else run(sh, params)
        ka = _k_desired(rb)
        fixation.append(dict(fixation=name, pinned_height_m=h, n_pinned=rs[0]["info"]["n_pinned"],
                             one_ring_T11=_k_desired(rs[0])[0][0], one_ring_T7=_k_desired(rs[1])[1][0],
                             one_ring_T4=_k_desired(rs[2])[2][0],
                             all_rings_T11=ka[0][0], all_rings_T7=ka[1][0], all_rings_T4=ka[2][0]))
    log(f"  FE preload, fixation ({time.perf_counter() - t0:.0f} s)")

    # E sweep, one-ring paper protocol: the modulus that gives the paper's per-level stiffness.
    youngs = [fe.YOUNG] + ([] if quick else [2.5e4, 5e4])
    ks_e = {fe.YOUNG: [_k_desired(singles[k])[k][0] for k in range(3)]}
    for e in youngs[1:]:
        ks_e[e] = [_k_desired(run(shape, params._replace(young=e, moving_rings=(k,))))[k][0] for k in range(3)]
    young_rows = []
    for k in range(3):
        row = dict(level=LEVELS[k], **{f"k_E{e / 1e3:g}kPa": ks_e[e][k] for e in youngs})
        if len(youngs) > 1:
            kk = [ks_e[e][k] for e in youngs]
            e_invivo, slope = _interp_young(youngs, kk, INVIVO[0])
            e_paper, _ = _interp_young(youngs, kk, PAPER_T3[k][0])
            row.update(E_for_invivo_kPa=e_invivo / 1e3, E_for_paper_t3_kPa=e_paper / 1e3, loglog_slope=slope)
        young_rows.append(row)
    log(f"  FE E sweep ({time.perf_counter() - t0:.0f} s)")

    t3 = [dict(level=LEVELS[k], paper_k=PAPER_T3[k][0], paper_pm=PAPER_T3[k][1],
               invivo_k=INVIVO[0], invivo_sd=INVIVO[1],
               all_rings_k=_k_desired(base)[k][0], all_rings_ci95=_k_desired(base)[k][1],
               all_rings_k_vs_measured_x=stiffness_table(base, against="measured")[k][0],
               one_ring_k=_k_desired(singles[k])[k][0], one_ring_ci95=_k_desired(singles[k])[k][1],
               one_ring_static=sd[3 + k]["k_static"]) for k in range(3)]
    pr = pressure_table(base)
    pr1 = [pressure_table(singles[k])[k] for k in range(3)]
    pressure = [dict(level=LEVELS[k], paper_kpa=PAPER_P[k],
                     all_rings_paper_style_kpa=pr[k]["paper_style_kpa"], all_rings_peak_pad_kpa=pr[k]["peak_pad_kpa"],
                     all_rings_peak_force_n=pr[k]["peak_force_n"],
                     one_ring_paper_style_kpa=pr1[k]["paper_style_kpa"], one_ring_peak_pad_kpa=pr1[k]["peak_pad_kpa"],
                     one_ring_peak_force_n=pr1[k]["peak_force_n"]) for k in range(3)]

    # Section 4.2 pipeline: MuJoCo actuator forces into the analytical model of the brace
    # MuJoCo simulated (tendon legs: massless limbs); the full brace for contrast.
    model_brace = twin.massless_limbs(brace)
    t4 = []
    for label, runs in (("all rings", [base] * 3), ("one ring", singles)):
        direct = [fit_stiffness(runs[k]["q_des"][:, 6 * k], interaction_x(runs[k])[:, k]) for k in range(3)]
        for motion in ("desired", "measured"):
            for k in range(3):
                fit = fit_stiffness(runs[k]["q_des"][:, 6 * k], eq40_wrench(model_brace, runs[k], motion)[:, 6 * k])
                fit_full = fit_stiffness(runs[k]["q_des"][:, 6 * k], eq40_wrench(brace, runs[k], motion)[:, 6 * k])
                t4.append(dict(protocol=label, motion=motion, level=LEVELS[k], paper_k=PAPER_T4[k][0],
                               paper_pm=PAPER_T4[k][1], eq40_k=fit[0], eq40_ci95=fit[1], contact_k=direct[k][0],
                               eq40_k_limb_brace=fit_full[0]))
    w = eq40_wrench(model_brace, base, "measured")
    fb = interaction_x(base)
    resid = float(np.sqrt(np.mean((w[:, 0] - fb[:, 0]) ** 2)))
    end_rel = float(abs(w[-1, 0] - fb[-1, 0]) / abs(fb[-1, 0]))

    variants = [("baseline", shape, params, base)]
    if not quick:
        variants += [("solref timeconst 0.02", shape, params._replace(solref=(0.02, 1.0)), None),
                     ("solimp soft 0.5 0.9 0.005", shape, params._replace(solimp=(0.5, 0.9, 0.005, 0.5, 2.0)), None),
                     ("timestep 1 ms", shape, params._replace(timestep=1e-3), None)]
    sensitivity = []
    for name, sh, pa, r in variants:
        t1 = time.perf_counter()
        r = r if r is not None else run(sh, pa, max(1, int(round(6e-3 / pa.timestep))))
        ks = _k_desired(r)
        sensitivity.append(dict(variant=name, solref=" ".join(map(str, pa.solref)), solimp=" ".join(map(str, pa.solimp[:3])),
                                timestep=pa.timestep, k_T11=ks[0][0], k_T7=ks[1][0], k_T4=ks[2][0],
                                runtime_s=base_runtime if name == "baseline" else time.perf_counter() - t1))
    log(f"  FE sensitivity ({time.perf_counter() - t0:.0f} s)")
    info = base["info"]
    meta = dict(torso_mass_kg=info["mass"], torso_volume_m3=info["volume"], n_vertices=len(info["points"]),
                n_tets=len(info["tets"]), n_pinned=info["n_pinned"], shape=shape._asdict(), params=params._asdict(),
                slow_move_duration=slow.move_duration, slow_hold=slow.hold,
                eq40_rms_residual_ringB_n=resid, eq40_end_relative_error_ringB=end_rel,
                baseline_runtime_s=base_runtime, fe_runtime_s=time.perf_counter() - t0,
                gravity_sag_ratio=fe.DENSITY * 9.81 * shape.height / fe.YOUNG, ring_y_m=_ring_y(brace))
    return dict(t3=t3, static_dynamic=sd, matrix=matrix, contact=contact, fixation=fixation, young=young_rows,
                bounds=analytic_bounds(brace, shape), paper_pressure=paper_pressure_check(),
                pressure=pressure, t4=t4, sensitivity=sensitivity, meta=meta,
                base=base, singles=singles, slow_all=slow_all, slow_singles=slow_singles, preload=preload)


def static_force(run, window=0.2):
    """(3,) mean x force on the torso (N) over the last `window` s of the hold."""
    t = run["t"]
    return interaction_x(run)[t >= t[-1] - window].mean(axis=0)


def convergence_level(brace, shape, params):
    """One mesh level: per ring, the one-ring fit slope and static secant (N/m)."""
    row = dict(mesh=f"{shape.n_cross}x{shape.n_cross}x{shape.n_height}")
    for k, name in enumerate(("T11", "T7", "T4")):
        run = fe.run_fe_experiment(brace, shape, params._replace(moving_rings=(k,)), record_every=3)
        row[f"k_fit_{name}"] = _k_desired(run)[k][0]
        row[f"k_static_{name}"] = float(static_force(run)[k] / params.displacement)
        row["n_vertices"], row["n_tets"] = len(run["info"]["points"]), len(run["info"]["tets"])
    return row
