"""Time integration: a pure `step` and a `lax.scan` rollout under given actuator forces."""

from functools import partial

import jax
import jax.numpy as jnp

from ._eom import forward_dynamics
from ._types import Brace, State, Torso

INTEGRATORS = ("semi_implicit_euler", "rk4")


def _derivative(brace, torso, state, tau):
    return State(q=state.qd, qd=forward_dynamics(brace, torso, state.q, state.qd, tau))


def step(brace: Brace, torso: Torso, state: State, tau, dt, integrator="rk4"):
    """Advance the state by dt (s) with actuator forces tau (18,) held constant over the step.

    `integrator` (static): "semi_implicit_euler" (symplectic, first order) or "rk4".
    """
    if integrator == "semi_implicit_euler":
        qdd = forward_dynamics(brace, torso, state.q, state.qd, tau)
        qd = state.qd + dt * qdd
        return State(q=state.q + dt * qd, qd=qd)
    if integrator == "rk4":
        def shifted(k, h):
            return jax.tree.map(lambda x, dx: x + h * dx, state, k)

        k1 = _derivative(brace, torso, state, tau)
        k2 = _derivative(brace, torso, shifted(k1, dt / 2), tau)
        k3 = _derivative(brace, torso, shifted(k2, dt / 2), tau)
        k4 = _derivative(brace, torso, shifted(k3, dt), tau)
        return jax.tree.map(
            lambda x, a, b, c, d: x + dt / 6 * (a + 2 * b + 2 * c + d), state, k1, k2, k3, k4
        )
    raise ValueError(f"unknown integrator {integrator!r}; expected one of {INTEGRATORS}")


@partial(jax.jit, static_argnames=("integrator",))
def rollout(brace: Brace, torso: Torso, state0: State, taus, dt, integrator="rk4"):
    """Open-loop rollout under actuator forces taus (N, 18).

    Returns the states (N + 1) stacked along the first axis: State(q (N+1, 18), qd (N+1, 18)),
    the first being state0.
    """

    def body(state, tau):
        nxt = step(brace, torso, state, tau, dt, integrator)
        return nxt, nxt

    _, states = jax.lax.scan(body, state0, taus)
    return jax.tree.map(lambda x0, xs: jnp.concatenate([x0[None], xs]), state0, states)
