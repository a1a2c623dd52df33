"""Closed-loop behaviour of IDC, PIC and NPIC on the full 18-DOF model."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxbrace as jb

# One short scenario for every test here: compiled once per controller kind.
BASE = jb.Scenario(n_steps=2000, dt=1e-3, integrator="semi_implicit_euler")


@pytest.fixture(scope="module")
def params():
    p = jb.load_params()
    return p._replace(reference=p.reference._replace(move_duration=jnp.asarray(0.5)))


def _with_gains(params, k):
    return params._replace(controller=jb.with_npic_gains(params.controller, k))


def test_pic_steady_state_matches_closed_form_under_vmap_over_stiffness(params):
    """Stiff inner loop: K_d e = F_e = K_T x, so x / x_d = K_d / (K_d + K_T) at steady state."""
    stiffness = jnp.array([2000.0, 2758.34, 3500.0])

    def run(k_t):
        torso = params.torso._replace(stiffness=params.torso.stiffness.at[:, 0].set(k_t))
        traj, metrics = jb.simulate(params._replace(torso=torso), BASE._replace(controller="pic"))
        return traj.x[-1], metrics.status

    x_final, status = jax.jit(jax.vmap(run))(stiffness)
    assert x_final.shape == (3, 3) and status.shape == (3,)
    assert np.all(np.asarray(status) == jb.STATUS_OK)
    k_d = float(params.controller.desired_stiffness[0])
    expected = -0.012 * k_d / (k_d + np.asarray(stiffness))
    np.testing.assert_allclose(np.asarray(x_final), np.tile(expected[:, None], (1, 3)), rtol=2e-3)


def test_npic_with_zero_gains_is_pic(params):
    pic, m_pic = jb.simulate(params, BASE._replace(controller="pic"))
    npic, m_npic = jb.simulate(_with_gains(params, 0.0), BASE._replace(controller="npic"))
    np.testing.assert_allclose(npic.x, pic.x, rtol=0, atol=1e-15)
    # same arithmetic up to the order of a few floating-point additions
    np.testing.assert_allclose(npic.theta_hat, pic.theta_hat, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(m_npic.position_mpe, m_pic.position_mpe, rtol=1e-13)


def test_pic_estimates_converge_to_the_desired_impedance(params):
    _, m = jb.simulate(params, BASE._replace(controller="pic"))
    # With a stiff inner loop x ~ x_v, so the measured force obeys the desired impedance.
    np.testing.assert_allclose(m.stiffness_final, params.controller.desired_stiffness, rtol=1e-3)
    np.testing.assert_allclose(m.damping_final, params.controller.desired_damping, rtol=1e-2)


def test_idc_error_follows_the_dynamics_its_gains_imply(params):
    """e'' + K_d e' + K_p e = 0 from a 2 mm offset of ring B in x (K_p = 1000, K_d = 10)."""
    offset = np.zeros(18)
    offset[0] = 0.002
    scenario = BASE._replace(controller="idc", n_steps=1000)
    reference = jb.make_reference(jnp.zeros(18), 0.5, offset)
    traj, m = jb.simulate(params._replace(reference=reference), scenario)
    t = np.asarray(traj.t)
    kp, kd = 1000.0, 10.0
    sigma, wd = kd / 2, np.sqrt(kp - kd**2 / 4)
    expected = 0.002 * np.exp(-sigma * t) * (np.cos(wd * t) + sigma / wd * np.sin(wd * t))
    x = np.asarray(traj.x)[:, 0]
    # semi-implicit Euler at 1 kHz on a 31 rad/s mode: a few percent of the offset
    assert np.abs(x - expected).max() < 0.05 * 0.002
    assert np.abs(x[-1]) < 5e-5  # decayed by e^-5 after 1 s
    # the other rings, never disturbed, stay put
    assert np.abs(np.asarray(traj.x)[:, 1:]).max() < 1e-5


def test_idc_tracks_the_cubic_with_an_exact_model(params):
    _, m = jb.simulate(params, BASE._replace(controller="idc"))
    assert np.all(np.asarray(m.position_mpe) < 0.05)
    assert int(m.status) == jb.STATUS_OK


