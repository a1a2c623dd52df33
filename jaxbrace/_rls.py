"""Recursive least squares with forgetting, paper Eqs. (32)-(35), in init/update form.

One independent estimator per ring: theta = [M_hat, C_hat, K_hat] from the regressor
phi = [e'', e', e] and the measured interaction force, F = phi . theta.

Eq. (35) as printed updates P(k-1) from itself; the usual update is used:
P(k) = (P(k-1) - L_k phi^T P(k-1)) / lambda.

Wind-up protection: with forgetting and no excitation (phi ~ 0, e.g. while holding a
pose) P grows like lambda^-k without bound. After each update P is symmetrised and,
if its trace exceeds that of P_max (P(0) by default), scaled back onto it, so the
estimator's gain stays bounded however long the unexcited stretch lasts.
"""

from typing import NamedTuple

import jax.numpy as jnp

from ._linalg import mv


class RLSParams(NamedTuple):
    """Array leaves: differentiable and vmappable."""

    forgetting: jnp.ndarray  # () lambda in (0, 1]
    theta0: jnp.ndarray  # (R, 3) initial [M, C, K] per ring
    covariance0: jnp.ndarray  # (R, 3) diagonal of P(0) per ring
    covariance_max_trace: jnp.ndarray  # (R,) bound on trace(P)


class RLSState(NamedTuple):
    """State of the RLS estimator: per ring (R = 3) the estimate [M^, C^, K^] and its covariance P."""

    theta: jnp.ndarray  # (R, 3)
    covariance: jnp.ndarray  # (R, 3, 3)


def rls_init(params: RLSParams) -> RLSState:
    """RLS state before the first sample: theta(0) and P(0) = diag(covariance0) per ring."""
    cov = jnp.einsum("ri,ij->rij", params.covariance0, jnp.eye(3, dtype=params.covariance0.dtype))
    return RLSState(theta=params.theta0, covariance=cov)


def rls_update(params: RLSParams, state: RLSState, phi, force) -> RLSState:
    """One step. phi (R, 3) regressors [e'', e', e], force (R,) measured force."""
    lam = params.forgetting
    p_phi = mv(state.covariance, phi)
    denom = lam + jnp.sum(phi * p_phi, axis=-1)
    gain = p_phi / denom[:, None]  # L_k
    innovation = force - jnp.sum(phi * state.theta, axis=-1)
    theta = state.theta + gain * innovation[:, None]
    cov = (state.covariance - gain[:, :, None] * p_phi[:, None, :]) / lam
    cov = 0.5 * (cov + jnp.swapaxes(cov, -1, -2))
    trace = jnp.trace(cov, axis1=-2, axis2=-1)
    scale = jnp.minimum(1.0, params.covariance_max_trace / jnp.maximum(trace, 1e-300))
    return RLSState(theta=theta, covariance=cov * scale[:, None, None])
