"""The rigid-limb twin (cylinder and piston bodies, connect constraints) against the JAX
model with limb masses, and the MJX stage RK4 against MuJoCo C's RK4."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import jaxbrace as jb
from jaxbrace import twin


@pytest.fixture(scope="module")
def setup():
    full, torso = jb.load_config(), jb.load_torso()
    zero = torso._replace(mass=jnp.zeros((3, 6)), stiffness=jnp.zeros((3, 6)), damping=jnp.zeros((3, 6)))
    return full, torso, zero


def _state(rng):
    q = rng.normal(size=18) * np.tile([5e-3] * 3 + [3e-2] * 3, 3)
    qd = rng.normal(size=18) * np.tile([0.05] * 3 + [0.5] * 3, 3)
    return q, qd, rng.normal(size=18) * 20.0


def test_rigid_limb_accelerations_match_jax_limb_model(setup):
    """Error = (1 - d)/d x const (soft constraints); extrapolated to d -> 1 it is ~1e-7,
    while the massless-leg model is off by ~20 %. The set state satisfies the constraints."""
    full, _, zero = setup
    rng = np.random.default_rng(0)
    q, qd, tau = _state(rng)
    fd = jax.jit(jb.forward_dynamics)
    ref = np.asarray(fd(full, zero, q, qd, tau))
    massless = np.asarray(fd(twin.massless_limbs(full), zero, q, qd, tau))
    out = {}
    for d in (0.999, 0.9999):
        qdd, (pos, vel) = twin.rigid_limb_forward_dynamics(twin.RigidLimbModel(full, impedance=d), q, qd, tau)
        assert pos < 1e-14 and vel < 1e-13
        out[d] = qdd
        eps = (1 - d) / d
        rel = np.abs(qdd - ref).max() / np.abs(ref).max()
        assert 0.1 * eps < rel < 3 * eps, (d, rel)
    e1, e2 = (1 - 0.999) / 0.999, (1 - 0.9999) / 0.9999
    ext = (e1 * out[0.9999] - e2 * out[0.999]) / (e1 - e2)
    assert np.abs(ext - ref).max() < 1e-6 * np.abs(ref).max()
    assert np.abs(out[0.9999] - massless).max() > 0.05 * np.abs(ref).max()


@pytest.mark.slow
def test_rigid_limb_free_motion_matches_jax(setup):
    """0.2 s of free motion (gravity, torso spring-damper): agreement to ~1e-11 m, far
    below the limb effect; constraint drift small."""
    full, torso, _ = setup
    torso0 = torso._replace(mass=jnp.zeros((3, 6)))
    rng = np.random.default_rng(1)
    s0 = jb.State(jnp.asarray(rng.normal(size=18) * 1e-3), jnp.asarray(rng.normal(size=18) * 0.05))
    taus = np.zeros((200, 18))
    got, diag = twin.rigid_limb_rollout(twin.RigidLimbModel(full), torso0, s0, taus)
    ref = np.asarray(jb.rollout(full, torso0, s0, jnp.asarray(taus), 1e-3).q)
    ml = np.asarray(jb.rollout(twin.massless_limbs(full), torso0, s0, jnp.asarray(taus), 1e-3).q)
    err, limb = np.abs(got.q - ref).max(), np.abs(ml - ref).max()
    assert err < 1e-9 and err < 1e-4 * limb, (err, limb)
    assert diag["violation_pos"].max() < 1e-7 and diag["spin"].max() < 1e-6


@pytest.mark.slow
def test_mjx_stage_step_equals_mujoco_rk4(setup):
    """The MJX twin's stage RK4 (rotation chart) equals mj_step + mjcb_passive per step at
    a state rotating at ~0.5 rad/s (mujoco-mjx's own RK4 is off by ~1e-8 there)."""
    from mujoco import mjx

    full, torso, _ = setup
    brace = twin.massless_limbs(full)
    torso0 = torso._replace(mass=jnp.zeros((3, 6)))
    q, qd, tau = _state(np.random.default_rng(2))
    m = twin.build_model(brace, timestep=1e-3, integrator="RK4")
    d = mujoco.MjData(m)
    twin.set_state(brace, d, q, qd)
    d.ctrl[:] = tau
    mm = mjx.put_model(m)
    dj = mjx.make_data(mm).replace(qpos=jnp.asarray(d.qpos), qvel=jnp.asarray(d.qvel))
    with twin.TorsoCallback(brace, torso0):
        mujoco.mj_step(m, d)
    ours = twin.mjx_step(mm, dj, brace, torso0, jnp.asarray(tau))
    assert np.abs(np.asarray(ours.qpos) - d.qpos).max() < 1e-13
    assert np.abs(np.asarray(ours.qvel) - d.qvel).max() < 1e-12


def test_the_torso_callback_adds_the_unpacked_wrench_bit_for_bit(setup):
    """TorsoCallback packs the brace and torso into one buffer and evaluates the wrench as one
    XLA CPU function: the same generalised force as the plain jitted wrench, bit for bit."""
    from jaxbrace.twin.simulate import _torso_qfrc

    full, torso, _ = setup
    brace = twin.massless_limbs(full)
    m = twin.build_model(brace, timestep=1e-3, integrator="RK4")
    d = mujoco.MjData(m)
    callback = twin.TorsoCallback(brace, torso)
    for seed in range(3):
        q, qd, _ = _state(np.random.default_rng(seed))
        twin.set_state(brace, d, q, qd)
        d.qfrc_passive[:] = 0.0
        callback(m, d)
        want = np.asarray(_torso_qfrc(brace, torso, d.qpos[:21], d.qvel[:18]))
        assert np.any(want != 0.0)
        np.testing.assert_array_equal(d.qfrc_passive[:18], want)
