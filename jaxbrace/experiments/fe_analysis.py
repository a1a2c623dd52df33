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


def fe_study(brace, quick=False, log=print):
    """The FE experiments of the twin report: runs, Table 3/4 analogues, pressures, sensitivity.

    brace: the brace config (limb masses included; the FE model's legs are tendons, see
    `eq40` rows). quick: leave out the fine mesh. Returns a dict of rows and the runs.
    """
    shape, params = fe.TorsoShape(), fe.FEParams()
    t0 = time.perf_counter()
    base = fe.run_fe_experiment(brace, shape, params)
    base_runtime = time.perf_counter() - t0
    singles = [fe.run_fe_experiment(brace, shape, params._replace(moving_rings=(k,))) for k in range(3)]
    log(f"  FE baseline and one-ring runs ({time.perf_counter() - t0:.0f} s)")
    k_sim = _k_desired(base)
    k_sim_meas = stiffness_table(base, against="measured")
    k_single = [_k_desired(singles[k])[k] for k in range(3)]
    t3 = [dict(level=LEVELS[k], paper_k=PAPER_T3[k][0], paper_pm=PAPER_T3[k][1],
               invivo_k=INVIVO[0], invivo_sd=INVIVO[1],
               all_rings_k=k_sim[k][0], all_rings_ci95=k_sim[k][1],
               all_rings_k_vs_measured_x=k_sim_meas[k][0],
               one_ring_k=k_single[k][0], one_ring_ci95=k_single[k][1]) for k in range(3)]
    pr = pressure_table(base)
    pr1 = [pressure_table(singles[k])[k] for k in range(3)]
    pressure = [dict(level=LEVELS[k], paper_kpa=PAPER_P[k],
                     all_rings_paper_style_kpa=pr[k]["paper_style_kpa"], all_rings_peak_pad_kpa=pr[k]["peak_pad_kpa"],
                     all_rings_peak_contact_mean_kpa=pr[k]["peak_contact_mean_kpa"],
                     all_rings_peak_force_n=pr[k]["peak_force_n"],
                     one_ring_paper_style_kpa=pr1[k]["paper_style_kpa"], one_ring_peak_pad_kpa=pr1[k]["peak_pad_kpa"],
                     one_ring_peak_force_n=pr1[k]["peak_force_n"]) for k in range(3)]
    # Section 4.2 pipeline: MuJoCo actuator forces into the analytical model of the brace
    # MuJoCo simulated (tendon legs: massless limbs).
    model_brace = twin.massless_limbs(brace)
    t4 = []
    for label, runs in (("all rings", [base] * 3), ("one ring", singles)):
        direct = [fit_stiffness(runs[k]["q_des"][:, 6 * k], interaction_x(runs[k])[:, k]) for k in range(3)]
        for motion in ("desired", "measured"):
            for k in range(3):
                w = eq40_wrench(model_brace, runs[k], motion)
                fit = fit_stiffness(runs[k]["q_des"][:, 6 * k], w[:, 6 * k])
                t4.append(dict(protocol=label, motion=motion, level=LEVELS[k], paper_k=PAPER_T4[k][0],
                               paper_pm=PAPER_T4[k][1], eq40_k=fit[0], eq40_ci95=fit[1], contact_k=direct[k][0]))
    w = eq40_wrench(model_brace, base, "measured")
    resid = float(np.sqrt(np.mean((w[:, 0] - interaction_x(base)[:, 0]) ** 2)))
    end_rel = float(abs(w[-1, 0] - interaction_x(base)[-1, 0]) / abs(interaction_x(base)[-1, 0]))

    variants = [("baseline", shape, params)]
    for tc in (0.005, 0.02, 0.04):
        variants.append((f"solref timeconst {tc}", shape, params._replace(solref=(tc, 1.0))))
    variants.append(("solimp soft 0.5 0.9 0.005", shape, params._replace(solimp=(0.5, 0.9, 0.005, 0.5, 2.0))))
    variants.append(("mesh 3x3x6", shape._replace(n_cross=3, n_height=6), params))
    if not quick:
        variants.append(("mesh 6x6x12", shape._replace(n_cross=6, n_height=12), params))
    variants.append(("timestep 1 ms", shape, params._replace(timestep=1e-3)))
    sensitivity = []
    for name, sh, pa in variants:
        t1 = time.perf_counter()
        run = base if name == "baseline" else fe.run_fe_experiment(
            brace, sh, pa, record_every=max(1, int(round(6e-3 / pa.timestep))))
        runtime = base_runtime if name == "baseline" else time.perf_counter() - t1
        ks, p = _k_desired(run), pressure_table(run)
        sensitivity.append(dict(variant=name, solref=" ".join(map(str, pa.solref)), solimp=" ".join(map(str, pa.solimp[:3])),
                                mesh=f"{sh.n_cross}x{sh.n_cross}x{sh.n_height}", n_vertices=len(run["info"]["points"]),
                                k_T11=ks[0][0], k_T7=ks[1][0], k_T4=ks[2][0],
                                peak_force_T11_n=p[0]["peak_force_n"], peak_pad_T11_kpa=p[0]["peak_pad_kpa"],
                                runtime_s=runtime))
    log(f"  FE sensitivity ({time.perf_counter() - t0:.0f} s)")
    info = base["info"]
    meta = dict(torso_mass_kg=info["mass"], torso_volume_m3=info["volume"], n_vertices=len(info["points"]),
                n_tets=len(info["tets"]), n_pinned=info["n_pinned"], shape=shape._asdict(), params=params._asdict(),
                eq40_rms_residual_ringB_n=resid, eq40_end_relative_error_ringB=end_rel,
                baseline_runtime_s=base_runtime,
                gravity_sag_ratio=fe.DENSITY * 9.81 * shape.height / fe.YOUNG)
    return dict(t3=t3, pressure=pressure, t4=t4, sensitivity=sensitivity, meta=meta, base=base, singles=singles)
