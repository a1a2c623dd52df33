"""Linearisation of the open-loop brace about an operating point."""

import jax
import jax.numpy as jnp

from ._eom import forward_dynamics
from ._types import Brace, Torso


@jax.jit
def linearize(brace: Brace, torso: Torso, q, qd, tau):
    """(36, 36) state matrix A of d[q, qd]/dt ~ A [dq, dqd] with actuator forces tau held fixed."""

    def qdd(x, v):
        return forward_dynamics(brace, torso, x, v, tau)

    dq, dv = jax.jacfwd(qdd, argnums=(0, 1))(q, qd)
    n = q.shape[0]
    top = jnp.concatenate([jnp.zeros((n, n), q.dtype), jnp.eye(n, dtype=q.dtype)], axis=1)
    return jnp.concatenate([top, jnp.concatenate([dq, dv], axis=1)], axis=0)


@jax.jit
def open_loop_growth_rate(brace: Brace, torso: Torso, q, tau):
    """Largest real part (1/s) of the eigenvalues of `linearize` at rest: > 0 means unstable."""
    a = linearize(brace, torso, q, jnp.zeros_like(q), tau)
    return jnp.max(jnp.real(jnp.linalg.eigvals(a)))
