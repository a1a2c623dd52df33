"""`jaxbrace patient`: identify a patient's torso from a short calibration move, then control
with a per-patient force feedforward (issue 12).

Jobs (each returns data; `run_patient` saves them and writes results/patient/):
  design   the calibration move: amplitude and duration of a cubic by gradient of an
           A-optimal criterion (var K^) on the Fisher information, under the pad-pressure
           limit and the stroke; compared with a near-step and a chirp;
  identify one calibration per patient (IDC, noisy force sensor), four estimators;
  control  the controllers on the same patients; fraction meeting both criteria
           (final position error < 4 % of the move, peak pad pressure < the limit);
  mc       identify + control at several force-noise levels and with a wrong torso mass;
  report   REPORT.md and figures from summary.json.
"""

import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

import jaxbrace as jb

from .files import JobError, write_bytes_atomic, write_csv, write_json

PRESSURE_LIMIT_KPA = 112.0  # upper end of the literature range the paper quotes (Section 4.2)
POSITION_TOL = 0.04  # final position error < 4 % of the move (paper's design criterion)
MOVE_M = 0.012
FORCE_NOISE_N = 2.0
NOISE_LEVELS = (0.5, 2.0, 5.0)
WRONG_MASS_FACTOR = 3.0  # patients' x torso mass 3x what the prior and the IDC assume
CAL_STEPS = 500  # calibration window (s = steps * dt): move + hold
CONTROL_STEPS = 2500  # the paper's 2 s move and 0.5 s of hold (the feedforward loop settles in ~0.5 s)
FORCE_COMPONENTS = (0, 1, 2, 6, 7, 8, 12, 13, 14)  # force (not torque) entries of the wrench
METHODS = ("least_squares", "eq40", "output_error", "rls")
OE_ITERS = 5  # Levenberg-Marquardt Jacobians per patient (the start + 4 candidates)
CHUNK = 50
TUNE_ITERS = 3  # Adam steps of the per-patient feedforward tuning (plus one evaluation)
TUNE_LR = 0.02  # on log factors: ~2 % per step
TUNE_CHUNK = 20
TUNE_SEED0 = 20_000  # noise seeds of the tuning rollouts (the evaluation uses 10_000 + i)


# --- setup -----------------------------------------------------------------------------------

def _tuning_cfg(config_dir):
    from tuning import config as tcfg

    path = None if config_dir is None else Path(config_dir) / "tuning.toml"
    return tcfg.load(path if path is not None and path.exists() else None)


def with_force_noise(params: jb.SimParams, noise_std: float) -> jb.SimParams:
    """params with white force noise (N) on every force component of the wrench sensor."""
    w = params.sensors.wrench
    noise = jnp.zeros(18).at[jnp.asarray(FORCE_COMPONENTS)].set(noise_std)
    return params._replace(sensors=params.sensors._replace(wrench=w._replace(noise_std=noise)))


def broadcast(tree, n):
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (n,) + jnp.shape(a)), tree)


def true_theta(torsos: jb.Torso):
    """(n, 3, 3) [M, C, K] in x per patient and ring."""
    return jnp.stack([torsos.mass[..., 0], torsos.damping[..., 0], torsos.stiffness[..., 0]], axis=-1)


def population_theta(torso: jb.Torso, cfg: dict):
    """(3, 3) the population mean [M, C, K] (the configured torso's M, C; ref [13]'s K)."""
    k = cfg["patients"]["stiffness_mean"]
    return jnp.stack([torso.mass[:, 0], torso.damping[:, 0], jnp.full(3, k)], axis=-1)


def batched(fn, tree, chunk=CHUNK, log=None, what=""):
    """fn (vmapped, jitted) over a leading patient axis in chunks split across the devices;
    the last chunk is padded with copies of patient 0 (one compile)."""
    n = jax.tree.leaves(tree)[0].shape[0]
    chunk = min(chunk, n)
    outs = []
    t0 = time.perf_counter()
    for i in range(0, n, chunk):
        part = jax.tree.map(lambda a: a[i:i + chunk], tree)
        m = jax.tree.leaves(part)[0].shape[0]
        if m < chunk:
            part = jax.tree.map(lambda a: jnp.concatenate([a, jnp.broadcast_to(a[:1], (chunk - m,) + a.shape[1:])]), part)
        out = jax.device_get(fn(jb.shard_batch(part)))
        outs.append(jax.tree.map(lambda a: np.asarray(a)[:m], out))
        if log is not None and (i == 0 or n > 4 * chunk):
            el = time.perf_counter() - t0
            done = min(i + chunk, n)
            log(f"  {what}: {done}/{n} patients in {el:.1f} s" + (" (incl. compile)" if i == 0 else
                f", ~{el / done * (n - done):.0f} s to go"))
    res = jax.tree.map(lambda *a: np.concatenate(a), *outs)
    if log is not None:
        log(f"  {what}: {n} patients in {time.perf_counter() - t0:.1f} s")
    return res


# --- 2. calibration move design --------------------------------------------------------------

def _cubic_signals(amplitude, duration, t):
    s = jnp.clip(t / duration, 0.0, 1.0)
    moving = (t <= duration)
    x = amplitude * (3 * s**2 - 2 * s**3)
    v = jnp.where(moving, amplitude * (6 * s - 6 * s**2) / duration, 0.0)
    a = jnp.where(moving, amplitude * (6 - 12 * s) / duration**2, 0.0)
    return a, v, x


