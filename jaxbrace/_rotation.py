"""SO(3) helpers for the rotation-vector (exponential) coordinates of the rings.

Every function is smooth at theta = 0 (Taylor branch), so that jit, grad and the
third derivatives needed by the Christoffel symbols stay finite at the home pose.
"""

import math

import jax
import jax.numpy as jnp

from ._linalg import contraction_tangents_active

# Below this |theta|^2 the Taylor series (to theta^6) is used; its truncation error
# there is ~1e-16, and above it the closed forms lose at most ~1e-11 to cancellation.
_SMALL_ANGLE_SQ = 1e-4


def skew(v):
    """(..., 3) -> (..., 3, 3) cross-product matrix, skew(a) @ b = a x b."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = jnp.zeros_like(x)
    return jnp.stack(
        [
            jnp.stack([zero, -z, y], axis=-1),
            jnp.stack([z, zero, -x], axis=-1),
            jnp.stack([-y, x, zero], axis=-1),
        ],
        axis=-2,
    )


def _rodrigues_coefficients(theta):
    """A = sin t / t, B = (1 - cos t) / t^2, C = (t - sin t) / t^3 for t = |theta|.

    Traced inside `contraction_tangents()` (for reverse mode), the same values with their
    derivative written in closed form (`_rodrigues_with_closed_tangent`)."""
    if contraction_tangents_active():
        return _rodrigues_with_closed_tangent(theta)
    return _rodrigues_values(theta)


def _rodrigues_values(theta):
    t2 = jnp.sum(theta * theta, axis=-1)
    small = t2 < _SMALL_ANGLE_SQ
    t2_safe = jnp.where(small, 1.0, t2)  # keeps the unused branch's gradient finite
    t = jnp.sqrt(t2_safe)
    a_exact = jnp.sin(t) / t
    b_exact = (1.0 - jnp.cos(t)) / t2_safe
    c_exact = (t - jnp.sin(t)) / (t2_safe * t)
    x = t2
    a_taylor = 1.0 - x / 6.0 + x**2 / 120.0 - x**3 / 5040.0
    b_taylor = 0.5 - x / 24.0 + x**2 / 720.0 - x**3 / 40320.0
    c_taylor = 1.0 / 6.0 - x / 120.0 + x**2 / 5040.0 - x**3 / 362880.0
    return (
        jnp.where(small, a_taylor, a_exact),
        jnp.where(small, b_taylor, b_exact),
        jnp.where(small, c_taylor, c_exact),
    )


# The closed forms of dA/dx, dB/dx and dC/dx below lose digits to cancellation for small
# x (the last two divide a difference of O(x) by x): below this x = |theta|^2 their series
# (to x^8, truncation < 1e-19 relative) are used instead.
_TANGENT_SERIES_SQ = 0.5
_DA_SERIES = [(-1) ** k * k / math.factorial(2 * k + 1) for k in range(1, 10)]  # x^0 .. x^8
_DB_SERIES = [(-1) ** k * k / math.factorial(2 * k + 2) for k in range(1, 10)]  # x^0 .. x^8
_DC_SERIES = [(-1) ** k * k / math.factorial(2 * k + 3) for k in range(1, 10)]


def _series(coefficients, x):
    out = coefficients[-1]
    for c in reversed(coefficients[:-1]):
        out = out * x + c
    return out


@jax.custom_jvp
def _rodrigues_with_closed_tangent(theta):
    return _rodrigues_values(theta)


@_rodrigues_with_closed_tangent.defjvp
def _(primals, tangents):
    """With x = |theta|^2: dA/dx = (C - B) / 2, dB/dx = (A - 2 B) / (2 x),
    dC/dx = (B - 3 C) / (2 x) (from 1 - A = x C and cos t = 1 - x B), by their series for
    small x; dx = 2 theta . dtheta. More accurate than autodiff through the closed forms
    (mpmath: <= 4e-14 relative against up to 1.2e-7 just above the values' Taylor threshold). Elementwise, so that its transpose fuses,
    where reverse mode through both branches of every `where` takes ~30 XLA operations
    per step."""
    (theta,), (dtheta,) = primals, tangents
    a, b, c = _rodrigues_values(theta)
    x = jnp.sum(theta * theta, axis=-1)
    small = x < _TANGENT_SERIES_SQ
    x_safe = jnp.where(small, 1.0, x)
    da = jnp.where(small, _series(_DA_SERIES, x), 0.5 * (c - b))
    db = jnp.where(small, _series(_DB_SERIES, x), (a - 2.0 * b) / (2.0 * x_safe))
    dc = jnp.where(small, _series(_DC_SERIES, x), (b - 3.0 * c) / (2.0 * x_safe))
    dx = 2.0 * jnp.sum(theta * dtheta, axis=-1)
    return (a, b, c), (da * dx, db * dx, dc * dx)


def _skew_squared(theta):
    """skew(theta) @ skew(theta) = theta theta^T - |theta|^2 I, elementwise (no matrix product)."""
    outer = theta[..., :, None] * theta[..., None, :]
    eye = jnp.eye(3, dtype=theta.dtype)
    return outer - jnp.sum(theta * theta, axis=-1)[..., None, None] * eye


def rotation_matrix(theta):
    """Rotation vector (..., 3) -> rotation matrix (..., 3, 3), R = exp(skew(theta))."""
    a, b, _ = _rodrigues_coefficients(theta)
    k = skew(theta)
    eye = jnp.eye(3, dtype=theta.dtype)
    return eye + a[..., None, None] * k + b[..., None, None] * _skew_squared(theta)


def left_jacobian(theta):
    """(..., 3) -> (..., 3, 3) map from d(theta)/dt to the world-frame angular velocity.

    With R = exp(skew(theta)), dR/dt R^T = skew(left_jacobian(theta) @ dtheta/dt).
    """
    _, b, c = _rodrigues_coefficients(theta)
    k = skew(theta)
    eye = jnp.eye(3, dtype=theta.dtype)
    return eye + b[..., None, None] * k + c[..., None, None] * _skew_squared(theta)
