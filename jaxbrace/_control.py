"""Interaction controllers of the paper, Section 3: IDC (Eq. 29), PIC (Eq. 28), PIC with
force tracking (Eq. 30) and NPIC (Eqs. 36-39). Pure functions on explicit state.

As in the paper's Section 4.3, the impedance (outer) loop acts on the x coordinate of
each moving ring only (indices 0, 6, 12 of q); every other DOF follows the desired
pose through the IDC inner loop.

Sign convention: F_e (N) is the force the brace exerts on the torso along +x. The
admittance filter drives the virtual-pose error e_v = x_d - x_v by
M_d e_v'' + C_d e_v' + K_d e_v = F_in (Eq. 28 rearranged), with F_in = F_e^m for PIC,
F_e^m - F_ref for force tracking and F_e^d of Eq. (39) for NPIC. Eq. (30) as printed
writes -(F_ref - F_m), the opposite sign of Eq. (28)'s F_m, which would turn the
compliance into positive force feedback; the consistent sign F_m - F_ref is used.

Per-patient feedforward (not in the paper; issue 12): kind "pic_feedforward" is PIC with
F_in = F_m - F_ref, F_ref = K^ x_d + C^ x_d' + M^ x_d'' from an identified torso
(`ControllerParams.feedforward`, e.g. `jb.identify_least_squares`); kind "pic_adaptive"
updates [M^, C^, K^] during the move by an RLS on the torso-side regressor
[x'', x', x] (the actual pose, not the error; `ControllerParams.feedforward_rls`, theta0
= the starting estimate) and feeds the current estimate forward the same way.
Stability of pic_adaptive: F_ref depends on the estimate and the *desired* move only,
never on the measured pose, so it is an exogenous input of the PIC loop. With the IDC
tracking x_v, the error obeys (M_d + M_T) e'' + (C_d + C_T) e' + (K_d + K_T) e = u with
u = F_T(x_d) - F_ref bounded whenever theta^ is; the loop is stable iff M_d + M_T,
C_d + C_T, K_d + K_T > 0 (and the period dt resolves the admittance, dt * omega << 2,
omega^2 = (K_d + K_T) / M_d). The estimate stays bounded (the RLS covariance is capped,
`jaxbrace._rls`) and converges to the torso's when the move excites [x'', x', x]; the
estimator's error obeys theta~_k = (I - L_k phi_k^T) theta~_{k-1} whatever the loop does,
so there is no estimator-controller loop to destabilise. Feeding back K^ x (the measured
pose) instead would close one: effective stiffness K_d + K_T - K^ (> 0 required).

The controller itself (`Controller`, `controller_init`, `controller_step`) sees only a
measurement (`Signals`: pose, rate, wrench, from `jaxbrace._sensors`) and its own
parameters, among them its own model of the brace (`ControllerModel`); no parameter of
the plant reaches it. The same step serves the scan of `jb.simulate` and any external
plant (`jaxbrace._plants`).
"""

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._eom import DynamicsTerms, actuator_forces_from_terms, dynamics_terms
from ._layout_hints import reread
from ._rls import RLSParams, RLSState, rls_init, rls_update
from ._sensors import Signals
from ._trajectory import Reference, cubic_trajectory
from ._types import Brace

X_INDICES = (0, 6, 12)  # x coordinate of rings B, C, D in q


def x_of(v):
    """(..., 18) -> (..., 3): the x coordinate of each ring (q[X_INDICES]) as a strided
    slice, which fuses with its users (an index array would be a gather every step)."""
    return v[..., 0::6]


def add_to_x(v, dx):
    """(18,) v with dx (3,) added to each ring's x (v.at[X_INDICES].add(dx)) as one
    elementwise add, instead of a scatter."""
    return v + (dx[:, None] * jnp.eye(1, 6, dtype=dx.dtype)).reshape(18)

CONTROLLERS = ("idc", "pic", "pic_force", "npic", "pic_feedforward", "pic_adaptive")