def _chirp_signals(amplitude, f0, f1, t):
    """x = A (1 - cos(phi(t))) / 2 with a linear chirp phi' = 2 pi f(t), f from f0 to f1."""
    tw = t[-1]
    f = f0 + (f1 - f0) * t / tw
    phi = 2 * jnp.pi * (f0 * t + 0.5 * (f1 - f0) * t**2 / tw)
    dphi, ddphi = 2 * jnp.pi * f, 2 * jnp.pi * (f1 - f0) / tw
    x = amplitude * (1 - jnp.cos(phi)) / 2
    v = amplitude * jnp.sin(phi) * dphi / 2
    a = amplitude * (jnp.cos(phi) * dphi**2 + jnp.sin(phi) * ddphi) / 2
    return a, v, x


def move_information(signals, noise_std):
    """(3, 3) Fisher information of [M, C, K] of one ring for a planned motion (a, v, x)
    with white force noise (rest pose known: the home pose, unloaded); under the IDC the
    ring follows the plan."""
    a, v, x = signals
    mat = jnp.stack([a, v, x], axis=-1)[:, None, :]
    return jb.fisher_information(mat, noise_std)[0]


def _criteria(info):
    cov = jb.solve(info, jnp.eye(3))
    return dict(var_k=cov[2, 2], logdet=jnp.linalg.slogdet(info)[1], cov=cov)


def _peak_force(signals, theta, sharp=None):
    a, v, x = signals
    f = jnp.abs(theta[0] * a + theta[1] * v + theta[2] * x)
    if sharp is None:
        return jnp.max(f)
    return jax.scipy.special.logsumexp(sharp * f) / sharp  # smooth max for the gradient


def design_calibration(cfg: dict, torso: jb.Torso, dt=1e-3, n_steps=CAL_STEPS, noise_std=FORCE_NOISE_N,
                       pressure_limit_kpa=PRESSURE_LIMIT_KPA, stroke_m=0.05, margin=0.9, iters=400):
    """Gradient design of the calibration cubic (amplitude A, duration T) on an A-optimal
    criterion, var(K^) from the Fisher information of [M, C, K], subject to the
    peak force of a stiff patient (mean + 2 std in K, +40 % C and M) <= margin x limit
    and |A| <= stroke; T in [0.1 s (3x the IDC's time constant), 0.8 window]. Compared with a near-step (T = 20 ms)
    and a chirp (0.5-5 Hz, within the IDC's bandwidth) at their largest pressure-feasible amplitudes, and the paper's
    2 s move seen through the same window."""
    t = jnp.arange(n_steps, dtype=jnp.float64) * dt
    pc = cfg["patients"]
    stiff = jnp.array([1.4 * torso.mass[0, 0], 1.4 * torso.damping[0, 0],
                       pc["stiffness_mean"] + 2 * pc["stiffness_std"]])
    nominal = jnp.array([torso.mass[0, 0], torso.damping[0, 0], pc["stiffness_mean"]])
    f_max = margin * pressure_limit_kpa * 1e3 * jb.CONTACT_AREA_M2
    t_lo, t_hi = 0.1, 0.8 * n_steps * dt

    def unpack(u):
        amp = stroke_m * jax.nn.sigmoid(u[0])
        dur = t_lo + (t_hi - t_lo) * jax.nn.sigmoid(u[1])
        return amp, dur

    def objective(u):
        amp, dur = unpack(u)
        sig = _cubic_signals(amp, dur, t)
        c = _criteria(move_information(sig, noise_std))
        over = jnp.maximum(_peak_force(sig, stiff, sharp=2.0) / f_max - 1.0, 0.0)
        return jnp.log(c["var_k"]) + 1e3 * over**2

    opt = optax.adam(0.05)
    u = jnp.array([-1.0, 0.0])
    state = opt.init(u)
    vg = jax.jit(jax.value_and_grad(objective))
    history = []
    with jax.numpy_dtype_promotion("standard"):  # optax's step count is an int32
        for i in range(iters):
            val, g = vg(u)
            upd, state = opt.update(g, state, u)
            u = optax.apply_updates(u, upd)
            history.append(float(val))
    amp, dur = (float(a) for a in unpack(u))
    # a feasible final point: scale the amplitude back onto the limit if the penalty left it over
    sig = _cubic_signals(amp, dur, t)
    over = float(_peak_force(sig, stiff)) / f_max
    if over > 1.0:
        amp /= over

    def largest_amplitude(make):  # peak force is linear in the amplitude
        return min(stroke_m, f_max / float(_peak_force(make(1.0), stiff)))

    moves = {
        "designed": (amp, dur, lambda A: _cubic_signals(A, dur, t)),
        "step": (None, 0.02, lambda A: _cubic_signals(A, 0.02, t)),
        "chirp": (None, None, lambda A: _chirp_signals(A, 0.5, 5.0, t)),
        "paper_move": (MOVE_M, 2.0, lambda A: _cubic_signals(A, 2.0, t)),
    }
    rows, curves = [], {}
    for name, (a0, d0, make) in moves.items():
        amp_i = a0 if a0 is not None else largest_amplitude(make)
        sig = make(amp_i)
        c = _criteria(move_information(sig, noise_std))
        se = np.sqrt(np.maximum(np.diag(np.asarray(c["cov"])), 0.0))
        rows.append(dict(move=name, amplitude_mm=1e3 * amp_i, duration_s=d0,
                         peak_pressure_stiff_kpa=float(_peak_force(sig, stiff)) / jb.CONTACT_AREA_M2 / 1e3,
                         peak_pressure_nominal_kpa=float(_peak_force(sig, nominal)) / jb.CONTACT_AREA_M2 / 1e3,
                         k_stderr_n_per_m=float(se[2]), c_stderr_ns_per_m=float(se[1]), m_stderr_kg=float(se[0]),
                         k_rel_stderr=float(se[2] / nominal[2]), c_rel_stderr=float(se[1] / nominal[1]),
                         m_rel_stderr=float(se[0] / nominal[0]), logdet_mck=float(c["logdet"])))
        curves[name] = np.asarray(sig[2]) * 1e3
    return dict(amplitude_m=amp, duration_s=dur, window_s=n_steps * dt, noise_std_n=noise_std,
                force_limit_n=f_max, pressure_limit_kpa=pressure_limit_kpa, margin=margin,
                design_patient=np.asarray(stiff).tolist(), iterations=iters, objective_history=history,
                moves=rows, curves_mm=curves, t=np.asarray(t))


