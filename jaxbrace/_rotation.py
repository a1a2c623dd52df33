"""SO(3) helpers for the rotation-vector (exponential) coordinates of the rings.

Every function is smooth at theta = 0 (Taylor branch), so that jit, grad and the
third derivatives needed by the Christoffel symbols stay finite at the home pose.
"""

import jax.numpy as jnp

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
    """A = sin t / t, B = (1 - cos t) / t^2, C = (t - sin t) / t^3 for t = |theta|."""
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
