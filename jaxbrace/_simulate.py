"""The closed-loop rollout: brace + torso under IDC / PIC / PIC-force / NPIC with RLS.

`simulate(params, scenario)` is one jit-compiled `lax.scan` over time; the controller
itself is `controller_init` / `controller_step` (also as `make_policy` for an external
plant such as the MuJoCo twin). Every gain,
impedance, torso and brace parameter lives in `params` as an array leaf, so the same
function can be `jax.grad`-ed and `jax.vmap`-ed; `scenario` holds the structure
(controller kind, horizon, dt, integrator, trajectory) and is static.

Order of one control period k (zero-order hold of the actuator forces over dt):
 1. measure the torso wrench at (q, qd); its inertial part M_T qdd uses the mean
    acceleration of the previous period, (qd - qd_prev) / dt, which for semi-implicit
    Euler is exactly the plant's (a sampled force sensor sees it with that delay; it
    avoids an algebraic loop). Optional noise and low-pass filter;
 2. regressor phi = [e'', e', e] with e = x_d - x; e'' = x_d'' - that acceleration
    ("model") or a backward difference of e' ("difference");
 3. RLS update of [M^, C^, K^] per ring (all controllers, so PIC's estimates exist too);
 4. outer loop: admittance filter (Eq. 28) with F_m (PIC), F_m - F_ref (force tracking)
    or F_e^d of Eq. (39) (NPIC) -> virtual pose x_v; IDC uses x_d directly;
 5. inner loop: IDC (Eq. 29) -> F_tau -> tau = J^-T F_tau;
 6. plant step (semi-implicit Euler or RK4), then status bookkeeping.

Status per trajectory: STATUS_OK, STATUS_LIMIT (an actuator force or stroke limit was
exceeded at some step; the run continues) or STATUS_DIVERGED (non-finite or absurd
state; the state is frozen from then on, so one bad sample never spreads NaN through a
batch).
"""

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._control import (
    CONTROLLERS,
    X_INDICES,
    AdmittanceState,
    ControllerParams,
    admittance_step,
    idc_generalized_force,
    npic_desired_force,
)
from ._eom import DynamicsTerms, actuator_forces_from_terms, dynamics_terms, forward_dynamics_from_terms
from ._integrate import step as plant_step
from ._rls import RLSState, rls_init, rls_update
from ._torso import torso_wrench
from ._trajectory import cubic_trajectory
from ._types import Brace, State, Torso

STATUS_OK = 0
STATUS_LIMIT = 1
STATUS_DIVERGED = 2
STATUS_NAMES = {STATUS_OK: "ok", STATUS_LIMIT: "limit hit", STATUS_DIVERGED: "diverged"}

# A state beyond these is called diverged (the brace's workspace is a few cm and rad).
_MAX_TRANSLATION = 0.2  # m
_MAX_ROTATION = 1.0  # rad

ACCELERATION_SOURCES = ("model", "difference")


class SimParams(NamedTuple):
    brace: Brace
    torso: Torso
    controller: ControllerParams


class Scenario(NamedTuple):
    """Static structure of a run (hashable: tuples and Python scalars)."""

    controller: str = "npic"  # one of CONTROLLERS
    n_steps: int = 4000
    dt: float = 1e-3
    integrator: str = "semi_implicit_euler"
    displacement: tuple = tuple([-0.012, 0, 0, 0, 0, 0] * 3)  # (18,) final desired pose
    move_duration: float = 2.0
    acceleration_source: str = "model"
    seed: int = 0
    record_full: bool = False  # also record q, qd, qdd, tau (18,) per step
    initial_offset: tuple = (0.0,) * 18  # (18,) start at q = offset (at rest) instead of home
    remat: bool = False  # jax.checkpoint each period: reverse-mode memory of one carry per step


class ControllerState(NamedTuple):
    """Everything the controller remembers between periods (init/update pattern)."""

    qd_prev: jnp.ndarray  # (18,) measured velocity of the previous period
    e_dot_prev: jnp.ndarray  # (3,)
    force_filtered: jnp.ndarray  # (18,) measured torso wrench after the low-pass filter
    admittance: AdmittanceState
    rls: RLSState


class ControlInfo(NamedTuple):
    """What one controller period computed, for records and for the plant to reuse."""

    tau: jnp.ndarray  # (18,) actuator forces (N)
    terms: DynamicsTerms  # M, C qd + G, J at the measured state
    x_desired: jnp.ndarray  # (3,)
    x_virtual: jnp.ndarray  # (3,)
    force: jnp.ndarray  # (3,) measured x force
    theta_hat: jnp.ndarray  # (3, 3)


class LoopState(NamedTuple):
    mech: State
    controller: ControllerState
    status: jnp.ndarray  # () int