def test_diverging_run_is_reported_and_stays_finite(params):
    _, m = jb.simulate(_with_gains(params, 400.0), BASE._replace(controller="npic"))
    assert int(m.status) == jb.STATUS_DIVERGED
    assert all(np.all(np.isfinite(np.asarray(x))) for x in m)


def test_actuator_force_limit_is_reported(params):
    brace = params.brace._replace(max_force=jnp.full(18, 5.0))
    _, m = jb.simulate(params._replace(brace=brace), BASE._replace(controller="pic"))
    assert int(m.status) == jb.STATUS_LIMIT


def test_force_tracking_removes_the_steady_state_position_error(params):
    _, m = jb.simulate(params, BASE._replace(controller="pic_force"))
    np.testing.assert_allclose(m.final_force, 33.1, rtol=2e-3)
    assert np.all(np.asarray(m.position_final_error_pct) < 0.5)


@pytest.mark.slow  # the same claim at a shorter horizon: test_tuning_model.py (rev mode vs FD)
def test_gradient_wrt_npic_gains_matches_central_differences(params):
    scenario = BASE._replace(controller="npic")

    def loss(k):
        p = params._replace(controller=params.controller._replace(k1=k, k2=k, k3=k))
        _, m = jb.simulate(p, scenario)
        return jnp.mean(m.position_mpe) + jnp.mean(m.damping_mpe) + jnp.mean(m.stiffness_mpe)

    k0 = jnp.array([-0.6, -0.3, -0.2])
    grad = np.asarray(jax.jit(jax.grad(loss))(k0))
    h = 1e-4
    fd = np.array([(loss(k0.at[i].add(h)) - loss(k0.at[i].add(-h))) / (2 * h) for i in range(3)])
    assert np.abs(grad).max() > 1e-3
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-8)


def test_checkpointed_rollout_computes_the_same_trajectory(params, rollout_at_noise_block):
    """Scenario.remat (checkpoints; contraction and factor derivatives, for reverse mode)
    changes how the rollout is differentiated, not what it computes: bit for bit, at the
    same noise block (a checkpointed rollout draws its noise in blocks of at most 100
    periods, a plain one of 500; under the test suite's compiler settings the block alone
    moves the last bits: tests/test_sensors.py). Its gradients: tests/test_tuning_model.py
    (rev against fwd mode and differences, slow)."""
    from jaxbrace._simulate import NOISE_BLOCK_MAX_REMAT

    scenario = BASE._replace(controller="npic", n_steps=300)
    plain, checkpointed = (rollout_at_noise_block(params, scenario._replace(remat=remat), NOISE_BLOCK_MAX_REMAT)
                           for remat in (False, True))
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(checkpointed)):
        np.testing.assert_array_equal(a, b)


def test_bad_scenario_is_rejected(params):
    with pytest.raises(ValueError, match="controller"):
        jb.simulate(params, BASE._replace(controller="fic"))


def test_measurement_noise_and_filter(params):
    """Noise is reproducible from the seed; the low-pass filter removes most of it."""
    scenario = BASE._replace(controller="pic")
    # noise on the x forces only, as a force sensor whose torque channels are not used
    std = jnp.zeros(18).at[jnp.asarray(jb.X_INDICES)].set(2.0)

    def with_wrench(**kw):
        return params._replace(sensors=params.sensors._replace(wrench=params.sensors.wrench._replace(**kw)))

    noisy, m_noisy = jb.simulate(with_wrench(noise_std=std), scenario)
    again, _ = jb.simulate(with_wrench(noise_std=std), scenario)
    np.testing.assert_array_equal(noisy.force, again.force)
    clean, m_clean = jb.simulate(params, scenario)
    alpha = jnp.asarray(jb.lowpass_alpha(20.0, scenario.dt))  # 20 Hz cutoff
    filtered, _ = jb.simulate(with_wrench(noise_std=std, filter_alpha=alpha), scenario)
    raw_noise = np.std(np.asarray(noisy.force - clean.force))
    filtered_noise = np.std(np.asarray(filtered.force - clean.force))
    assert raw_noise > 1.0 and filtered_noise < 0.5 * raw_noise
    assert int(m_noisy.status) == jb.STATUS_OK
