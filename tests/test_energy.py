"""Energy conservation and the work-energy balance over RK4 rollouts."""

import jax
import jax.numpy as jnp
import numpy as np
from conftest import random_pose

import jaxbrace as jb

DT = 1e-3
N_STEPS = 2000  # 2 s; every test here uses the same length so the rollout compiles once


def _energies(brace, torso, states):
    return jax.jit(jax.vmap(lambda s: jb.total_energy(brace, torso, s)))(states)


def test_energy_conserved_in_free_undamped_motion(brace, torso, rng):
    undamped = torso._replace(damping=jnp.zeros_like(torso.damping))
    state0 = jb.State(jnp.asarray(random_pose(rng, 8.0, 0.05)), jnp.asarray(rng.normal(size=18) * 0.1))
    states = jb.rollout(brace, undamped, state0, jnp.zeros((N_STEPS, 18)), DT, "rk4")
    energy = np.asarray(_energies(brace, undamped, states))
    kinetic = np.asarray(jax.jit(jax.vmap(lambda s: jb.kinetic_energy(brace, s.q, s.qd)))(states))
    drift = np.abs(energy - energy[0]).max()
    # The motion is not trivial: kinetic energy swings by much more than the drift.
    assert kinetic.max() - kinetic.min() > 1e-2
    # RK4 is not symplectic: the drift is O(dt^4), 2.2e-8 J of 13.6 J here.
    assert drift < 1e-8 * max(1.0, abs(energy[0])), drift


def test_work_energy_balance_when_actuated_and_damped(brace, torso, rng):
    """E(t) - E(0) equals the actuator work minus the torso damping loss.

    The work is integrated as an extra state by the same RK4 step as the mechanics, so
    both carry the same O(dt^4) error and the balance can be checked tightly.
    """
    state0 = jb.State(jnp.asarray(random_pose(rng, 5.0, 0.03)), jnp.zeros(18))
    hold = jax.jit(jb.inverse_dynamics)(brace, torso, jnp.zeros(18), jnp.zeros(18), jnp.zeros(18))
    t = np.arange(N_STEPS) * DT
    taus = jnp.asarray(hold + 5.0 * np.sin(2 * np.pi * 1.5 * t)[:, None] * rng.normal(size=18))

    def derivative(y, tau):
        q, qd, _ = y
        qdd = jb.forward_dynamics(brace, torso, q, qd, tau)
        power = qd @ (jb.jacobian(brace, q).T @ tau) - jnp.sum(torso.damping.reshape(-1) * qd**2)
        return (qd, qdd, power)

    def rk4(y, tau):
        def shift(k, h):
            return jax.tree.map(lambda a, b: a + h * b, y, k)

        k1 = derivative(y, tau)
        k2 = derivative(shift(k1, DT / 2), tau)
        k3 = derivative(shift(k2, DT / 2), tau)
        k4 = derivative(shift(k3, DT), tau)
        y = jax.tree.map(lambda a, b, c, d, e: a + DT / 6 * (b + 2 * c + 2 * d + e), y, k1, k2, k3, k4)
        return y, y

    y0 = (state0.q, state0.qd, jnp.zeros(()))
    _, (qs, qds, work) = jax.jit(lambda y, u: jax.lax.scan(rk4, y, u))(y0, taus)
    # the same trajectory as the library's rollout
    states = jb.rollout(brace, torso, state0, taus, DT, "rk4")
    np.testing.assert_allclose(qs, states.q[1:], atol=1e-13)
    energy = np.asarray(_energies(brace, torso, states))
    change = energy[1:] - energy[0]
    assert np.abs(change).max() > 0.05  # energy really moves
    # agreement to 4e-7 J of 0.77 J, the RK4 truncation error on these fast rotational modes
    np.testing.assert_allclose(change, np.asarray(work), atol=5e-6 * np.abs(change).max())