class Trajectory(NamedTuple):
    """Per-step records, each with a leading time axis (n_steps,)."""

    t: jnp.ndarray
    x: jnp.ndarray  # (n, 3) ring x positions (m)
    x_desired: jnp.ndarray  # (n, 3)
    x_virtual: jnp.ndarray  # (n, 3)
    force: jnp.ndarray  # (n, 3) measured x force (N), brace on torso
    theta_hat: jnp.ndarray  # (n, 3, 3) RLS [M^, C^, K^] per ring
    tau_abs_max: jnp.ndarray  # (n,) max |actuator force| (N)
    stroke_abs_max: jnp.ndarray  # (n,) max |leg length - home length| (m)
    status: jnp.ndarray  # (n,) running status
    full: tuple = ()  # (q, qd, qdd, tau) each (n, 18) when scenario.record_full


def _check_scenario(scenario: Scenario):
    if scenario.controller not in CONTROLLERS:
        raise ValueError(f"scenario.controller: {scenario.controller!r} is not one of {CONTROLLERS}")
    if scenario.acceleration_source not in ACCELERATION_SOURCES:
        raise ValueError(f"scenario.acceleration_source: {scenario.acceleration_source!r} "
                         f"is not one of {ACCELERATION_SOURCES}")
    if len(scenario.displacement) != 18 or len(scenario.initial_offset) != 18:
        raise ValueError("scenario.displacement and scenario.initial_offset: expected 18 values")
    if not (scenario.n_steps > 0 and scenario.dt > 0 and scenario.move_duration > 0):
        raise ValueError("scenario: n_steps, dt and move_duration must be positive")


def controller_init(params: SimParams, scenario: Scenario) -> ControllerState:
    """Controller state at t = 0, the brace at rest at its start pose."""
    zeros18 = jnp.zeros(18)
    q0 = jnp.asarray(scenario.initial_offset, dtype=jnp.float64)
    return ControllerState(
        qd_prev=zeros18,
        e_dot_prev=jnp.zeros(3),
        force_filtered=torso_wrench(params.torso, q0, zeros18, zeros18),
        admittance=AdmittanceState(jnp.zeros(3), jnp.zeros(3)),
        rls=rls_init(params.controller.rls),
    )


def force_noise(scenario: Scenario, k):
    """(3,) unit white noise of the x-force sensor at period k (scaled by force_noise_std).

    A pure function of (seed, k): `simulate_trajectory` draws all periods at once before
    its scan (the same numbers; threefry inside the scan body is two nested while loops per
    step on CPU), `controller_step` draws one when called alone."""
    return jax.random.normal(jax.random.fold_in(jax.random.PRNGKey(scenario.seed), k), (3,))


def controller_step(params: SimParams, scenario: Scenario, cstate: ControllerState, q, qd, k,
                    noise=None):
    """One control period k from the measured state (q, qd): returns (ControlInfo, ControllerState).

    `noise` (3,): force_noise(scenario, k) if already drawn (None: drawn here).

    The measured torso wrench is the torso model at (q, qd) with the acceleration of the
    previous period, (qd - qd_prev) / dt (what a sampled force sensor sees; it avoids an
    algebraic loop through the torso mass). This is all the controller knows of the
    plant, so the same function drives our model or the MuJoCo twin.
    """
    brace, torso, ctrl = params
    x_idx = jnp.asarray(X_INDICES)
    dt = scenario.dt
    t = k * dt
    q_d, qd_d, qdd_d = cubic_trajectory(jnp.asarray(scenario.displacement), scenario.move_duration, t)
    qdd_prev = (qd - cstate.qd_prev) / dt

    # 1. measured wrench. Noise on the x forces only, the impedance loop's input (noise of
    # that size on the torque channels, fed forward by the IDC against its weak
    # rotational gains, makes the rotations random-walk away).
    wrench = torso_wrench(torso, q, qd, qdd_prev)
    if noise is None:
        noise = force_noise(scenario, k)
    noise = jnp.zeros(18).at[x_idx].set(ctrl.force_noise_std * noise)
    filtered = cstate.force_filtered + ctrl.force_filter_alpha * (wrench + noise - cstate.force_filtered)
    force = filtered[x_idx]

    # 2. regressor
    e = q_d[x_idx] - q[x_idx]
    e_dot = qd_d[x_idx] - qd[x_idx]
    if scenario.acceleration_source == "model":
        e_ddot = qdd_d[x_idx] - qdd_prev[x_idx]
    else:
        e_ddot = (e_dot - cstate.e_dot_prev) / dt
    phi = jnp.stack([e_ddot, e_dot, e], axis=-1)

    # 3. impedance estimate
    rls = rls_update(ctrl.rls, cstate.rls, phi, force)

    # 4. outer loop -> reference for the inner loop
    q_ref, qd_ref, qdd_ref = q_d, qd_d, qdd_d
    admittance = cstate.admittance
    if scenario.controller != "idc":
        if scenario.controller == "pic":
            force_in = force
        elif scenario.controller == "pic_force":
            shape = jnp.clip(t / scenario.move_duration, 0.0, 1.0)
            force_in = force - ctrl.force_reference * (3 * shape**2 - 2 * shape**3)
        else:  # npic
            force_in = npic_desired_force(ctrl, rls.theta, e, e_dot, e_ddot, force)
        admittance, ev_ddot = admittance_step(ctrl, cstate.admittance, force_in, dt)
        q_ref = q_d.at[x_idx].add(-cstate.admittance.error)
        qd_ref = qd_d.at[x_idx].add(-cstate.admittance.error_rate)
        qdd_ref = qdd_d.at[x_idx].add(-ev_ddot)

    # 5. inner loop
    terms = dynamics_terms(brace, q, qd)
    f_tau = idc_generalized_force(ctrl, terms.mass, terms.bias, q, qd, q_ref, qd_ref, qdd_ref, filtered)
    tau = actuator_forces_from_terms(terms, f_tau)
    info = ControlInfo(tau=tau, terms=terms, x_desired=q_d[x_idx], x_virtual=q_ref[x_idx],
                       force=force, theta_hat=rls.theta)
    return info, ControllerState(qd, e_dot, filtered, admittance, rls)


