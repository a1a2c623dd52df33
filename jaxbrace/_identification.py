"""Identification of a patient's torso in x, per ring [M, C, K], from a calibration record.

A calibration record (`CalibrationRecord`) is what the controller side has: the measured
pose and rate of every ring, the measured interaction wrench (x component), and the
actuator forces it commanded, each period. Four estimators work on the same record:

* `identify_least_squares`: equation error, F = M a + C v + K (x - rest) (+ offset), with
  v the measured rate and a its backward difference (the mean acceleration of the
  previous period, as the sampled force sensor sees it; `jaxbrace._plants`), optionally
  low-passed (the same first-order filter on every column and on F keeps the regression
  exact). Uncertainty from the Fisher information A^T A / sigma^2.
* `identify_eq40`: the paper's route (Section 4.2): F_e = J^T tau - M qdd - C qd - G
  (Eq. 40) from the commanded forces and the motion, then a straight line F_x = k x + b
  (stiffness only; the damping and inertial force the line ignores bias k).
* `identify_output_error`: simulate the calibration closed loop (`jb.simulate`, ideal
  sensors) with candidate torso parameters and fit the simulated x force to the measured
  one through the differentiable rollout: Levenberg-Marquardt on the forward-mode Jacobian
  of the simulated force (9 tangents; default), or L-BFGS (optax) through the reverse-mode
  rollout; Gauss-Newton information from the same Jacobian.
* `torso_rls_init` / `torso_rls_update` (`identify_rls` over a record): the RLS of
  `jaxbrace._rls` on the torso-side regressor [a, v, x - rest] (not the controller's
  error), the online estimator an adaptive feedforward needs.

Every estimator returns an `Identification` (per ring: estimate, standard error,
correlation, condition number of the scaled information, which parameters the record
cannot identify). All functions are pure JAX (vmappable over patients); the small
solves go through `jaxbrace._linalg` (no batched LAPACK call, see there).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._control import X_INDICES
from ._eom import dynamics_terms
from ._linalg import solve_spd
from ._rls import RLSParams, RLSState, rls_init, rls_update
from ._sensors import Signals, ideal_sensors
from ._types import Brace

PARAMETER_NAMES = ("mass", "damping", "stiffness")  # columns of theta: M (kg), C (N s/m), K (N/m)
IDENTIFIABLE_REL_STDERR = 0.1  # a parameter is called identifiable when stderr / |estimate| < this


class CalibrationRecord(NamedTuple):
    """Measured signals of a calibration move, n periods (leading axis), as the controller has them."""

    q: jnp.ndarray  # (n, 18) measured pose (m, rad)
    qd: jnp.ndarray  # (n, 18) measured rate
    force: jnp.ndarray  # (n, 3) measured x force per ring (N), brace on torso
    tau: jnp.ndarray  # (n, 18) commanded actuator forces (N), held over each period
    dt: jnp.ndarray  # () control period (s)


class Identification(NamedTuple):
    """Estimates per ring (rows B, C, D); columns [M, C, K] (see PARAMETER_NAMES)."""

    theta: jnp.ndarray  # (3, 3) estimate; nan where the method does not estimate it
    stderr: jnp.ndarray  # (3, 3) standard error (Gauss-Newton / Fisher); inf where not estimated
    correlation: jnp.ndarray  # (3, 3, 3) correlation of the estimates per ring
    condition: jnp.ndarray  # (3,) condition number of the column-scaled information matrix
    noise_std: jnp.ndarray  # (3,) force noise std used for the information (N)
    offset: jnp.ndarray  # (3,) fitted force offset (N) = -K * rest pose; 0 where not fitted
    identifiable: jnp.ndarray  # (3, 3) bool: stderr / |theta| < IDENTIFIABLE_REL_STDERR


def calibration_record(traj, dt) -> CalibrationRecord:
    """The record of a `jb.simulate` (scenario.record_full) or `jb.run_closed_loop` run.

    The pose and rate are the plant's, i.e. the measurement with exact encoders (the
    sensors' default `exact_state`); the force is the measured one (`traj.force`).
    """
    q, qd, _, tau = traj.full
    return CalibrationRecord(jnp.asarray(q), jnp.asarray(qd), jnp.asarray(traj.force),
                             jnp.asarray(tau), jnp.asarray(dt, dtype=jnp.float64))


def _lowpass(u, alpha):
    """First-order low-pass along axis 0, y_k = y_{k-1} + alpha (u_k - y_{k-1}), y_0 = u_0."""
    def body(y, uk):
        y = y + alpha * (uk - y)
        return y, y
    return jax.lax.scan(body, u[0], u)[1]


def regressor(record: CalibrationRecord, rest=0.0, lowpass_alpha=1.0, offset=False):
    """(A, F): A (n-1, 3, p) rows [a, v, x - rest(, 1)] per ring, F (n-1, 3).

    a_k = (v_k - v_{k-1}) / dt is the backward difference of the measured rate; the first
    period (no previous rate) is dropped. lowpass_alpha < 1 filters every column and F
    alike (`jb.lowpass_alpha`), which keeps F = A theta exact.
    """
    idx = jnp.asarray(X_INDICES)
    x, v = record.q[:, idx], record.qd[:, idx]
    a = (v[1:] - v[:-1]) / record.dt
    cols = [a, v[1:], x[1:] - rest]
    if offset:
        cols.append(jnp.ones_like(a))
    mat = jnp.stack(cols, axis=-1)
    force = record.force[1:]
    if not (isinstance(lowpass_alpha, float) and lowpass_alpha == 1.0):
        mat, force = _lowpass(mat, lowpass_alpha), _lowpass(force, lowpass_alpha)
    return mat, force


def _information_summary(info, theta, sigma):
    """stderr, correlation, condition number from an information matrix (p, p) per ring (3, p, p)."""
    p = info.shape[-1]
    eye = jnp.eye(p)
    scale = jnp.sqrt(jnp.maximum(jnp.diagonal(info, axis1=-2, axis2=-1), 1e-300))  # (3, p)
    scaled = info / (scale[:, :, None] * scale[:, None, :])
    scaled_inv = jax.vmap(lambda m: solve_spd(m, eye))(scaled)
    cov = scaled_inv / (scale[:, :, None] * scale[:, None, :])
    var = jnp.diagonal(cov, axis1=-2, axis2=-1)
    stderr = jnp.sqrt(jnp.maximum(var, 0.0))
    corr = cov / (stderr[:, :, None] * stderr[:, None, :])
    # Frobenius-norm condition number of the unit-diagonal information (>= the 2-norm one)
    fro = lambda m: jnp.sqrt(jnp.sum(m**2, axis=(-2, -1)))
    condition = fro(scaled) * fro(scaled_inv)
    del sigma
    return stderr, corr, condition


def _identification(theta3, stderr3, corr3, condition, sigma, offset):
    identifiable = stderr3 < IDENTIFIABLE_REL_STDERR * jnp.abs(theta3)
    return Identification(theta3, stderr3, corr3, condition, sigma, offset, identifiable)


def identify_least_squares(record: CalibrationRecord, noise_std=None, rest=0.0, lowpass_alpha=1.0,
                           offset=False) -> Identification:
    """Equation-error least squares of F on [a, v, x - rest(, 1)] per ring (see `regressor`).

    rest: the torso's rest pose in x (m; the home pose by default); offset=True also fits a
    force offset (= -K * unknown rest), which a move without a rest stretch before it
    cannot separate well from K (their correlation is in the result).
    noise_std: the force noise std (N), scalar or (3,); None = the residual's std. The
    information is A^T A / sigma^2 (white force noise; exact pose and rate).
    """
    mat, force = regressor(record, rest, lowpass_alpha, offset)
    n, _, p = mat.shape
    gram = jnp.einsum("nri,nrj->rij", mat, mat)  # (3, p, p)
    rhs = jnp.einsum("nri,nr->ri", mat, force)
    scale = jnp.sqrt(jnp.maximum(jnp.diagonal(gram, axis1=-2, axis2=-1), 1e-300))
    scaled = gram / (scale[:, :, None] * scale[:, None, :])
    theta = jax.vmap(solve_spd)(scaled, rhs / scale) / scale  # (3, p)
    resid = force - jnp.einsum("nri,ri->nr", mat, theta)
    sigma_res = jnp.sqrt(jnp.sum(resid**2, axis=0) / jnp.maximum(n - p, 1))
    sigma = sigma_res if noise_std is None else jnp.broadcast_to(jnp.asarray(noise_std, jnp.float64), (3,))
    info = gram / jnp.maximum(sigma, 1e-300)[:, None, None] ** 2
    stderr, corr, condition = _information_summary(info, theta, sigma)
    off = theta[:, 3] if offset else jnp.zeros(3)
    return _identification(theta[:, :3], stderr[:, :3], corr[:, :3, :3], condition, sigma, off)


def eq40_wrench(brace: Brace, record: CalibrationRecord):
    """(n-1, 18) interaction wrench of Eq. (40), F_e = J^T tau - M qdd - C qd - G, per period
    with qdd the forward difference of the measured rate (the period's mean acceleration)."""
    qdd = (record.qd[1:] - record.qd[:-1]) / record.dt

    def one(q, qd, qdd_k, tau):
        terms = dynamics_terms(brace, q, qd)
        return terms.jacobian.T @ tau - terms.mass @ qdd_k - terms.bias
    return jax.vmap(one)(record.q[:-1], record.qd[:-1], qdd, record.tau[:-1])


def identify_eq40(record: CalibrationRecord, brace: Brace, noise_std=None) -> Identification:
    """The paper's route: Eq. (40) wrench from the commanded forces (on the controller's model
    of the brace, `brace`), then F_x = K x + b per ring. M and C are not estimated (nan)."""
    idx = jnp.asarray(X_INDICES)
    fx = eq40_wrench(brace, record)[:, idx]
    x = record.q[:-1, idx]
    mat = jnp.stack([x, jnp.ones_like(x)], axis=-1)  # (n, 3, 2)
    n = mat.shape[0]
    gram = jnp.einsum("nri,nrj->rij", mat, mat)
    rhs = jnp.einsum("nri,nr->ri", mat, fx)
    scale = jnp.sqrt(jnp.maximum(jnp.diagonal(gram, axis1=-2, axis2=-1), 1e-300))
    scaled = gram / (scale[:, :, None] * scale[:, None, :])
    coef = jax.vmap(solve_spd)(scaled, rhs / scale) / scale
    resid = fx - jnp.einsum("nri,ri->nr", mat, coef)
    sigma_res = jnp.sqrt(jnp.sum(resid**2, axis=0) / jnp.maximum(n - 2, 1))
    sigma = sigma_res if noise_std is None else jnp.broadcast_to(jnp.asarray(noise_std, jnp.float64), (3,))
    info = gram / jnp.maximum(sigma, 1e-300)[:, None, None] ** 2
    stderr2, _, condition = _information_summary(info, coef, sigma)
    nan = jnp.full(3, jnp.nan)
    theta = jnp.stack([nan, nan, coef[:, 0]], axis=-1)
    stderr = jnp.stack([jnp.full(3, jnp.inf), jnp.full(3, jnp.inf), stderr2[:, 0]], axis=-1)
    corr = jnp.broadcast_to(jnp.eye(3), (3, 3, 3))
    return _identification(theta, stderr, corr, condition, sigma, coef[:, 1])


# --- output error: fit the simulated calibration ------------------------------------------------

THETA_SCALE = (0.5, 100.0, 2758.34)  # [M, C, K] units of the optimiser's coordinates


def with_torso_x(torso, theta):
    """The torso with its x mass, damping, stiffness per ring replaced by theta (3, 3) [M, C, K]."""
    return torso._replace(mass=torso.mass.at[:, 0].set(theta[:, 0]),
                          damping=torso.damping.at[:, 0].set(theta[:, 1]),
                          stiffness=torso.stiffness.at[:, 0].set(theta[:, 2]))


def predicted_force(theta, params, scenario):
    """(n, 3) x force of the calibration closed loop simulated with torso x parameters theta
    (3, 3), the rest of `params` as given and ideal sensors (the prediction is noise-free)."""
    from ._simulate import simulate_trajectory

    p = params._replace(torso=with_torso_x(params.torso, theta), sensors=ideal_sensors())
    return simulate_trajectory(p, scenario._replace(record_full=False)).force


def output_error_loss(theta, record: CalibrationRecord, params, scenario, noise_std=1.0):
    """0.5 * mean over periods and rings of ((F_measured - F_predicted(theta)) / noise_std)^2."""
    resid = (record.force - predicted_force(theta, params, scenario)) / noise_std
    return 0.5 * jnp.mean(resid**2)


def _output_error_identification(theta, jac, resid, noise_std) -> Identification:
    """Identification from the fitted theta (3, 3), the Jacobian d F_pred / d theta (n, 3, 9)
    and the residual (n, 3) at theta: Gauss-Newton information J^T J / sigma^2."""
    n = resid.shape[0]
    sigma_res = jnp.sqrt(jnp.sum(resid**2, axis=0) / jnp.maximum(n - 3, 1))
    sigma = sigma_res if noise_std is None else jnp.broadcast_to(jnp.asarray(noise_std, jnp.float64), (3,))
    # information of all nine parameters (rings couple through the brace), then per ring
    jw = jac / sigma[None, :, None]
    info9 = jnp.einsum("nri,nrj->ij", jw, jw)
    info = jnp.stack([info9[3 * r:3 * r + 3, 3 * r:3 * r + 3] for r in range(3)])
    stderr, corr, condition = _information_summary(info, theta, sigma)
    return _identification(theta, stderr, corr, condition, sigma, jnp.zeros(3))


OUTPUT_ERROR_METHODS = ("gauss_newton", "lbfgs")


def identify_output_error(record: CalibrationRecord, params, scenario, theta0, noise_std=None,
                          max_iters: int = 10, method: str = "gauss_newton") -> Identification:
    """Output-error fit of theta (3, 3) [M, C, K] per ring from theta0, a fixed number of
    iterations (vmappable over patients).

    params, scenario: the calibration run as the identifier knows it (brace, controller,
    reference, horizon; the torso's other DOFs as configured); record: its measurement.
    method "gauss_newton" (default): Levenberg-Marquardt on the 9 parameters, each iteration
    one forward-mode Jacobian d F_pred / d theta (9 tangents of the rollout, no reverse pass)
    and a 9 x 9 solve, in log coordinates (positive parameters); a step that raises the
    residual is rejected and the damping raised (x10), an accepted one lowers it (/10).
    max_iters Jacobians. "lbfgs": optax.lbfgs (zoom
    line search) on the mean squared residual through the reverse-mode rollout (use
    scenario.remat=True), max_iters L-BFGS steps; ~100x the cost per patient.
    Both work on theta / THETA_SCALE. noise_std None = the residual's std. Standard errors
    from the Gauss-Newton information J^T J / sigma^2 at the estimate.
    """
    if method not in OUTPUT_ERROR_METHODS:
        raise ValueError(f"output-error method {method!r} is not one of {OUTPUT_ERROR_METHODS}")
    scale = jnp.asarray(THETA_SCALE)
    sc = scenario._replace(remat=scenario.remat and method == "lbfgs")
    pred = lambda th: predicted_force(th.reshape(3, 3), params, sc)
    if method == "gauss_newton":
        theta, jac, resid = _levenberg_marquardt(record.force, pred, theta0, scale, max_iters)
        return _output_error_identification(theta, jac, resid, noise_std)

    import optax

    def loss_u(u):
        return output_error_loss(u * scale, record, params, scenario)

    opt = optax.lbfgs()
    u0 = theta0 / scale
    value_and_grad = optax.value_and_grad_from_state(loss_u)

    def body(_, carry):
        u, state = carry
        value, grad = value_and_grad(u, state=state)
        updates, state = opt.update(grad, state, u, value=value, grad=grad, value_fn=loss_u)
        return optax.apply_updates(u, updates), state

    with jax.numpy_dtype_promotion("standard"):  # optax's counters are int32
        u, _ = jax.lax.fori_loop(0, max_iters, body, (u0, opt.init(u0)))
    theta = u * scale
    jac = jax.jacfwd(pred)(theta.reshape(-1))  # (n, 3, 9)
    resid = record.force - pred(theta.reshape(-1))
    return _output_error_identification(theta, jac, resid, noise_std)


LM_DAMPING0 = 1e-2  # initial Levenberg-Marquardt damping (relative to diag(J^T J))
LM_FLOOR = 1e-3  # a start below this fraction of THETA_SCALE is lifted to it (log coordinates)


def _levenberg_marquardt(force, pred, theta0, scale, iters):
    """Levenberg-Marquardt on min |force - pred(theta)|^2 in log coordinates,
    theta = scale * exp(u) (every parameter stays positive), from theta0 (3, 3).

    A calibration move that cannot identify M (the designed one: 0.5 kg x a few m/s^2 is
    below the force noise) leaves a flat, noise-driven valley along M; in linear coordinates
    Gauss-Newton steps there reach a negative torso mass and the rollout blows up (cost
    1e13), in log coordinates M only shrinks towards 0. pred: theta (9,) -> (n, 3). Returns
    (theta (3, 3), J (n, 3, 9) = d pred / d theta and the residual (n, 3), both at the
    returned theta). Fixed iteration count: iters evaluations of the prediction and its
    forward-mode Jacobian (the start, then one candidate per iteration).
    """
    s9 = jnp.tile(scale, 3)  # theta.reshape(-1) is ring-major: [M, C, K] of B, then C, then D

    def evaluate(u):
        th = s9 * jnp.exp(u)
        jac, f = jax.jacfwd(lambda t: (lambda y: (y, y))(pred(t)), has_aux=True)(th)
        r = force - f
        return jnp.sum(r**2), jac, r  # jac = d pred / d theta; in u it is jac * theta

    def body(carry, _):
        u, cost, jac, r, lam = carry
        jm = (jac * (s9 * jnp.exp(u))).reshape(-1, 9)
        jtj = jm.T @ jm
        g = jm.T @ r.reshape(-1)
        d = jnp.diag(jtj) + 1e-12 * jnp.max(jnp.diag(jtj))  # a parameter at ~0 (flat column) keeps a floor
        step = solve_spd(jtj + lam * jnp.diag(d), g)
        u_new = u + step
        cost_new, jac_new, r_new = evaluate(u_new)
        better = cost_new < cost  # nan compares False: rejected
        pick = lambda a, b: jnp.where(better, a, b)
        return (pick(u_new, u), pick(cost_new, cost), pick(jac_new, jac), pick(r_new, r),
                jnp.where(better, lam / 10, lam * 10)), None

    u0 = jnp.log(jnp.maximum(theta0.reshape(-1) / s9, LM_FLOOR))
    cost0, jac0, r0 = evaluate(u0)
    (u, _, jac, r, _), _ = jax.lax.scan(body, (u0, cost0, jac0, r0, jnp.asarray(LM_DAMPING0)), None,
                                        length=max(iters - 1, 0))
    return (s9 * jnp.exp(u)).reshape(3, 3), jac, r


# --- online: RLS on the torso-side regressor -----------------------------------------------------

class TorsoRLSState(NamedTuple):
    """State of the online torso-side RLS (`torso_rls_init` / `torso_rls_update`)."""

    rate_prev: jnp.ndarray  # (3,) measured x rate of the previous period
    rls: RLSState  # theta (3, 3) [M^, C^, K^] per ring, covariance (3, 3, 3)


def torso_rls_init(params: RLSParams, measurement: Signals) -> TorsoRLSState:
    """Estimator state before period 0 (the brace at rest at `measurement`)."""
    return TorsoRLSState(measurement.qd[jnp.asarray(X_INDICES)], rls_init(params))


def torso_rls_regressor(state: TorsoRLSState, measurement: Signals, dt, rest=0.0):
    """(3, 3) rows [a, v, x - rest] with a = (v - v_prev) / dt, from one measurement."""
    idx = jnp.asarray(X_INDICES)
    x, v = measurement.q[idx], measurement.qd[idx]
    return jnp.stack([(v - state.rate_prev) / dt, v, x - rest], axis=-1)


def torso_rls_update(params: RLSParams, state: TorsoRLSState, measurement: Signals, dt,
                     rest=0.0) -> TorsoRLSState:
    """One period: RLS (Eqs. 32-35 of `jaxbrace._rls`) of F_x = [M, C, K] . [a, v, x - rest]."""
    phi = torso_rls_regressor(state, measurement, dt, rest)
    rls = rls_update(params, state.rls, phi, measurement.wrench[jnp.asarray(X_INDICES)])
    return TorsoRLSState(measurement.qd[jnp.asarray(X_INDICES)], rls)


def identify_rls(record: CalibrationRecord, params: RLSParams, noise_std=None, rest=0.0) -> Identification:
    """`torso_rls_update` over a record; the estimate after the last period. With forgetting
    1 the covariance P is (P0^-1 + A^T A)^-1, so sigma^2 P is the posterior covariance."""
    wrench = jnp.zeros((record.q.shape[0], 18)).at[:, jnp.asarray(X_INDICES)].set(record.force)
    signals = Signals(record.q, record.qd, wrench)
    state0 = torso_rls_init(params, Signals(record.q[0], record.qd[0], wrench[0]))

    def body(state, m):
        return torso_rls_update(params, state, m, record.dt, rest), None
    rest_signals = jax.tree.map(lambda a: a[1:], signals)
    state, _ = jax.lax.scan(body, state0, rest_signals)
    theta = state.rls.theta
    mat, force = regressor(record, rest, 1.0, offset=False)
    resid = force - jnp.einsum("nri,ri->nr", mat, theta)
    sigma_res = jnp.sqrt(jnp.mean(resid**2, axis=0))
    sigma = sigma_res if noise_std is None else jnp.broadcast_to(jnp.asarray(noise_std, jnp.float64), (3,))
    cov = state.rls.covariance * sigma[:, None, None] ** 2
    info = jax.vmap(lambda c: solve_spd(c, jnp.eye(3)))(cov)
    stderr, corr, condition = _information_summary(info, theta, sigma)
    return _identification(theta, stderr, corr, condition, sigma, jnp.zeros(3))


def fisher_information(mat, noise_std):
    """(3, p, p) information A^T A / sigma^2 of a regressor A (n, 3, p) (e.g. of a planned move)."""
    sigma = jnp.broadcast_to(jnp.asarray(noise_std, jnp.float64), (3,))
    return jnp.einsum("nri,nrj->rij", mat, mat) / sigma[:, None, None] ** 2
