"""Per-patient gradient tuning of the impedance and the feedforward (jb.tune_feedforward) on
the identified torso: a short move of the nominal patient, noise-free sensors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxbrace as jb

N_STEPS = 250  # 0.15 s move + 0.1 s hold
MOVE_S = 0.15
LIMIT_KPA = 112.0


@pytest.fixture(scope="module")
def case():
    params, scenario, _ = jb.load_setup()
    disp = np.zeros(18)
    disp[list(jb.X_INDICES)] = -0.004
    true = jnp.stack([params.torso.mass[:, 0], params.torso.damping[:, 0], params.torso.stiffness[:, 0]], -1)
    theta_hat = true * jnp.array([1.0, 1.02, 0.99])  # an identified torso, a little off
    p = params._replace(reference=jb.make_reference(disp, MOVE_S),
                        controller=params.controller._replace(feedforward=theta_hat))
    sc = scenario._replace(controller="pic_feedforward", n_steps=N_STEPS, remat=True)
    targets = jb.TuningTargets(jnp.asarray(0.04 * 0.004), jnp.asarray(LIMIT_KPA))
    hold_from = int(round(MOVE_S / sc.dt))
    loss = jax.jit(lambda u: jb.tuning_loss(u, p, sc, theta_hat, targets, 50, hold_from))  # slow test only
    return p, sc, theta_hat, targets, hold_from, loss


def test_tuned_controller_and_identified_model_apply_the_factors():
    """The pure parts (no rollout): factors on the impedance and the feedforward; the model
    torso is the identified one with M, C clipped at 0."""
    params, _, _ = jb.load_setup()
    theta_hat = jnp.array([[-0.1, 90.0, 2500.0], [0.6, 110.0, 2900.0], [0.5, 100.0, 2758.34]])
    u = jnp.asarray(np.random.default_rng(2).normal(size=(3, 6))) * 0.1
    c = jb.tuned_controller(params.controller, theta_hat, u)
    np.testing.assert_allclose(c.desired_mass, params.controller.desired_mass * np.exp(u[:, 0]), rtol=1e-14)
    np.testing.assert_allclose(c.desired_damping, params.controller.desired_damping * np.exp(u[:, 1]), rtol=1e-14)
    np.testing.assert_allclose(c.feedforward, theta_hat * np.exp(u[:, 3:]), rtol=1e-14)
    assert jb.tuned_controller(params.controller, theta_hat, jnp.zeros((3, 6))).feedforward is not None
    model = jb.identified_model(params, theta_hat)
    np.testing.assert_array_equal(model.torso.mass[:, 0], [0.0, 0.6, 0.5])
    np.testing.assert_array_equal(model.torso.stiffness[:, 0], theta_hat[:, 2])
    np.testing.assert_array_equal(model.torso.stiffness[:, 1:], params.torso.stiffness[:, 1:])


@pytest.mark.slow  # ~45 s on 2 cores: the compile of the reverse-mode closed loop is ~20 s alone
def test_tuning_gradient_matches_finite_differences_and_a_few_steps_lower_the_loss(case):
    """One compiled value_and_grad (the reverse-mode rollout is the cost): its directional
    derivative against central differences, then three Adam steps of the tuning (as in
    `jb.tune_feedforward`) lower the loss and keep the pad pressure under the limit."""
    import optax

    p, sc, theta_hat, targets, hold_from, loss = case
    def with_terms(v):
        terms = jb.tuning_terms(v, p, sc, theta_hat, targets, 50, hold_from)
        return terms["loss"], terms
    vg = jax.jit(jax.value_and_grad(with_terms, has_aux=True))
    u = jnp.asarray(np.random.default_rng(0).normal(size=(3, 6))) * 0.05
    _, g = vg(u)
    d = jnp.asarray(np.random.default_rng(1).normal(size=(3, 6)))
    h = 1e-4
    fd = (vg(u + h * d)[0][0] - vg(u - h * d)[0][0]) / (2 * h)
    np.testing.assert_allclose(jnp.sum(g * d), fd, rtol=1e-5)

    u = jnp.zeros((3, 6))
    opt = optax.adam(0.01)
    state = opt.init(u)
    values, peaks = [], []
    with jax.numpy_dtype_promotion("standard"):
        for _ in range(4):
            (val, terms), g = vg(u)
            values.append(float(val))
            peaks.append(float(terms["peak_pressure_kpa"]))
            upd, state = opt.update(g, state, u)
            u = optax.apply_updates(u, upd)
    assert values[0] > 0 and min(values[1:]) < values[0], values
    assert max(peaks) < LIMIT_KPA, peaks


@pytest.mark.slow  # its own compile of the scan of Adam steps (~30 s)
def test_tune_feedforward_lowers_the_loss_under_the_pressure_limit(case):
    p, sc, theta_hat, targets, hold_from, loss = case
    res = jax.jit(lambda: jb.tune_feedforward(p, sc, theta_hat, targets, 50, hold_from, iters=4,
                                              learning_rate=0.01))()
    assert float(res.loss_final) < float(res.loss_initial), (res.loss_initial, res.history)
    np.testing.assert_allclose(res.loss_initial, loss(jnp.zeros((3, 6))), rtol=1e-12)
    terms = jb.tuning_terms(res.u, p, sc, theta_hat, targets, 50, hold_from)
    assert float(terms["peak_pressure_kpa"]) < LIMIT_KPA
    np.testing.assert_allclose(res.controller.desired_stiffness,
                               p.controller.desired_stiffness * np.exp(res.u[:, 2]), rtol=1e-12)