def make_policy(params: SimParams, scenario: Scenario):
    """The controller as a stateful policy for an external plant (e.g. the MuJoCo twin).

    Returns (initial controller state, policy) with
    policy(q, qd, t, state) -> (tau (18,), state), jit-compiled; t (s) is a multiple of dt.
    """
    _check_scenario(scenario)

    @jax.jit
    def policy(q, qd, t, cstate):
        k = jnp.round(t / scenario.dt).astype(jnp.int32)
        info, cstate = controller_step(params, scenario, cstate, q, qd, k)
        return info.tau, cstate

    return controller_init(params, scenario), policy


def _period(params: SimParams, scenario: Scenario, carry: LoopState, k, noise=None):
    brace, torso, _ = params
    dt = scenario.dt
    q, qd = carry.mech
    info, cstate = controller_step(params, scenario, carry.controller, q, qd, k, noise)
    tau = info.tau

    # 6. plant
    if scenario.integrator == "semi_implicit_euler":
        qdd = forward_dynamics_from_terms(info.terms, torso, q, qd, tau)
        qd_new = qd + dt * qdd
        mech_new = State(q + dt * qd_new, qd_new)
    else:
        mech_new = plant_step(brace, torso, carry.mech, tau, dt, scenario.integrator)
        qdd = (mech_new.qd - qd) / dt

    finite = jnp.all(jnp.isfinite(mech_new.q)) & jnp.all(jnp.isfinite(mech_new.qd))
    q_rings = jnp.where(finite, mech_new.q, 0.0).reshape(3, 6)
    sane = (jnp.max(jnp.abs(q_rings[:, :3])) < _MAX_TRANSLATION) & (
        jnp.max(jnp.abs(q_rings[:, 3:])) < _MAX_ROTATION)
    diverged = ~(finite & sane) | (carry.status == STATUS_DIVERGED)
    stroke = jnp.max(jnp.abs(info.terms.lengths - brace.home_lengths))
    tau_abs = jnp.max(jnp.abs(tau))
    over_limit = (stroke > jnp.min(brace.stroke)) | (tau_abs > jnp.min(brace.max_force))
    status = jnp.where(diverged, STATUS_DIVERGED,
                       jnp.maximum(carry.status, jnp.where(over_limit, STATUS_LIMIT, STATUS_OK)))

    def keep(new, old):  # freeze everything once diverged
        return jax.tree.map(lambda a, b: jnp.where(diverged, b, a), new, old)

    new_carry = keep(LoopState(mech_new, cstate, status), carry)._replace(status=status)
    record = Trajectory(
        t=k * dt,
        x=q[jnp.asarray(X_INDICES)],
        x_desired=info.x_desired,
        x_virtual=info.x_virtual,
        force=info.force,
        theta_hat=info.theta_hat,
        tau_abs_max=tau_abs,
        stroke_abs_max=stroke,
        status=status,
        full=(q, qd, qdd, tau) if scenario.record_full else (),
    )
    return new_carry, record


def initial_state(params: SimParams, scenario: Scenario) -> LoopState:
    q0 = jnp.asarray(scenario.initial_offset, dtype=jnp.float64)
    return LoopState(State(q0, jnp.zeros(18)), controller_init(params, scenario), jnp.asarray(STATUS_OK))


@partial(jax.jit, static_argnames=("scenario",))
def simulate_trajectory(params: SimParams, scenario: Scenario) -> Trajectory:
    """Closed-loop rollout; after a divergence the records repeat the last sane state."""
    _check_scenario(scenario)

    def body(carry, xs):
        k, noise = xs
        return _period(params, scenario, carry, k, noise)

    if scenario.remat:
        body = jax.checkpoint(body)
    ks = jnp.arange(scenario.n_steps)
    noise = jax.vmap(lambda k: force_noise(scenario, k))(ks)
    _, traj = jax.lax.scan(body, initial_state(params, scenario), (ks, noise))
    return traj


def simulate(params: SimParams, scenario: Scenario):
    """Closed-loop rollout and its metrics: returns (Trajectory, Metrics).

    jit-compiled (scenario static); differentiable and vmappable in params.
    """
    from ._metrics import compute_metrics

    traj = simulate_trajectory(params, scenario)
    disp_x = jnp.asarray(scenario.displacement)[jnp.asarray(X_INDICES)]
    return traj, compute_metrics(traj, params.controller, disp_x)
