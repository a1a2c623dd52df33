"""MJX under jit against jb.rollout, the batched MJX rollout, and MuJoCo as a closed-loop plant."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxbrace as jb
from jaxbrace import twin

DT = 1e-3


@pytest.fixture(scope="module")
def models():
    brace = twin.massless_limbs(jb.load_config())
    torso = jb.load_torso()._replace(mass=jnp.zeros((3, 6)))
    return brace, torso


def _initial(seed):
    rng = np.random.default_rng(seed)
    return jb.State(jnp.asarray(rng.normal(size=18) * 1e-3), jnp.asarray(rng.normal(size=18) * 0.05))


@pytest.mark.slow  # 22 s on 2 cores; the default suite keeps the MuJoCo C closed-loop comparison (test_twin_npic_closed_loop)
def test_mjx_jit_rollout_matches_jax_1s(models):
    brace, torso = models
    s0, n = _initial(10), 1000
    taus = jnp.asarray(8.0 + 3.0 * np.sin(np.linspace(0, 20, n))[:, None] * np.ones(18))
    m = twin.mjx_model(brace, None, DT)
    got = jax.jit(lambda s, u: twin.mjx_rollout(m, brace, torso, s, u))(s0, taus)
    ref = jb.rollout(brace, torso, s0, taus, DT)
    # RK4 in a rotation chart, as MuJoCo C 4 (mujoco-mjx's own RK4 is second order in the
    # rotations and was ~1e-8 off here)
    assert np.max(np.abs(got.q - ref.q)) < 1e-10
    assert np.max(np.abs(got.qd - ref.qd)) < 1e-9


@pytest.mark.slow
def test_mjx_batched_rollout(models):
    """vmap over torso stiffness: each batch member equals its own unbatched rollout."""
    brace, torso = models
    s0, n = _initial(11), 200
    taus = jnp.zeros((n, 18))
    m = twin.mjx_model(brace, None, DT)
    k = jnp.stack([torso.stiffness * f for f in (0.5, 1.0, 2.0)])
    out = twin.mjx_batched_rollout(m, brace, torso, k, s0, taus)
    assert out.q.shape == (3, n + 1, 18)
    ref = jb.rollout(brace, torso._replace(stiffness=k[2]), s0, taus, DT)
    assert np.max(np.abs(out.q[2] - ref.q)) < 1e-8
    assert np.max(np.abs(out.q[0] - out.q[2])) > 1e-4  # stiffness matters


def _pd_setup(brace):
    target = jnp.tile(jnp.asarray([-12e-3, 0, 0, 0, 0, 0]), 3)
    return target, twin.leg_pd_policy(brace, target, move_duration=0.8)


def test_closed_loop_pd_mujoco_plant_1s(models):
    """A JAX policy on MuJoCo C (the plant), 1 s of a cubic move. Cheap equivalent of running
    the same loop on jb: jb.rollout under the forces MuJoCo's loop applied reproduces its
    states, and the policy on those states reproduces the forces, so both loops coincide."""
    brace, torso = models
    target, policy = _pd_setup(brace)
    s0, n = jb.State(jnp.zeros(18), jnp.zeros(18)), 1000
    got, tau_mj = twin.mujoco_closed_loop(brace, torso, policy, s0, n, DT)
    assert got.q[-1, 0] < -2e-3  # it moved (the PD is soft in x against the torso spring)
    ref = jb.rollout(brace, torso, s0, jnp.asarray(tau_mj), DT)
    assert np.max(np.abs(got.q - ref.q)) < 1e-8
    assert np.max(np.abs(got.qd - ref.qd)) < 1e-7
    tau_ref = np.stack([policy(ref.q[i], ref.qd[i], i * DT) for i in range(0, n, 10)])
    assert np.max(np.abs(tau_ref - tau_mj[::10])) < 1e-6 * np.max(np.abs(tau_mj))


def test_closed_loop_stateful_policy(models):
    """An optax-style stateful controller (here PD plus a step counter) gets the same plant."""
    brace, torso = models
    _, policy = _pd_setup(brace)
    s0, n = jb.State(jnp.zeros(18), jnp.zeros(18)), 50
    plain, tau_plain = twin.mujoco_closed_loop(brace, torso, policy, s0, n, DT)
    stateful = lambda q, qd, t, count: (policy(q, qd, t), count + 1)
    got, tau, count = twin.mujoco_closed_loop(brace, torso, stateful, s0, n, DT, policy_state=0)
    assert count == n
    np.testing.assert_array_equal(got.q, plain.q)
    np.testing.assert_array_equal(tau, tau_plain)


@pytest.mark.slow
def test_closed_loop_pd_both_plants(models):
    """The full check: the same sampled loop run on jb.step and on MuJoCo C."""
    brace, torso = models
    _, policy = _pd_setup(brace)
    s0, n = jb.State(jnp.zeros(18), jnp.zeros(18)), 1000
    got, tau_mj = twin.mujoco_closed_loop(brace, torso, policy, s0, n, DT)
    ref, tau_jb = twin.jax_closed_loop(brace, torso, policy, s0, n, DT)
    assert np.max(np.abs(got.q - ref.q)) < 1e-8
    assert np.max(np.abs(tau_mj - tau_jb)) < 1e-6 * np.max(np.abs(tau_jb))


def test_batched_rollout_rejects_bad_shape(models):
    brace, torso = models
    with pytest.raises(ValueError, match="stiffness"):
        twin.mjx_batched_rollout(None, brace, torso, jnp.zeros((3, 6)), _initial(0), jnp.zeros((2, 18)))