def calibration_reference(amplitude_m, duration_s) -> jb.Reference:
    disp = np.zeros(18)
    disp[list(jb.X_INDICES)] = -abs(amplitude_m)
    return jb.make_reference(disp, duration_s)


# --- 1. identification on the population -----------------------------------------------------

def calibration_batch(base: jb.SimParams, scenario: jb.Scenario, torsos, reference, noise_std, seed0=0):
    """SimParams (n, ...) of the calibration runs: IDC, the calibration move, force noise,
    one noise seed per patient."""
    n = torsos.stiffness.shape[0]
    p = with_force_noise(base, noise_std)._replace(reference=reference)
    batch = broadcast(p, n)._replace(torso=torsos,
                                     seed=jnp.asarray(seed0 + np.arange(n), dtype=jnp.uint32))
    sc = scenario._replace(controller="idc", n_steps=CAL_STEPS, record_full=True)
    return batch, sc


_CACHE = {}


def _identify_fn(sc, methods, torso_known):
    key = ("identify", sc, methods)
    if key in _CACHE:
        return _CACHE[key]

    def one(args):
        p, rls_params, noise_std = args
        traj, m = jb.simulate(p, sc)
        rec = jb.calibration_record(traj, sc.dt)
        out = {"least_squares": jb.identify_least_squares(rec, noise_std=noise_std)}
        if "eq40" in methods:
            out["eq40"] = jb.identify_eq40(rec, p.brace, noise_std=noise_std)
        if "rls" in methods:
            out["rls"] = jb.identify_rls(rec, rls_params, noise_std=noise_std)
        if "output_error" in methods:
            known = p._replace(torso=torso_known)  # the identifier's model: the configured torso
            out["output_error"] = jb.identify_output_error(rec, known, sc._replace(remat=True),
                                                           out["least_squares"].theta,
                                                           noise_std=noise_std, max_iters=OE_ITERS)
        q, qd, qdd, _ = traj.full
        f_true = jax.vmap(lambda a, b, c: jb.torso_wrench(p.torso, a, b, c))(q, qd, qdd)[:, jnp.asarray(jb.X_INDICES)]
        return out, jnp.max(jnp.abs(f_true)) / jb.CONTACT_AREA_M2 / 1e3, m.status

    _CACHE[key] = jax.jit(jax.vmap(one))
    return _CACHE[key]


def identify_population(base, scenario, torsos, reference, noise_std, cfg, log, methods=METHODS,
                        prior=None, seed0=0):
    """Calibrate every patient (IDC, noisy force) and identify with each method.

    Returns {method: Identification of numpy arrays (n, ...)}, calibration peak pressure (n,)."""
    n = torsos.stiffness.shape[0]
    batch, sc = calibration_batch(base, scenario, torsos, reference, noise_std, seed0)
    prior = population_theta(base.torso, cfg) if prior is None else prior
    pc = cfg["patients"]
    # RLS prior: population spread of K (ref [13]), 20 % CV of M and C, in the RLS's
    # noise-normalised units (P = covariance / sigma^2)
    prior_var = jnp.stack([(pc["mass_cv"] * prior[:, 0])**2, (pc["damping_cv"] * prior[:, 1])**2,
                           jnp.full(3, pc["stiffness_std"]**2)], -1)
    rls_params = jb.RLSParams(jnp.asarray(1.0), prior, prior_var / noise_std**2,
                              jnp.full(3, 1e300))

    fn = _identify_fn(sc, tuple(methods), base.torso)
    batch = (batch, broadcast(rls_params, n), jnp.full(n, float(noise_std)))
    ids, peak, status = batched(fn, batch, log=log, what=f"calibrate + identify ({noise_std} N)")
    return ids, peak, status


def k_errors(ident, theta_true):
    """(n, 3) relative error of K^ per patient and ring."""
    return np.abs(np.asarray(ident.theta)[..., 2] - np.asarray(theta_true)[..., 2]) / np.asarray(theta_true)[..., 2]


def ident_summary(ids, theta_true, peak_cal):
    out = {}
    for name, ident in ids.items():
        err = k_errors(ident, theta_true).reshape(-1)
        th = np.asarray(theta_true)
        est = np.asarray(ident.theta)
        rel = np.abs(est - th) / th
        ok = np.isfinite(err)
        out[name] = dict(
            k_rel_err_median=float(np.median(err[ok])), k_rel_err_p95=float(np.percentile(err[ok], 95)),
            k_rel_err_max=float(np.max(err[ok])),
            c_rel_err_median=float(np.nanmedian(rel[..., 1])) if np.isfinite(rel[..., 1]).any() else None,
            m_rel_err_median=float(np.nanmedian(rel[..., 0])) if np.isfinite(rel[..., 0]).any() else None,
            k_stderr_median=float(np.median(np.asarray(ident.stderr)[..., 2])),
            k_z_p95=float(np.percentile(np.abs(est[..., 2] - th[..., 2]) / np.asarray(ident.stderr)[..., 2], 95)),
            condition_median=float(np.median(np.asarray(ident.condition))),
            identifiable_fraction={p: float(np.mean(np.asarray(ident.identifiable)[..., j]))
                                   for j, p in enumerate(jb.PARAMETER_NAMES)},
            corr_ck_median=float(np.median(np.asarray(ident.correlation)[..., 1, 2])),
            corr_mk_median=float(np.median(np.asarray(ident.correlation)[..., 0, 2])),
            n=int(ok.sum()),
        )
    out["calibration_peak_pressure_kpa"] = dict(
        max=float(np.max(peak_cal)), p95=float(np.percentile(peak_cal, 95)),
        fraction_under_limit=float(np.mean(peak_cal < PRESSURE_LIMIT_KPA)))
    return out