class ControllerParams(NamedTuple):
    """Every gain is an array leaf (differentiable, vmappable). Per-ring arrays are (3,)."""

    desired_mass: jnp.ndarray  # M_d (kg)
    desired_damping: jnp.ndarray  # C_d (N s/m)
    desired_stiffness: jnp.ndarray  # K_d (N/m)
    k1: jnp.ndarray  # NPIC gain on the mass error
    k2: jnp.ndarray  # NPIC gain on the damping error
    k3: jnp.ndarray  # NPIC gain on the stiffness error
    idc_kp: jnp.ndarray  # (18,) 1/s^2
    idc_kd: jnp.ndarray  # (18,) 1/s
    force_reference: jnp.ndarray  # (3,) F_ref at the end of the move (N), force tracking only
    rls: RLSParams
    # per-patient feedforward (kinds pic_feedforward, pic_adaptive; None for the others)
    feedforward: jnp.ndarray | None = None  # (3, 3) [M^, C^, K^] of the torso in x per ring
    feedforward_rls: RLSParams | None = None  # pic_adaptive: torso-side RLS, theta0 = its start


def with_npic_gains(params: ControllerParams, k) -> ControllerParams:
    """params with K1 = K2 = K3 = k, a scalar or (3,) per ring (the paper's gain sets)."""
    k = jnp.broadcast_to(jnp.asarray(k, dtype=jnp.float64), (3,))
    return params._replace(k1=k, k2=k, k3=k)


class AdmittanceState(NamedTuple):
    """State of the admittance filter of Eq. (28), per ring (x only)."""

    error: jnp.ndarray  # (3,) e_v = x_d - x_v (m)
    error_rate: jnp.ndarray  # (3,) de_v/dt (m/s)


def admittance_step(params: ControllerParams, state: AdmittanceState, force_in, dt):
    """Semi-implicit Euler step of M_d e'' + C_d e' + K_d e = F_in; returns (state, e'')."""
    acc = (force_in - params.desired_damping * state.error_rate
           - params.desired_stiffness * state.error) / params.desired_mass
    rate = state.error_rate + dt * acc
    return AdmittanceState(error=state.error + dt * rate, error_rate=rate), acc


def npic_desired_force(params: ControllerParams, theta_hat, e, e_dot, e_ddot, force_measured):
    """F_e^d of Eq. (39): F_m + K1 (M_d - M^) e'' + K2 (C_d - C^) e' + K3 (K_d - K^) e."""
    m_hat, c_hat, k_hat = theta_hat[:, 0], theta_hat[:, 1], theta_hat[:, 2]
    return (force_measured
            + params.k1 * (params.desired_mass - m_hat) * e_ddot
            + params.k2 * (params.desired_damping - c_hat) * e_dot
            + params.k3 * (params.desired_stiffness - k_hat) * e)


def idc_generalized_force(params: ControllerParams, mass, bias, q, qd, q_ref, qd_ref, qdd_ref,
                          wrench_feedforward):
    """F_tau of Eq. (29): M (qdd_v + Kd (qd_v - qd) + Kp (q_v - q)) + C qd + G + F_e^m.

    `bias` is C qd + G at (q, qd); `wrench_feedforward` the measured torso wrench (18,).
    """
    command = qdd_ref + params.idc_kd * (qd_ref - qd) + params.idc_kp * (q_ref - q)
    return mass @ reread(command) + bias + wrench_feedforward


ACCELERATION_SOURCES = ("model", "difference")


class ControllerModel(NamedTuple):
    """The controller's own model of the plant, used by the IDC (Eq. 29) only.

    It may differ from the plant (model mismatch): e.g. a brace without limb masses.
    torso_mass is the torso inertia the IDC adds to its mass matrix; the measured wrench
    then enters the feed-forward less that mass times the last acceleration estimate.
    0 (the default) = torso mass unknown: the measured wrench is fed forward as it is.
    """

    brace: Brace  # M(q), C(q, qd) qd + G(q), J(q) of the IDC
    torso_mass: jnp.ndarray  # (3, 6) kg, kg m^2, assumed torso mass per ring coordinate


