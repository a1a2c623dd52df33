import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_pose
from jax.test_util import check_grads

import jaxbrace as jb

# the model functions as the tests evaluate them, jitted (tests/conftest.py)
mass_matrix, coriolis_forces, gravity_forces, jacobian, leg_lengths, kinetic_energy = (
    jax.jit(f) for f in (jb.mass_matrix, jb.coriolis_forces, jb.gravity_forces, jb.jacobian,
                         jb.leg_lengths, jb.kinetic_energy))


def _state(rng):
    return jnp.asarray(random_pose(rng)), jnp.asarray(rng.normal(size=18) * 0.2)


def test_mass_matrix_symmetric_positive_definite(brace, rng):
    for _ in range(20):
        q, _ = _state(rng)
        m = np.asarray(mass_matrix(brace, q))
        np.testing.assert_allclose(m, m.T, atol=1e-15)
        eig = np.linalg.eigvalsh(m)
        assert eig.min() > 1e-3  # smallest ring inertia is 1.17e-2 kg m^2


def test_mass_matrix_is_hessian_of_kinetic_energy(brace, rng):
    q, qd = _state(rng)
    hess = jax.jit(jax.hessian(jb.kinetic_energy, argnums=2))(brace, q, qd)
    np.testing.assert_allclose(mass_matrix(brace, q), hess, atol=1e-13)


def test_mass_matrix_at_home_contains_ring_masses(brace):
    m = np.asarray(mass_matrix(brace, jnp.zeros(18)))
    for k in range(3):
        ring_mass = float(brace.ring_mass[k])
        # the ring's own mass plus a few grams of limbs
        assert ring_mass < m[6 * k, 6 * k] < ring_mass + 0.05


def test_mdot_minus_2c_is_skew_symmetric(brace, rng):
    @jax.jit
    def mdot_minus_2c(q, qd):
        mdot = jax.jvp(lambda x: jb.mass_matrix(brace, x), (q,), (qd,))[1]
        return mdot - 2 * jb.coriolis_matrix(brace, q, qd)

    for _ in range(3):
        q, qd = _state(rng)
        s = np.asarray(mdot_minus_2c(q, qd))
        np.testing.assert_allclose(s, -s.T, atol=1e-14)
        assert np.abs(s).max() > 1e-6  # non-trivial


@jax.jit
def _euler_lagrange_bias(brace, q, qd):
    """d/dt dT/dqd - dT/dq at qdd = 0, straight from the kinetic energy."""

    def dtdqd(x):
        return jax.grad(jb.kinetic_energy, argnums=2)(brace, x, qd)

    return jax.jvp(dtdqd, (q,), (qd,))[1] - jax.grad(jb.kinetic_energy, argnums=1)(brace, q, qd)


def test_coriolis_routes_agree_with_euler_lagrange(brace, rng):
    coriolis_matrix = jax.jit(jb.coriolis_matrix)
    for _ in range(3):
        q, qd = _state(rng)
        c_fast = coriolis_forces(brace, q, qd)
        c_christoffel = coriolis_matrix(brace, q, qd) @ qd
        lagrange = _euler_lagrange_bias(brace, q, qd)
        scale = np.abs(lagrange).max()
        np.testing.assert_allclose(c_fast, lagrange, atol=1e-12 * max(scale, 1))
        np.testing.assert_allclose(c_christoffel, lagrange, atol=1e-12 * max(scale, 1))


def test_gravity_is_gradient_of_potential(brace, rng):
    q, _ = _state(rng)
    np.testing.assert_allclose(
        gravity_forces(brace, q), jax.jit(jax.grad(jb.potential_energy, argnums=1))(brace, q), atol=1e-13
    )
    g = np.asarray(gravity_forces(brace, jnp.zeros(18)))
    # Each ring carries its weight along +y (gravity along -y), plus limb shares.
    for k in range(3):
        assert g[6 * k + 1] > 9.81 * float(brace.ring_mass[k])


def test_kinetic_energy_of_pure_ring_translation(brace):
    qd = jnp.zeros(18).at[0].set(1.0)
    t = float(kinetic_energy(brace, jnp.zeros(18), qd))
    # Ring B moving at 1 m/s: 1/2 m_B plus limbs of SGP 1 and 2 (a few grams) dragged along.
    assert 0.5 * float(brace.ring_mass[0]) < t < 0.5 * float(brace.ring_mass[0]) + 0.05


def test_inverse_dynamics_inverts_forward_dynamics(brace, torso, rng):
    q, qd = _state(rng)
    tau = jnp.asarray(rng.normal(size=18) * 20)
    qdd = jax.jit(jb.forward_dynamics)(brace, torso, q, qd, tau)
    np.testing.assert_allclose(jax.jit(jb.inverse_dynamics)(brace, torso, q, qd, qdd), tau, rtol=1e-9, atol=1e-9)


def test_check_grads_on_model_functions(brace, rng):
    q, qd = _state(rng)

    lengths = jax.jit(lambda x: jb.leg_lengths(brace, x))
    mass = jax.jit(lambda x: jb.mass_matrix(brace, x))
    check_grads(lengths, (q,), order=2, modes=["fwd", "rev"])
    check_grads(mass, (q,), order=1, modes=["fwd", "rev"])


@pytest.mark.slow
def test_check_grads_on_coriolis_forces(brace, rng):
    q, qd = _state(rng)
    coriolis = jax.jit(lambda x, v: jb.coriolis_forces(brace, x, v))
    check_grads(coriolis, (q, qd), order=1, modes=["fwd", "rev"])


def _rollout_gradient_check(brace, torso, rng, integrator, n_steps, modes):
    q, qd = _state(rng)
    taus = jnp.asarray(rng.normal(size=(n_steps, 18)))

    @jax.jit
    def final_pose(stiffness_scale, tau_scale):
        t = torso._replace(stiffness=torso.stiffness * stiffness_scale)
        states = jb.rollout(brace, t, jb.State(q, qd), taus * tau_scale, 1e-3, integrator)
        return states.q[-1]

    check_grads(final_pose, (1.0, 1.0), order=1, modes=modes)


def test_check_grads_through_a_rollout(brace, torso, rng):
    _rollout_gradient_check(brace, torso, rng, "semi_implicit_euler", 10, ["fwd"])


@pytest.mark.slow
def test_check_grads_through_a_rollout_reverse_mode(brace, torso, rng):
    _rollout_gradient_check(brace, torso, rng, "semi_implicit_euler", 10, ["rev"])


@pytest.mark.slow
def test_check_grads_through_an_rk4_rollout_both_modes(brace, torso, rng):
    _rollout_gradient_check(brace, torso, rng, "rk4", 20, ["fwd", "rev"])


def test_shared_terms_equal_the_separate_functions(brace, rng):
    """dynamics_terms (one pass, closed-form C qd) is mass_matrix, coriolis_forces +
    gravity_forces, jacobian and leg_lengths (separate passes, C qd by second-order jvp)."""
    terms = jax.jit(jb.dynamics_terms, static_argnums=())
    for _ in range(3):
        q, qd = _state(rng)
        qd = 10 * qd  # large velocities, so that C qd is not hidden under G
        t = terms(brace, q, qd)
        np.testing.assert_allclose(t.mass, mass_matrix(brace, q), rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(t.bias - terms(brace, q, 0 * qd).bias,
                                   coriolis_forces(brace, q, qd), rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(t.bias, coriolis_forces(brace, q, qd) + gravity_forces(brace, q),
                                   rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(t.jacobian, jacobian(brace, q), rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(t.lengths, leg_lengths(brace, q), rtol=1e-15)