# --- 3./4. control on the population -----------------------------------------------------------

def feedforward_theta(ident, pop):
    """(n, 3, 3) feedforward from an Identification; what a method does not estimate (nan,
    e.g. Eq. 40's M and C) is the population mean."""
    th = np.asarray(ident.theta)
    return jnp.asarray(np.where(np.isfinite(th), th, np.broadcast_to(np.asarray(pop), th.shape)))


def controllers(base: jb.SimParams, gain_sets, tuned, cfg, ids, theta_true, noise_std, which=None):
    """name -> (kind, ControllerParams with a leading patient axis (n, ...)); ids: method ->
    Identification (n, ...) of the same patients; which: names to build (None = all)."""
    n = theta_true.shape[0]
    c0 = base.controller
    pop = population_theta(base.torso, cfg)
    pc = cfg["patients"]
    prior_var = jnp.stack([(pc["mass_cv"] * pop[:, 0])**2, (pc["damping_cv"] * pop[:, 1])**2,
                           jnp.full(3, pc["stiffness_std"]**2)], -1)
    adaptive_rls = jb.RLSParams(jnp.asarray(1.0), pop, prior_var / max(noise_std, 0.1)**2, jnp.full(3, 1e300))
    with_ff = lambda th: broadcast(c0, n)._replace(feedforward=jnp.asarray(th))
    out = {
        # PIC is pic_feedforward with F_ref = 0, bit for bit (tests/test_patient_control.py): one compile
        "pic": ("pic_feedforward", with_ff(jnp.zeros((n, 3, 3)))),
        "npic_set1": ("npic", broadcast(jb.with_npic_gains(c0, gain_sets["set1"]), n)),
        "ff_population": ("pic_feedforward", with_ff(broadcast(pop, n))),
        "ff_identified": ("pic_feedforward", with_ff(feedforward_theta(ids["least_squares"], pop))),
        "ff_eq40": ("pic_feedforward", with_ff(feedforward_theta(ids["eq40"], pop))) if "eq40" in ids else None,
        "adaptive": ("pic_adaptive", broadcast(c0._replace(feedforward_rls=adaptive_rls), n)),
        "ff_true": ("pic_feedforward", with_ff(theta_true)),
    }
    if tuned is not None:
        g = {k: jnp.asarray(v, dtype=jnp.float64) for k, v in tuned.items()}
        out["npic_tuned"] = ("npic", broadcast(c0._replace(k1=g["k1"], k2=g["k2"], k3=g["k3"]), n))
    return {k: v for k, v in out.items() if v is not None and (which is None or k in which)}


SETTLE_STEPS = 100  # the final error is the mean of x_d - x over the last 0.1 s (see REPORT.md)


def control_population(base, scenario, torsos, ctrl_params, kind, noise_std, log, name, seed0=10_000,
                       n_steps=CONTROL_STEPS):
    """Per patient: final position error (mean of x_d - x over the last SETTLE_STEPS, and the
    last sample), peak pad pressure of the true x force (torso wrench of the plant's motion)
    and of the measured one, Table 5 metrics."""
    n = torsos.stiffness.shape[0]
    p = with_force_noise(base, noise_std)
    batch = broadcast(p, n)._replace(torso=torsos, controller=ctrl_params,
                                     seed=jnp.asarray(seed0 + np.arange(n), dtype=jnp.uint32))
    sc = scenario._replace(controller=kind, n_steps=n_steps, record_full=True)
    return batched(_control_fn(sc), batch, log=log, what=f"control {name} ({noise_std} N)")


def _control_fn(sc):
    key = ("control", sc)
    if key in _CACHE:
        return _CACHE[key]
    idx = jnp.asarray(jb.X_INDICES)

    def one(pp):
        traj, m = jb.simulate(pp, sc)
        q, qd, qdd, _ = traj.full
        f_true = jax.vmap(lambda a, b, c: jb.torso_wrench(pp.torso, a, b, c))(q, qd, qdd)[:, idx]
        err = traj.x_desired - traj.x
        settled = jnp.abs(jnp.mean(err[-SETTLE_STEPS:], axis=0))
        return dict(final_error_mm=1e3 * settled, final_error_pct=100 * settled / MOVE_M,
                    last_error_pct=m.position_final_error_pct,
                    peak_pressure_kpa=jnp.max(jnp.abs(f_true), axis=0) / jb.CONTACT_AREA_M2 / 1e3,
                    peak_measured_pressure_kpa=m.peak_pressure_kpa,
                    position_mpe=m.position_mpe, stiffness_final=m.stiffness_final,
                    stiffness_mpe=m.stiffness_mpe, status=m.status)
    _CACHE[key] = jb.vmap_varying(one)  # values only: batch-minor, shared leaves passed once
    return _CACHE[key]


def meeting(res):
    """(n,) bool: every ring's final error < 4 % of the move and peak pressure < the limit, not diverged."""
    return ((np.max(res["final_error_pct"], axis=-1) < 100 * POSITION_TOL)
            & (np.max(res["peak_pressure_kpa"], axis=-1) < PRESSURE_LIMIT_KPA)
            & (res["status"] != jb.STATUS_DIVERGED))


