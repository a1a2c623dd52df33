"""The RLS impedance estimator on synthetic data."""

import jax
import jax.numpy as jnp
import numpy as np

import jaxbrace as jb

TRUE = np.array([[50.0, 500.0, 3500.0], [20.0, 100.0, 2758.34], [5.0, 50.0, 1000.0]])


def _params(forgetting, cov0=(1e4, 1e6, 1e8), factor=1.0):
    cov0 = jnp.tile(jnp.asarray(cov0), (3, 1))
    return jb.RLSParams(
        forgetting=jnp.asarray(forgetting),
        theta0=jnp.zeros((3, 3)),
        covariance0=cov0,
        covariance_max_trace=factor * jnp.sum(cov0, axis=-1),
    )


def _run(params, phis, forces, state=None):
    def body(state, inputs):
        state = jb.rls_update(params, state, *inputs)
        return state, state.theta

    return jax.lax.scan(body, jb.rls_init(params) if state is None else state, (phis, forces))


def _excitation(rng, n):
    t = np.arange(n) * 1e-3
    e = 0.01 * np.sin(2 * np.pi * 1.3 * t)[:, None] * np.ones(3) + 1e-3 * rng.normal(size=(n, 3))
    e_dot = 0.01 * 2 * np.pi * 1.3 * np.cos(2 * np.pi * 1.3 * t)[:, None] * np.ones(3)
    e_ddot = 0.3 * np.sin(2 * np.pi * 7 * t)[:, None] + 0.05 * rng.normal(size=(n, 3))
    return np.stack([e_ddot, e_dot, e], axis=-1)


def test_recovers_known_parameters_without_forgetting(rng):
    phis = _excitation(rng, 3000)
    forces = np.einsum("nri,ri->nr", phis, TRUE)
    state, _ = _run(_params(1.0), jnp.asarray(phis), jnp.asarray(forces))
    np.testing.assert_allclose(state.theta, TRUE, rtol=1e-6)


def test_recovers_known_parameters_with_forgetting_and_noise(rng):
    phis = _excitation(rng, 3000)
    forces = np.einsum("nri,ri->nr", phis, TRUE) + 0.01 * rng.normal(size=(3000, 3))
    state, _ = _run(_params(0.995), jnp.asarray(phis), jnp.asarray(forces))
    np.testing.assert_allclose(state.theta, TRUE, rtol=2e-2)


def test_forgetting_tracks_a_parameter_change(rng):
    phis = _excitation(rng, 4000)
    changed = TRUE * np.array([1.0, 1.0, 1.5])
    forces = np.concatenate([np.einsum("nri,ri->nr", phis[:2000], TRUE),
                             np.einsum("nri,ri->nr", phis[2000:], changed)])
    with_forgetting, _ = _run(_params(0.99), jnp.asarray(phis), jnp.asarray(forces))
    without, _ = _run(_params(1.0), jnp.asarray(phis), jnp.asarray(forces))
    err_with = np.abs(np.asarray(with_forgetting.theta)[:, 2] / changed[:, 2] - 1).max()
    err_without = np.abs(np.asarray(without.theta)[:, 2] / changed[:, 2] - 1).max()
    assert err_with < 1e-3 < err_without


def test_long_unexcited_stretch_does_not_blow_up_the_covariance(rng):
    params = _params(0.999)
    phis = _excitation(rng, 2000)
    forces = np.einsum("nri,ri->nr", phis, TRUE)
    state, _ = _run(params, jnp.asarray(phis), jnp.asarray(forces))
    # 100 000 steps (100 s at 1 kHz) of no excitation: lambda^-k alone would be e^100.
    quiet, _ = _run(params, jnp.zeros((100_000, 3, 3)), jnp.zeros((100_000, 3)), state)
    trace = np.trace(np.asarray(quiet.covariance), axis1=-2, axis2=-1)
    assert np.all(np.isfinite(trace))
    assert np.all(trace <= np.asarray(params.covariance_max_trace) * (1 + 1e-12))
    np.testing.assert_allclose(quiet.theta, state.theta)  # no information, no change
    cov = np.asarray(quiet.covariance)
    np.testing.assert_allclose(cov, np.swapaxes(cov, -1, -2))
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    # and it still learns after the quiet stretch
    back, _ = _run(params, jnp.asarray(phis), jnp.asarray(forces * 1.2), quiet)
    np.testing.assert_allclose(back.theta, TRUE * 1.2, rtol=1e-3)


def test_without_the_bound_the_covariance_winds_up(rng):
    params = _params(0.999, factor=1e300)
    quiet, _ = _run(params, jnp.zeros((20_000, 3, 3)), jnp.zeros((20_000, 3)))
    trace = np.trace(np.asarray(quiet.covariance), axis1=-2, axis2=-1)
    assert np.all(trace > 1e8 * np.asarray(jnp.sum(params.covariance0, -1)))  # e^20 growth