@dataclasses.dataclass(frozen=True)
class Controller:
    """A controller: array leaves (gains, own model, the commanded move) and static structure.

    A pytree (`jax.tree_util.register_dataclass`): kind, dt and acceleration_source are
    static, so plain Python `if` picks the control law under jit.
    """

    params: ControllerParams
    model: ControllerModel
    reference: Reference
    kind: str = "npic"  # one of CONTROLLERS
    dt: float = 1e-3  # control period (s)
    acceleration_source: str = "model"  # e'' from the measured acceleration or a difference of e'

    def __post_init__(self):
        if self.kind not in CONTROLLERS:
            raise ValueError(f"controller kind {self.kind!r} is not one of {CONTROLLERS}")
        if self.acceleration_source not in ACCELERATION_SOURCES:
            raise ValueError(f"acceleration_source {self.acceleration_source!r} is not one of "
                             f"{ACCELERATION_SOURCES}")


jax.tree_util.register_dataclass(Controller, data_fields=["params", "model", "reference"],
                                 meta_fields=["kind", "dt", "acceleration_source"])


class ControllerState(NamedTuple):
    """Everything the controller remembers between periods (init/update pattern)."""

    qd_prev: jnp.ndarray  # (18,) measured velocity of the previous period
    e_dot_prev: jnp.ndarray  # (3,)
    admittance: AdmittanceState
    rls: RLSState
    torso_rls: RLSState | None = None  # pic_adaptive: torso-side [M^, C^, K^] (else None)


def feedforward_force(theta, x_d, xd_d, xdd_d):
    """(3,) F_ref = K^ x_d + C^ x_d' + M^ x_d'' per ring, theta (3, 3) [M^, C^, K^].

    The force the torso would push back with along the desired move (rest pose at x = 0,
    the home pose). Fed into the admittance as F_in = F_m - F_ref (kind pic_feedforward),
    it moves the rest point of M_d e'' + C_d e' + K_d e = F_in to e = 0 when K^ = K_T:
    at rest K_d e = K_T (x_d - e) - K^ x_d, so e = (K_T - K^) x_d / (K_T + K_d).
    """
    return theta[:, 0] * xdd_d + theta[:, 1] * xd_d + theta[:, 2] * x_d


class Command(NamedTuple):
    """What one controller period sends to the actuators (tau) and what it computed on the way."""

    tau: jnp.ndarray  # (18,) actuator forces (N), held over the period
    terms: DynamicsTerms  # the controller model's M, C qd + G, J at the measured state
    x_desired: jnp.ndarray  # (3,)
    x_virtual: jnp.ndarray  # (3,)
    force: jnp.ndarray  # (3,) measured x force (N)
    theta_hat: jnp.ndarray  # (3, 3) RLS [M^, C^, K^] per ring


def controller_init(ctrl: Controller, measurement: Signals) -> ControllerState:
    """Controller state before period 0, from the first measurement (the brace at rest)."""
    if ctrl.kind == "pic_feedforward" and ctrl.params.feedforward is None:
        raise ValueError("controller kind 'pic_feedforward' needs ControllerParams.feedforward (3, 3)")
    if ctrl.kind == "pic_adaptive" and ctrl.params.feedforward_rls is None:
        raise ValueError("controller kind 'pic_adaptive' needs ControllerParams.feedforward_rls")
    return ControllerState(
        qd_prev=measurement.qd,
        e_dot_prev=jnp.zeros(3),
        admittance=AdmittanceState(jnp.zeros(3), jnp.zeros(3)),
        rls=rls_init(ctrl.params.rls),
        torso_rls=rls_init(ctrl.params.feedforward_rls) if ctrl.kind == "pic_adaptive" else None,
    )