def control_summary(res):
    ok = meeting(res)
    fe = np.max(res["final_error_mm"], axis=-1)
    pp = np.max(res["peak_pressure_kpa"], axis=-1)
    last_ok = ((np.max(res["last_error_pct"], axis=-1) < 100 * POSITION_TOL)
               & (np.max(res["peak_pressure_kpa"], axis=-1) < PRESSURE_LIMIT_KPA))
    return dict(fraction_meeting=float(np.mean(ok)),
                fraction_meeting_last_sample=float(np.mean(last_ok)),
                peak_measured_pressure_kpa_median=float(np.median(np.max(res["peak_measured_pressure_kpa"], -1))),
                fraction_position_ok=float(np.mean(np.max(res["final_error_pct"], -1) < 100 * POSITION_TOL)),
                fraction_pressure_ok=float(np.mean(pp < PRESSURE_LIMIT_KPA)),
                final_error_mm_median=float(np.median(fe)), final_error_mm_p95=float(np.percentile(fe, 95)),
                peak_pressure_kpa_median=float(np.median(pp)), peak_pressure_kpa_p95=float(np.percentile(pp, 95)),
                peak_pressure_kpa_max=float(np.max(pp)),
                position_mpe_mean=float(np.mean(res["position_mpe"])),
                stiffness_mpe_mean=float(np.mean(res["stiffness_mpe"])),
                diverged=int(np.sum(res["status"] == jb.STATUS_DIVERGED)), n=int(ok.size))


def _tune_stage(base, scenario, torsos, ref, cfg, n_tune, summary, out, log):
    """Identify (least squares, the same calibration seeds as the identification stage) and
    tune the first n_tune patients, then control them with the tuned and the untuned
    identified feedforward; adds control.ff_tuned to summary and its histograms."""
    tor_t = jax.tree.map(lambda a: a[:n_tune], torsos)
    ids_t, _, _ = identify_population(base, scenario, tor_t, ref, FORCE_NOISE_N, cfg, log, methods=("least_squares",))
    ls = ids_t["least_squares"]
    tuned, tune_info = tune_population(base, scenario, ls, cfg, FORCE_NOISE_N, log)
    res_t = control_population(base, scenario, tor_t, tuned, "pic_feedforward", FORCE_NOISE_N, log, "ff_tuned")
    untuned = broadcast(base.controller, n_tune)._replace(
        feedforward=feedforward_theta(ls, population_theta(base.torso, cfg)))
    res_u = control_population(base, scenario, tor_t, untuned, "pic_feedforward", FORCE_NOISE_N, log,
                               "ff_identified (same patients)")
    summary.setdefault("control", {})["ff_tuned"] = dict(control_summary(res_t), tuning=tune_info,
                                                         untuned_same_patients=control_summary(res_u))
    hist = {}
    if (out / "control_histograms.npz").exists():
        with np.load(out / "control_histograms.npz") as z:
            hist = {k: z[k] for k in z.files}
    hist["ff_tuned_final_error_mm"] = np.max(res_t["final_error_mm"], -1)
    hist["ff_tuned_peak_pressure_kpa"] = np.max(res_t["peak_pressure_kpa"], -1)
    save_npz(out / "control_histograms.npz", **hist)
    write_json(out / "summary.json", summary)
    log(f"  ff_tuned: fraction meeting {summary['control']['ff_tuned']['fraction_meeting']:.3f} "
        f"(untuned, same patients: {summary['control']['ff_tuned']['untuned_same_patients']['fraction_meeting']:.3f})")


def tune_population(base, scenario, ident, cfg, noise_std, log, iters=TUNE_ITERS, seed0=TUNE_SEED0):
    """Per patient: `jb.tune_feedforward` of PIC + feedforward on the identified torso
    (ident: least-squares Identification (n, ...); never the true parameters), the sensors'
    force noise with seeds of its own. Returns (ControllerParams (n, ...), a summary dict)."""
    th = feedforward_theta(ident, population_theta(base.torso, cfg))
    n = th.shape[0]
    p = with_force_noise(base, noise_std)._replace(controller=base.controller._replace(feedforward=th[0]))
    batch = broadcast(p, n)._replace(seed=jnp.asarray(seed0 + np.arange(n), dtype=jnp.uint32))
    sc = scenario._replace(controller="pic_feedforward", n_steps=CONTROL_STEPS, remat=True)
    targets = jb.TuningTargets(jnp.asarray(POSITION_TOL * MOVE_M), jnp.asarray(PRESSURE_LIMIT_KPA))
    hold_from = int(round(float(base.reference.move_duration) / scenario.dt))
    key = ("tune", sc, iters, hold_from)
    if key not in _CACHE:
        _CACHE[key] = jax.jit(jax.vmap(lambda pp, t: jb.tune_feedforward(
            pp, sc, t, targets, SETTLE_STEPS, hold_from, iters=iters, learning_rate=TUNE_LR)))
    fn = _CACHE[key]
    t0 = time.perf_counter()
    res = batched(lambda a: fn(*a), (batch, th), chunk=TUNE_CHUNK, log=log, what="tune feedforward")
    seconds = time.perf_counter() - t0
    ctrl = jax.tree.map(jnp.asarray, res.controller)
    factors = np.exp(np.asarray(res.u))  # (n, 3, 6)
    names = ("desired_mass", "desired_damping", "desired_stiffness", "ff_mass", "ff_damping", "ff_stiffness")
    info = dict(iterations=iters, learning_rate=TUNE_LR, n_patients=n, seconds=seconds, seconds_per_patient=seconds / n,
                loss_initial_median=float(np.median(res.loss_initial)), loss_final_median=float(np.median(res.loss_final)),
                loss_reduction_median=float(np.median(1 - np.asarray(res.loss_final) / np.asarray(res.loss_initial))),
                fraction_loss_lowered=float(np.mean(np.asarray(res.loss_final) < np.asarray(res.loss_initial))),
                factor_median={k: float(np.median(factors[..., j])) for j, k in enumerate(names)},
                factor_p5={k: float(np.percentile(factors[..., j], 5)) for j, k in enumerate(names)},
                factor_p95={k: float(np.percentile(factors[..., j], 95)) for j, k in enumerate(names)})
    log(f"  tuning: loss median {info['loss_initial_median']:.3g} -> {info['loss_final_median']:.3g}")
    return ctrl, info


