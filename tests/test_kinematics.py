import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_pose

import jaxbrace as jb

# jitted as the tests evaluate them (tests/conftest.py)
leg_lengths, jacobian = jax.jit(jb.leg_lengths), jax.jit(jb.jacobian)
forward_kinematics = jax.jit(jb.forward_kinematics, static_argnames=("max_iter",))
platform_condition_numbers = jax.jit(jb.platform_condition_numbers)

# Leg lengths at the home pose from the repaired Table 2 (mm), also in results/home_pose.md.
HOME_LENGTHS_MM = [
    274.3, 193.7, 337.9, 338.4, 194.7, 282.8,
    169.8, 173.5, 180.8, 169.3, 172.9, 167.6,
    183.6, 176.1, 186.9, 187.7, 185.9, 178.1,
]


def test_home_leg_lengths(brace):
    lengths = np.asarray(leg_lengths(brace, jnp.zeros(18))) * 1e3
    np.testing.assert_allclose(lengths, HOME_LENGTHS_MM, atol=0.06)
    np.testing.assert_allclose(brace.home_lengths, lengths * 1e-3, atol=1e-12)


def test_pure_translation_moves_legs_as_expected(brace):
    # Moving ring D alone changes only SGP 3 legs; moving ring B changes SGP 1 and 2.
    dq = np.zeros(18)
    dq[12] = 0.01
    dl = np.asarray(leg_lengths(brace, jnp.asarray(dq)) - brace.home_lengths)
    assert np.abs(dl[:12]).max() < 1e-12 and np.linalg.norm(dl[12:]) > 1e-3
    dq = np.zeros(18)
    dq[0] = 0.01
    dl = np.asarray(leg_lengths(brace, jnp.asarray(dq)) - brace.home_lengths)
    assert np.linalg.norm(dl[:6]) > 1e-3 and np.linalg.norm(dl[6:12]) > 1e-3
    assert np.abs(dl[12:]).max() < 1e-12


def test_jacobian_matches_central_differences(brace, rng):
    autodiff = jax.jit(jax.jacfwd(jb.leg_lengths, argnums=1))
    for _ in range(5):
        q = random_pose(rng)
        jac = np.asarray(jacobian(brace, jnp.asarray(q)))
        h = 1e-6
        fd = np.stack(
            [
                (np.asarray(leg_lengths(brace, jnp.asarray(q + h * e)))
                 - np.asarray(leg_lengths(brace, jnp.asarray(q - h * e)))) / (2 * h)
                for e in np.eye(18)
            ],
            axis=1,
        )
        np.testing.assert_allclose(jac, fd, atol=1e-8)
        # and against autodiff of the leg lengths
        np.testing.assert_allclose(jac, autodiff(brace, q), atol=1e-13)


def test_jacobian_is_block_lower_bidiagonal(brace, rng):
    jac = np.asarray(jacobian(brace, jnp.asarray(random_pose(rng))))
    assert np.all(jac[:6, 6:] == 0) and np.all(jac[6:12, 12:] == 0) and np.all(jac[12:, :6] == 0)


def test_forward_kinematics_round_trip(brace, rng):
    for _ in range(10):
        q = random_pose(rng)
        result = forward_kinematics(brace, leg_lengths(brace, jnp.asarray(q)))
        assert int(result.status) == jb.FK_CONVERGED
        assert result.iterations < 10
        np.testing.assert_allclose(result.q, q, atol=1e-10)


def test_forward_kinematics_reports_iteration_cap(brace, rng):
    q = random_pose(rng)
    result = forward_kinematics(brace, leg_lengths(brace, jnp.asarray(q)), max_iter=1)
    assert int(result.status) == jb.FK_NOT_CONVERGED
    assert result.residual > 1e-12


def test_forward_kinematics_reports_unreachable_lengths(brace):
    # Legs of 1 cm cannot be reached: the iteration must not claim convergence.
    result = forward_kinematics(brace, jnp.full(18, 0.01))
    assert int(result.status) in (jb.FK_NOT_CONVERGED, jb.FK_SINGULAR)


def test_forward_kinematics_reports_singular_jacobian(brace):
    result = forward_kinematics(brace, brace.home_lengths + 0.01, max_condition=1.0)
    assert int(result.status) == jb.FK_SINGULAR


def test_forward_kinematics_vmaps(brace, rng):
    qs = np.stack([random_pose(rng) for _ in range(4)])
    lengths = jax.jit(jax.vmap(jb.leg_lengths, in_axes=(None, 0)))(brace, jnp.asarray(qs))
    result = jax.jit(jax.vmap(jb.forward_kinematics, in_axes=(None, 0)))(brace, lengths)
    assert result.q.shape == (4, 18) and result.status.shape == (4,)
    np.testing.assert_allclose(result.q, qs, atol=1e-10)


@pytest.mark.parametrize("k", [0, 1, 2])
def test_platforms_well_conditioned_at_home(brace, k):
    conds = np.asarray(platform_condition_numbers(brace, jnp.zeros(18)))
    assert 1 <= conds[k] < 100
