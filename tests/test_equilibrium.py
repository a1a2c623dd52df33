"""Static equilibrium: forces from inverse dynamics hold the -12 mm pose open-loop.

With the default torso the open-loop hold is an exact but unstable equilibrium (the
legs' constant forces have negative geometric stiffness in rotation, larger than the
torso's rotational stiffness); the tests check both facts, and that with a stiffer
rotational torso the same forces bring the brace to the pose from home.
"""

import jax
import jax.numpy as jnp
import numpy as np

import jaxbrace as jb

N_STEPS = 2000
DT = 1e-3


def _target():
    q = np.zeros(18)
    q[[0, 6, 12]] = -0.012
    return jnp.asarray(q)


@jax.jit  # (tests/conftest.py: jit what a test evaluates)
def _hold(brace, torso, q):
    return jb.inverse_dynamics(brace, torso, q, jnp.zeros(18), jnp.zeros(18))


def test_hold_forces_balance_gravity_and_torso(brace, torso):
    q = _target()
    tau = _hold(brace, torso, q)
    wrench = jax.jit(jb.jacobian)(brace, q).T @ tau
    expected = jax.jit(jb.gravity_forces)(brace, q) + torso.stiffness.reshape(-1) * q
    np.testing.assert_allclose(wrench, expected, atol=1e-10)
    # pushing each ring 12 mm against 2758 N/m takes 33.1 N in x
    np.testing.assert_allclose(np.asarray(wrench)[[0, 6, 12]], -33.1, atol=0.05)
    qdd = jax.jit(jb.forward_dynamics)(brace, torso, q, jnp.zeros(18), tau)
    assert np.abs(np.asarray(qdd)).max() < 1e-10


def test_hold_is_unstable_open_loop_with_the_default_torso(brace, torso):
    q = _target()
    growth = float(jb.open_loop_growth_rate(brace, torso, q, _hold(brace, torso, q)))
    assert 5.0 < growth < 50.0, growth  # 10.0 1/s: an error doubles every ~70 ms


def test_hold_forces_keep_the_pose_when_started_there(brace, torso):
    # Round-off grows at ~10 1/s: from 1e-16 it stays below 1e-9 m for the first 0.6 s.
    q = _target()
    tau = _hold(brace, torso, q)
    states = jb.rollout(brace, torso, jb.State(q, jnp.zeros(18)), jnp.tile(tau, (N_STEPS, 1)), DT, "rk4")
    err = np.abs(np.asarray(states.q) - np.asarray(q)).max(axis=1)
    assert err[:600].max() < 1e-9
    assert err[-1] > 10 * err[:600].max()  # and the error does grow: the instability is real


def test_hold_forces_bring_the_brace_to_the_pose_when_stable(brace, torso):
    stiff = torso._replace(stiffness=torso.stiffness.at[:, 3:].set(150.0))
    q = _target()
    tau = _hold(brace, stiff, q)
    assert float(jb.open_loop_growth_rate(brace, stiff, q, tau)) < 0
    states = jb.rollout(brace, stiff, jb.State(jnp.zeros(18), jnp.zeros(18)),
                        jnp.tile(tau, (N_STEPS, 1)), DT, "rk4")
    err = (np.asarray(states.q[-1]) - np.asarray(q)).reshape(3, 6)
    assert np.abs(err[:, :3]).max() < 1e-6  # translations within 1 um after 2 s
    assert np.abs(err[:, 3:]).max() < 1e-5