# --- the jobs ------------------------------------------------------------------------------------

CONTROLLER_ORDER = ("pic", "npic_set1", "npic_tuned", "ff_population", "ff_eq40", "ff_identified",
                    "adaptive", "ff_true")  # ff_tuned: its own stage after the output-error one
VARIANT_CONTROLLERS = ("ff_population", "ff_identified", "adaptive", "ff_true")


def save_npz(path, **arrays):
    """An .npz written atomically (through files.py)."""
    import io

    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    write_bytes_atomic(path, buf.getvalue())


def _impedance_config(config_dir):
    """The configured desired impedance (per ring lists) and control period, for the report."""
    setup = jb.load_setup(config_dir)
    c = setup.params.controller
    return dict(desired_impedance=dict(mass_kg=np.asarray(c.desired_mass).tolist(),
                                       damping_ns_per_m=np.asarray(c.desired_damping).tolist(),
                                       stiffness_n_per_m=np.asarray(c.desired_stiffness).tolist()),
                dt_s=float(setup.scenario.dt))


def _tuned_gains(out_root: Path):
    path = Path(out_root) / "tuning" / "summary.json"
    if not path.exists():
        return None
    return json.loads(path.read_text()).get("tune", {}).get("gradient", {}).get("gains")


def _ident_json(ids, theta_true, peak):
    return ident_summary(ids, theta_true, peak)


