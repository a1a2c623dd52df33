"""The MuJoCo twin against the JAX core: conventions, accelerations, open-loop trajectories.

Each check fails on a wrong sign, frame or inertia (see test_wrong_inertia_is_detected).
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import jaxbrace as jb
from jaxbrace import twin

DT, N = 1e-3, 1000  # 1 s; one shape so that jb.rollout compiles once per session
FD = jax.jit(jb.forward_dynamics)


@pytest.fixture(scope="module")
def models():
    brace = twin.massless_limbs(jb.load_config())
    torso = jb.load_torso()
    return brace, torso, torso._replace(mass=jnp.zeros((3, 6)))


def _random_state(rng, rot=3e-2):
    q = rng.normal(size=18) * np.tile([5e-3] * 3 + [rot] * 3, 3)
    qd = rng.normal(size=18) * np.tile([0.05] * 3 + [0.5] * 3, 3)
    return q, qd


def test_conversions_and_free_joint_convention(models):
    """qpos/qvel round trip, and qvel = [world linear, BODY angular] by finite differences."""
    brace, _, _ = models
    # jitted: eagerly each conversion's operations would be compiled and dispatched one by one
    q_to_qpos, qd_to_qvel, qpos_to_q, qvel_to_qd = (
        jax.jit(f) for f in (twin.q_to_qpos, twin.qd_to_qvel, twin.qpos_to_q, twin.qvel_to_qd))
    rng = np.random.default_rng(0)
    m = twin.build_model(brace)
    for _ in range(3):
        q, qd = _random_state(rng, rot=0.3)
        qpos, qvel = np.asarray(q_to_qpos(brace, q)), np.asarray(qd_to_qvel(q, qd))
        np.testing.assert_allclose(qpos_to_q(brace, qpos), q, atol=1e-14)
        np.testing.assert_allclose(qvel_to_qd(q, qvel), qd, atol=1e-13)
        h = 1e-6
        plus, minus = qpos.copy(), qpos.copy()
        mujoco.mj_integratePos(m, plus, qvel, h)
        mujoco.mj_integratePos(m, minus, qvel, -h)
        fd = (np.asarray(qpos_to_q(brace, plus)) - np.asarray(qpos_to_q(brace, minus))) / (2 * h)
        np.testing.assert_allclose(fd, qd, atol=1e-8)


def test_tendon_lengths_are_leg_lengths(models):
    brace, _, _ = models
    m = twin.build_model(brace)
    d = mujoco.MjData(m)
    q, qd = _random_state(np.random.default_rng(1))
    twin.set_state(brace, d, q, qd)
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.ten_length, jax.jit(jb.leg_lengths)(brace, q), atol=1e-15)
    # d length/dt from MuJoCo's tendon Jacobian equals J(q) qd.
    np.testing.assert_allclose(d.ten_velocity, jax.jit(jb.jacobian)(brace, q) @ qd, atol=1e-13)


def test_accelerations_random_states(models):
    """Massless-leg brace, torso spring-damper (no torso mass): equal to ~1e-12 relative."""
    brace, _, torso0 = models
    m = twin.build_model(brace)
    rng = np.random.default_rng(2)
    for _ in range(5):
        q, qd = _random_state(rng)
        tau = rng.normal(size=18) * 20.0
        ours = np.asarray(FD(brace, torso0, q, qd, tau))
        theirs = twin.mujoco_forward_dynamics(m, brace, torso0, q, qd, tau)
        assert np.max(np.abs(theirs - ours)) < 1e-9 * np.max(np.abs(ours))


def test_accelerations_with_torso_mass(models):
    """Torso mass as armature: exact at theta = 0, O(|theta|) velocity terms otherwise."""
    brace, torso, _ = models
    m = twin.build_model(brace, torso)
    rng = np.random.default_rng(3)
    # at |theta| ~ 1e-2 the body-frame armature differs by ~7e-4 relative (rotational M_T 0.011 kg m^2)
    for rot, tol in ((0.0, 1e-9), (1e-2, 2e-3)):
        q, qd = _random_state(rng, rot=rot)
        tau = rng.normal(size=18) * 20.0
        ours = np.asarray(FD(brace, torso, q, qd, tau))
        theirs = twin.mujoco_forward_dynamics(m, brace, torso, q, qd, tau)
        assert np.max(np.abs(theirs - ours)) < tol * np.max(np.abs(ours))


def test_wrong_inertia_is_detected(models):
    """The acceleration check has teeth: swapping two principal inertias is a 1e-2 error."""
    brace, _, torso0 = models
    inertia = np.array(brace.ring_inertia)
    inertia[0] = np.diag(np.diag(inertia[0])[[1, 0, 2]])
    m = twin.build_model(brace._replace(ring_inertia=jnp.asarray(inertia)))
    q, qd = _random_state(np.random.default_rng(4))
    tau = np.random.default_rng(5).normal(size=18) * 20.0
    ours = np.asarray(FD(brace, torso0, q, qd, tau))
    theirs = twin.mujoco_forward_dynamics(m, brace, torso0, q, qd, tau)
    assert np.max(np.abs(theirs - ours)) > 1e-2 * np.max(np.abs(ours))


def _compare(ref, got, q_tol, qd_tol):
    err_q = np.max(np.abs(np.asarray(got.q) - np.asarray(ref.q)))
    err_qd = np.max(np.abs(np.asarray(got.qd) - np.asarray(ref.qd)))
    assert err_q < q_tol and err_qd < qd_tol, (err_q, err_qd)


def _initial(seed=6):
    rng = np.random.default_rng(seed)
    return jb.State(jnp.asarray(rng.normal(size=18) * 1e-3), jnp.asarray(rng.normal(size=18) * 0.05))


def test_free_motion_under_gravity_1s(models):
    """1 s, tau = 0: the rings fall onto the torso springs; MuJoCo RK4 vs jb.rollout RK4."""
    brace, _, torso0 = models
    s0 = _initial()
    taus = np.zeros((N, 18))
    ref = jb.rollout(brace, torso0, s0, jnp.asarray(taus), DT)
    got = twin.mujoco_rollout(brace, torso0, s0, taus, DT)
    assert np.max(np.abs(np.asarray(ref.q)[:, 1])) > 1e-3  # it really moved (m)
    _compare(ref, got, q_tol=1e-10, qd_tol=1e-9)


def _force_history():
    """A recorded-like leg-force history (N, 18): gravity-holding forces plus a chirp."""
    t = np.arange(N) * DT
    rng = np.random.default_rng(7)
    amp, freq = rng.uniform(2, 10, 18), rng.uniform(0.5, 5, 18)
    return 8.0 + amp * np.sin(2 * np.pi * freq * t[:, None] * (1 + t[:, None]))


def test_recorded_force_history_1s(models):
    brace, _, torso0 = models
    s0 = _initial(8)
    taus = _force_history()
    ref = jb.rollout(brace, torso0, s0, jnp.asarray(taus), DT)
    got = twin.mujoco_rollout(brace, torso0, s0, taus, DT)
    _compare(ref, got, q_tol=1e-8, qd_tol=1e-7)  # RK4 O(dt^4) in two coordinate systems


def test_recorded_force_history_with_torso_mass(models):
    """Torso mass as armature. Translational M_T: exact. Rotational M_T (5e-3 kg m^2): the
    body-frame armature differs from diag(M_T) on dtheta/dt by O(|theta|) terms; with
    rotations up to 0.26 rad here the rotation error stays below 1e-3 rad (1e-4 measured).
    """
    brace, torso, _ = models
    s0 = _initial(9)
    taus = _force_history()
    trans_only = torso._replace(mass=torso.mass.at[:, 3:].set(0.0))
    ref = jb.rollout(brace, trans_only, s0, jnp.asarray(taus), DT)
    got = twin.mujoco_rollout(brace, trans_only, s0, taus, DT)
    _compare(ref, got, q_tol=1e-8, qd_tol=1e-7)
    ref = jb.rollout(brace, torso, s0, jnp.asarray(taus), DT)
    got = twin.mujoco_rollout(brace, torso, s0, taus, DT)
    _compare(ref, got, q_tol=1e-3, qd_tol=3e-2)


def test_bad_input_raises(models):
    brace, _, torso0 = models
    with pytest.raises(ValueError, match="taus"):
        twin.mujoco_rollout(brace, torso0, _initial(), np.zeros((5, 17)), DT)
    with pytest.raises(ValueError, match="torso_mode"):
        twin.mujoco_rollout(brace, torso0, _initial(), np.zeros((5, 18)), DT, torso_mode="bad")
    with pytest.raises(ValueError, match="ring_mass"):
        twin.brace_mjcf(brace._replace(ring_mass=jnp.asarray([1.0, 0.0, 1.0])))
