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
"""

from typing import NamedTuple

import jax.numpy as jnp

from ._rls import RLSParams

X_INDICES = (0, 6, 12)  # x coordinate of rings B, C, D in q

CONTROLLERS = ("idc", "pic", "pic_force", "npic")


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
    force_noise_std: jnp.ndarray  # () N, white noise on the measured x forces
    force_filter_alpha: jnp.ndarray  # () first-order low-pass coefficient in (0, 1]; 1 = off


def with_npic_gains(params: ControllerParams, k) -> ControllerParams:
    """params with K1 = K2 = K3 = k, a scalar or (3,) per ring (the paper's gain sets)."""
    k = jnp.broadcast_to(jnp.asarray(k, dtype=jnp.float64), (3,))
    return params._replace(k1=k, k2=k, k3=k)


class AdmittanceState(NamedTuple):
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
    return mass @ command + bias + wrench_feedforward
