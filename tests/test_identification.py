"""Patient identification: each estimator on a calibration record of the analytic torso."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxbrace as jb

N_STEPS = 300
# jitted (as the patient jobs call it, inside their batches): eagerly each of its ~50
# operations would be compiled and dispatched on its own
_least_squares = jax.jit(jb.identify_least_squares, static_argnames=("offset",))


def _reference(amplitude=0.016, duration=0.15):
    disp = np.zeros(18)
    disp[list(jb.X_INDICES)] = -amplitude
    return jb.make_reference(disp, duration)


@pytest.fixture(scope="module")
def calibration():
    """A noise-free IDC calibration of the nominal patient with distinct per-ring torsos."""
    params, scenario, _ = jb.load_setup()
    torso = params.torso
    torso = jb.with_torso_x(torso, jnp.array([[0.5, 100.0, 2758.34], [0.7, 80.0, 3100.0],
                                              [0.4, 130.0, 2400.0]]))
    p = params._replace(torso=torso, reference=_reference())
    sc = scenario._replace(controller="idc", n_steps=N_STEPS, record_full=True)
    traj, _ = jb.simulate(p, sc)
    return p, sc, jb.calibration_record(traj, sc.dt)


def _true(torso):
    return np.stack([torso.mass[:, 0], torso.damping[:, 0], torso.stiffness[:, 0]], -1)


def test_least_squares_recovers_noise_free_parameters(calibration):
    p, _, rec = calibration
    ident = _least_squares(rec)
    np.testing.assert_allclose(ident.theta, _true(p.torso), rtol=1e-6)
    with_offset = _least_squares(rec, offset=True)
    np.testing.assert_allclose(with_offset.theta, _true(p.torso), rtol=1e-6)
    assert np.all(np.abs(with_offset.offset) < 1e-6)


def test_fisher_standard_errors_scale_with_the_noise_and_flag_the_mass(calibration):
    _, _, rec = calibration
    a = _least_squares(rec, noise_std=1.0)
    b = _least_squares(rec, noise_std=4.0)
    np.testing.assert_allclose(b.stderr, 4 * a.stderr, rtol=1e-12)
    np.testing.assert_allclose(np.diagonal(a.correlation, axis1=-2, axis2=-1), 1.0, rtol=1e-9)
    assert np.all(np.asarray(a.condition) >= 1.0)
    assert np.all(a.identifiable[:, 2])  # K from a 16 mm move at 1 N
    # a 100x smaller move: 100x the standard errors, and at 50 N of noise M is not identifiable
    small = rec._replace(q=rec.q * 0.01, qd=rec.qd * 0.01, force=rec.force * 0.01)
    np.testing.assert_allclose(_least_squares(small, noise_std=1.0).stderr, 100 * a.stderr,
                               rtol=1e-6)
    assert not np.any(_least_squares(rec, noise_std=50.0).identifiable[:, 0])


def test_online_torso_rls_recovers_noise_free_parameters(calibration):
    p, _, rec = calibration
    params = jb.RLSParams(jnp.asarray(1.0), jnp.tile(jnp.array([0.5, 100.0, 2758.34]), (3, 1)),
                          jnp.tile(jnp.array([1e6, 1e10, 1e14]), (3, 1)), jnp.full(3, 1e300))
    ident = jb.identify_rls(rec, params)
    np.testing.assert_allclose(ident.theta, _true(p.torso), rtol=1e-6)


@pytest.mark.slow
def test_eq40_wrench_is_the_torso_force_of_each_period(calibration):
    p, _, rec = calibration
    w = np.asarray(jb.eq40_wrench(p.brace, rec))
    qdd = (rec.qd[1:] - rec.qd[:-1]) / rec.dt
    model = jax.vmap(lambda a, b, c: jb.torso_wrench(p.torso, a, b, c))(rec.q[:-1], rec.qd[:-1], qdd)
    np.testing.assert_allclose(w, model, atol=1e-8)
    # the straight line of the paper's route ignores C x': a fast move biases its K^
    e40 = jb.identify_eq40(rec, p.brace)
    assert np.all(np.isnan(e40.theta[:, :2]))
    assert np.all(np.abs(e40.theta[:, 2] / _true(p.torso)[:, 2] - 1) > 0.01)


def _short_output_error_loss(calibration, n_steps):
    """The output-error loss on the first n_steps of the calibration record, with the
    population torso as the known part, and a point 3 % off the true parameters."""
    p, sc, rec = calibration
    rec = jax.tree.map(lambda a: a[:n_steps] if jnp.ndim(a) else a, rec)
    known, short = p._replace(torso=jb.load_torso()), sc._replace(n_steps=n_steps)
    return (lambda th: jb.output_error_loss(th, rec, known, short)), jnp.asarray(_true(p.torso)) * 1.03


@pytest.mark.slow  # ~14 s of compile (the jvp of the closed-loop rollout)
def test_output_error_loss_derivative_matches_finite_differences(calibration):
    loss, theta = _short_output_error_loss(calibration, 40)
    direction = jnp.asarray(np.random.default_rng(0).normal(size=(3, 3))) * jnp.array([0.05, 5.0, 50.0])
    _, jvp = jax.jvp(loss, (theta,), (direction,))
    h = 1e-4
    fd = (loss(theta + h * direction) - loss(theta - h * direction)) / (2 * h)
    np.testing.assert_allclose(jvp, fd, rtol=1e-5)


@pytest.mark.slow
def test_output_error_gradient_matches_finite_differences_reverse_mode(calibration):
    loss, theta = _short_output_error_loss(calibration, 60)
    g = jax.grad(loss)(theta)
    h = jnp.array([1e-5, 1e-3, 1e-2])
    for r in range(3):
        for j in range(3):
            e = jnp.zeros((3, 3)).at[r, j].set(h[j])
            fd = (loss(theta + e) - loss(theta - e)) / (2 * h[j])
            np.testing.assert_allclose(g[r, j], fd, rtol=1e-4, atol=1e-12)


@pytest.mark.slow
def test_output_error_recovers_noise_free_stiffness(calibration):
    p, sc, rec = calibration
    known = p._replace(torso=jb.load_torso())
    start = jnp.asarray(_true(p.torso)) * jnp.array([1.0, 1.05, 1.05])
    ident = jb.identify_output_error(rec, known, sc, start, max_iters=15, method="lbfgs")
    np.testing.assert_allclose(ident.theta[:, 2], _true(p.torso)[:, 2], rtol=1e-4)


@pytest.mark.slow  # ~95 s on 2 loaded cores (the fixture and the jacfwd compile)
def test_output_error_gauss_newton_recovers_noise_free_parameters(calibration):
    """Levenberg-Marquardt (forward-mode Jacobian): all nine parameters to 1e-6 from 5 %
    off (the mass 20 % off), in 6 Jacobians; the Fisher errors scale with the noise."""
    p, sc, rec = calibration
    sc = sc._replace(n_steps=150)
    rec = jax.tree.map(lambda a: a[:150] if jnp.ndim(a) else a, rec)
    known = p._replace(torso=jb.load_torso())
    start = jnp.asarray(_true(p.torso)) * jnp.array([1.2, 1.05, 0.95])
    ident = jb.identify_output_error(rec, known, sc, start, noise_std=1.0, max_iters=6)
    np.testing.assert_allclose(ident.theta, _true(p.torso), rtol=1e-6)
    assert np.all(ident.identifiable[:, 1:])
    again = jb.identify_output_error(rec, known, sc, start, noise_std=3.0, max_iters=6)
    np.testing.assert_allclose(again.stderr, 3 * ident.stderr, rtol=1e-9)