def run_patient(job, out_root="results", config_dir=None, quick=False, seed=None, log=print,
                n_patients=None, n_output_error=None, resume=False):
    """Run `job` (identify | design | control | mc | fe | tune | report | all); writes OUT/patient/.

    tune: only the per-patient tuning stage (ff_tuned) on an existing summary.json.

    resume: keep the identification and 2 N control results of summary.json (same number of
    patients) and run only the stages after them."""
    out = Path(out_root) / "patient"
    out.mkdir(parents=True, exist_ok=True)
    summary_path = out / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}

    def save():
        write_json(summary_path, summary)

    if job == "report":
        if not summary_path.exists():
            raise JobError(f"needs {summary_path}: run `jaxbrace patient all` first")
        if (out / "fe.json").exists():
            summary["fe"] = json.loads((out / "fe.json").read_text())
            save()
        summary["config"].update(_impedance_config(config_dir))
        save()
        from .patient_report import write_report

        write_report(out, summary, log=log)
        return summary
    fe_path = out / "fe.json"  # its own file: the FE job runs apart from the population jobs
    if job == "fe":
        fe = run_fe(config_dir, quick=quick, log=log, out_root=out_root)
        write_json(fe_path, fe)
        return fe

    setup = jb.load_setup(config_dir)
    cfg = _tuning_cfg(config_dir)
    if seed is not None:
        cfg["patients"]["seed"] = int(seed)
    n = n_patients or (20 if quick else int(cfg["monte_carlo"]["n_patients"]))
    n_oe = min(n, n_output_error or n)
    n_tune = min(n, 4) if quick else n
    n_base = min(n, 10 if quick else 200)  # PIC / NPIC: their 44 % shortfall is known (results/tuning)
    n_var = min(n, 10 if quick else 200)
    base, scenario = setup.params, setup.scenario
    t_start = time.perf_counter()
    summary.setdefault("config", {}).update(
        n_patients=n, n_patients_output_error=n_oe, n_patients_baselines=n_base, n_patients_variants=n_var, pressure_limit_kpa=PRESSURE_LIMIT_KPA,
        contact_area_m2=jb.CONTACT_AREA_M2, position_tol_mm=POSITION_TOL * MOVE_M * 1e3,
        force_noise_n=FORCE_NOISE_N, noise_levels=list(NOISE_LEVELS), wrong_mass_factor=WRONG_MASS_FACTOR,
        calibration_steps=CAL_STEPS, control_steps=CONTROL_STEPS, settle_steps=SETTLE_STEPS,
        output_error_iterations=OE_ITERS, output_error_method="gauss_newton", n_patients_tuned=n_tune,
        tune_iterations=TUNE_ITERS, tune_learning_rate=TUNE_LR, **_impedance_config(config_dir), patients=cfg["patients"], quick=quick)

    # design
    design = design_calibration(cfg, base.torso, dt=scenario.dt)
    summary["design"] = {k: v for k, v in design.items() if k not in ("curves_mm", "t", "objective_history")}
    save_npz(out / "design_curves.npz", t=design["t"], objective=np.asarray(design["objective_history"]),
                        **{f"x_{k}": v for k, v in design["curves_mm"].items()})
    write_csv(out / "design_moves.csv", design["moves"])
    save()
    log(f"design: A = {1e3 * design['amplitude_m']:.2f} mm, T = {design['duration_s']:.3f} s")
    if job == "design":
        return summary
    ref = calibration_reference(design["amplitude_m"], design["duration_s"])

    from tuning.monte_carlo import sample_torsos

    torsos = sample_torsos(base.torso, n, cfg)
    theta_true = true_theta(torsos)
    if job == "tune":
        if "control" not in summary:
            raise JobError(f"needs {summary_path} with the control results: run `jaxbrace patient all` first")
        summary["config"]["n_patients_tuned"] = n_tune
        _tune_stage(base, scenario, torsos, ref, cfg, n_tune, summary, out, log)
        from .patient_report import write_report

        write_report(out, summary, log=log)
        return summary
    done = (resume and summary.get("config", {}).get("n_patients") == n and "control" in summary
            and "ff_true" in summary["control"] and (out / "identification_errors.npz").exists())
    if done:
        log("resume: identification and control at 2 N from summary.json")
        with np.load(out / "identification_errors.npz") as z:
            errs = {k: z[k] for k in z.files if k != "output_error"}
        control = summary["control"]
    else:
        ids, peak, _ = identify_population(base, scenario, torsos, ref, FORCE_NOISE_N, cfg, log,
                                           methods=("least_squares", "eq40", "rls"))
        ident = ident_summary(ids, theta_true, peak)
        summary["identification"] = ident
        errs = {m: k_errors(ids[m], theta_true) for m in ("least_squares", "eq40", "rls")}
        save_npz(out / "identification_errors.npz", **errs)
        save()
        log("identification: " + ", ".join(f"{m} median {v['k_rel_err_median']:.2e}" for m, v in ident.items()
                                            if m in METHODS))
        if job == "identify":
            return summary

        # control at 2 N
        tuned = _tuned_gains(out_root)
        cs = controllers(base, setup.controller.gain_sets, tuned, cfg, ids, theta_true, FORCE_NOISE_N)
        control, hist = {}, {}
        for name in CONTROLLER_ORDER:
            if name not in cs:
                continue
            kind, c = cs[name]
            m = n_base if name in ("pic", "npic_set1", "npic_tuned") else n
            cut = lambda tree: jax.tree.map(lambda a: a[:m], tree)
            res = control_population(base, scenario, cut(torsos), cut(c), kind, FORCE_NOISE_N, log, name)
            control[name] = control_summary(res)
            hist[f"{name}_final_error_mm"] = np.max(res["final_error_mm"], -1)
            hist[f"{name}_peak_pressure_kpa"] = np.max(res["peak_pressure_kpa"], -1)
            summary["control"] = control
            save()
        summary["control_notes"] = dict(npic_tuned="tuned K1-K3 of results/tuning/summary.json" if tuned else
                                        "results/tuning/summary.json not found: not run")
        save_npz(out / "control_histograms.npz", **hist)
        save()
        if job == "control":
            return summary

    # noise levels and a wrong torso mass
    variants = {}
    tv = jax.tree.map(lambda a: a[:n_var], torsos)
    cases = [(f"noise_{s}N", s, tv, true_theta(tv)) for s in NOISE_LEVELS if s != FORCE_NOISE_N]
    heavy = tv._replace(mass=tv.mass.at[:, :, 0].multiply(WRONG_MASS_FACTOR))
    cases.append((f"torso_mass_x{WRONG_MASS_FACTOR:g}", FORCE_NOISE_N, heavy, true_theta(heavy)))
    for label, s, tor, th in cases:
        ids_v, peak_v, _ = identify_population(base, scenario, tor, ref, s, cfg, log, methods=("least_squares",))
        csv_ = controllers(base, setup.controller.gain_sets, None, cfg, ids_v, th, s, which=VARIANT_CONTROLLERS)
        entry = dict(noise_std_n=s, n_patients=int(tor.stiffness.shape[0]), least_squares=ident_summary(ids_v, th, peak_v)["least_squares"],
                     calibration_peak_pressure_kpa=ident_summary(ids_v, th, peak_v)["calibration_peak_pressure_kpa"],
                     control={})
        for name in VARIANT_CONTROLLERS:
            kind, c = csv_[name]
            entry["control"][name] = control_summary(control_population(base, scenario, tor, c, kind, s, log, name))
        variants[label] = entry
        summary["variants"] = variants
        save()
    summary["variants"]["noise_2.0N"] = dict(noise_std_n=FORCE_NOISE_N, n_patients=n,
                                             least_squares=summary["identification"]["least_squares"],
                                             control={k: control[k] for k in VARIANT_CONTROLLERS})
    save()

    # output error (the costliest identification: OE_ITERS forward-mode Jacobians of the
    # calibration rollout per patient)
    sub = jax.tree.map(lambda a: a[:n_oe], torsos)
    t_oe = time.perf_counter()
    ids_oe, peak_oe, _ = identify_population(base, scenario, sub, ref, FORCE_NOISE_N, cfg, log,
                                             methods=("least_squares", "output_error"))
    t_oe = time.perf_counter() - t_oe
    oe = ident_summary({"output_error": ids_oe["output_error"]}, theta_true[:n_oe], peak_oe)["output_error"]
    oe["least_squares_same_patients_k_rel_err_median"] = float(
        np.median(k_errors(ids_oe["least_squares"], theta_true[:n_oe])))
    oe["least_squares_same_patients_k_rel_err_p95"] = float(
        np.percentile(k_errors(ids_oe["least_squares"], theta_true[:n_oe]), 95))
    oe.update(method="gauss_newton", iterations=OE_ITERS, seconds=t_oe, seconds_per_patient=t_oe / n_oe)
    summary["identification"]["output_error"] = oe
    errs["output_error"] = k_errors(ids_oe["output_error"], theta_true[:n_oe])
    save_npz(out / "identification_errors.npz", **errs)
    save()

    _tune_stage(base, scenario, torsos, ref, cfg, n_tune, summary, out, log)
    if fe_path.exists():
        summary["fe"] = json.loads(fe_path.read_text())
    elif "fe" not in summary:
        summary["fe"] = dict(status="not run", reason="run `jaxbrace patient fe` (a separate job: FE closed "
                             "loops take minutes)")
    summary["runtime_s"] = time.perf_counter() - t_start
    save()
    if job in ("mc", "all"):
        from .patient_report import write_report

        write_report(out, summary, log=log)
    return summary