def controller_step(ctrl: Controller, cstate: ControllerState, measurement: Signals, k):
    """One control period k from a measurement: returns (Command, ControllerState).

    The measured acceleration is the mean of the previous period, (qd - qd_prev) / dt.
     1. regressor phi = [e'', e', e] with e = x_d - x; e'' = x_d'' - that acceleration
        ("model") or a backward difference of e' ("difference");
     2. RLS update of [M^, C^, K^] per ring (every controller, so PIC's estimates exist too);
     3. outer loop: admittance filter (Eq. 28) with F_m (PIC), F_m - F_ref (force tracking)
        or F_e^d of Eq. (39) (NPIC) -> virtual pose x_v; IDC uses x_d directly;
     4. inner loop: IDC (Eq. 29) on the controller's model -> F_tau -> tau = J^-T F_tau.
    """
    p, ref, dt = ctrl.params, ctrl.reference, ctrl.dt
    q, qd, wrench = measurement
    t = jnp.asarray(k, dtype=jnp.float64) * dt
    q_d, qd_d, qdd_d = cubic_trajectory(ref.displacement, ref.move_duration, t)
    qdd_prev = (qd - cstate.qd_prev) / dt
    force = x_of(wrench)

    # 1. regressor
    e = x_of(q_d) - x_of(q)
    e_dot = x_of(qd_d) - x_of(qd)
    if ctrl.acceleration_source == "model":
        e_ddot = x_of(qdd_d) - x_of(qdd_prev)
    else:
        e_ddot = (e_dot - cstate.e_dot_prev) / dt
    phi = jnp.stack([e_ddot, e_dot, e], axis=-1)

    # 2. impedance estimate
    rls = rls_update(p.rls, cstate.rls, phi, force)

    # 3. outer loop -> reference for the inner loop
    q_ref, qd_ref, qdd_ref = q_d, qd_d, qdd_d
    admittance = cstate.admittance
    if ctrl.kind != "idc":
        if ctrl.kind == "pic":
            force_in = force
        elif ctrl.kind == "pic_force":
            shape = jnp.clip(t / ref.move_duration, 0.0, 1.0)
            force_in = force - p.force_reference * (3 * shape**2 - 2 * shape**3)
        elif ctrl.kind == "pic_feedforward":
            force_in = force - feedforward_force(p.feedforward, x_of(q_d), x_of(qd_d), x_of(qdd_d))
        elif ctrl.kind == "pic_adaptive":
            # torso-side regressor on the actual pose (rest at x = 0): F = [M, C, K] . [x'', x', x]
            phi_t = jnp.stack([x_of(qdd_prev), x_of(qd), x_of(q)], axis=-1)
            torso_rls = rls_update(p.feedforward_rls, cstate.torso_rls, phi_t, force)
            force_in = force - feedforward_force(torso_rls.theta, x_of(q_d), x_of(qd_d), x_of(qdd_d))
        else:  # npic
            force_in = npic_desired_force(p, rls.theta, e, e_dot, e_ddot, force)
        admittance, ev_ddot = admittance_step(p, cstate.admittance, force_in, dt)
        q_ref = add_to_x(q_d, -cstate.admittance.error)
        qd_ref = add_to_x(qd_d, -cstate.admittance.error_rate)
        qdd_ref = add_to_x(qdd_d, -ev_ddot)

    # 4. inner loop on the controller's own model; a known torso mass joins the inertia and
    # its (one period late) inertial force leaves the fed-forward measurement
    terms = dynamics_terms(ctrl.model.brace, q, qd)
    m_t = ctrl.model.torso_mass.reshape(-1)
    f_tau = idc_generalized_force(p, terms.mass + jnp.diag(m_t), terms.bias, q, qd, q_ref, qd_ref,
                                  qdd_ref, wrench - m_t * qdd_prev)
    tau = actuator_forces_from_terms(terms, f_tau)
    command = Command(tau=tau, terms=terms, x_desired=x_of(q_d), x_virtual=x_of(q_ref),
                      force=force, theta_hat=rls.theta)
    torso_state = torso_rls if ctrl.kind == "pic_adaptive" else cstate.torso_rls
    return command, ControllerState(qd, e_dot, admittance, rls, torso_state)