# --- 5. the FE torso -------------------------------------------------------------------------------

FE_DT = 2e-3  # as `jaxbrace closed-loop`
FE_CAL_STEPS = 400  # 0.8 s calibration: the designed move and 0.5 s of hold (quasi-static K)
FE_MOVE_S, FE_HOLD_S = 1.0, 1.0  # the closed-loop job's FE move


def run_fe(config_dir=None, quick=False, log=print, out_root="results"):
    """Identify the FE torso (all rings moving, the designed calibration, noise-free pad
    forces as the measurement) with least squares, Eq. (40), torso RLS; then PIC and PIC
    with the identified feedforward around it. Compared with the open-loop FE stiffness of
    results/mujoco/fe_table3_stiffness.csv (all rings moving)."""
    from jaxbrace import twin
    from jaxbrace.twin import fe_torso

    setup = jb.load_setup(config_dir)
    base = setup.params
    cfg = _tuning_cfg(config_dir)
    brace = twin.massless_limbs(base.brace)
    shape = fe_torso.TorsoShape(n_cross=2, n_height=4) if quick else fe_torso.TorsoShape()
    design = design_calibration(cfg, base.torso, dt=1e-3, n_steps=CAL_STEPS)  # the analytic design
    ref = calibration_reference(design["amplitude_m"], design["duration_s"])
    t0 = time.perf_counter()
    params = base._replace(brace=brace, reference=ref)
    sc = jb.Scenario(controller="idc", n_steps=FE_CAL_STEPS, dt=FE_DT)
    plant = jb.FEPlant(brace, FE_DT, shape=shape)
    run = jb.run_closed_loop(plant, jb.make_controller(params, sc), FE_CAL_STEPS, params.sensors,
                             sc.sensors, params.seed)
    rec = jb.calibration_record(run.trajectory, FE_DT)
    log(f"  FE calibration: {FE_CAL_STEPS} steps in {time.perf_counter() - t0:.0f} s")
    pop = population_theta(base.torso, cfg)
    rls_params = jb.RLSParams(jnp.asarray(1.0), pop, jnp.tile(jnp.array([1e4, 1e6, 1e8]), (3, 1)),
                              jnp.full(3, 1e300))
    ids = {"least_squares": jb.identify_least_squares(rec, offset=True),
           "eq40": jb.identify_eq40(rec, brace), "rls": jb.identify_rls(rec, rls_params)}
    ident = {m: dict(theta=np.asarray(v.theta).tolist(), stderr=np.asarray(v.stderr).tolist(),
                     residual_std_n=np.asarray(v.noise_std).tolist(), offset_n=np.asarray(v.offset).tolist(),
                     k_n_per_m=np.asarray(v.theta)[:, 2].tolist()) for m, v in ids.items()}
    open_loop = None
    table = Path(out_root) / "mujoco" / "fe_table3_stiffness.csv"
    if table.exists():
        import csv

        with open(table) as fh:
            rows = list(csv.DictReader(fh))
        open_loop = dict(all_rings_k=[float(r["all_rings_k"]) for r in rows],
                         one_ring_k=[float(r["one_ring_k"]) for r in rows])
    # control: PIC and PIC + identified feedforward (least squares; M, C kept if positive)
    disp = np.zeros(18)
    disp[list(jb.X_INDICES)] = -MOVE_M
    n = int(round((FE_MOVE_S + FE_HOLD_S) / FE_DT))
    window = int(round(0.1 / FE_DT))
    th = np.asarray(ids["least_squares"].theta).copy()
    th[:, :2] = np.maximum(th[:, :2], 0.0)
    control = {}
    for name, kind, ff in (("pic", "pic", None), ("ff_identified", "pic_feedforward", jnp.asarray(th))):
        c = base.controller if ff is None else base.controller._replace(feedforward=ff)
        p = base._replace(brace=brace, controller=c, reference=jb.make_reference(disp, FE_MOVE_S))
        scc = jb.Scenario(controller=kind, n_steps=n, dt=FE_DT)
        t1 = time.perf_counter()
        r = jb.run_closed_loop(jb.FEPlant(brace, FE_DT, shape=shape), jb.make_controller(p, scc), n,
                               p.sensors, scc.sensors, p.seed)
        tr = r.trajectory
        err = np.asarray(tr.x_desired)[-window:] - np.asarray(tr.x)[-window:]
        normal = np.asarray(r.extras["pad_normal_force"]) if "pad_normal_force" in r.extras else None
        entry = dict(final_error_mm=(1e3 * np.abs(err.mean(0))).tolist(),
                     final_error_pct=(100 * np.abs(err.mean(0)) / MOVE_M).tolist(),
                     peak_ring_force_pressure_kpa=(np.max(np.abs(np.asarray(tr.force)), 0)
                                                   / jb.CONTACT_AREA_M2 / 1e3).tolist(),
                     status=jb.STATUS_NAMES[int(np.asarray(tr.status)[-1])],
                     seconds=time.perf_counter() - t1)
        if normal is not None:
            entry["peak_pad_pressure_kpa"] = float(np.maximum(normal, 0).max() / fe_torso.PAD_AREA / 1e3)
        control[name] = entry
        log(f"  FE {name}: final error {entry['final_error_mm']} mm in {entry['seconds']:.0f} s")
    return dict(status="done", mesh="coarse (quick)" if quick else "the twin's default", dt_s=FE_DT,
                calibration=dict(steps=FE_CAL_STEPS, amplitude_m=float(design["amplitude_m"]),
                                 duration_s=float(design["duration_s"])),
                identification=ident, open_loop_fe_stiffness=open_loop, control=control,
                move_s=FE_MOVE_S, hold_s=FE_HOLD_S)
