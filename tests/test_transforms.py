"""Every public model function works under jit, vmap and grad, and compiles once."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_pose

import jaxbrace as jb

FUNCTIONS = {
    "leg_lengths": (lambda b, t, q, qd: jb.leg_lengths(b, q), (18,)),
    "jacobian": (lambda b, t, q, qd: jb.jacobian(b, q), (18, 18)),
    "mass_matrix": (lambda b, t, q, qd: jb.mass_matrix(b, q), (18, 18)),
    "coriolis_forces": (lambda b, t, q, qd: jb.coriolis_forces(b, q, qd), (18,)),
    "gravity_forces": (lambda b, t, q, qd: jb.gravity_forces(b, q), (18,)),
    "torso_wrench": (lambda b, t, q, qd: jb.torso_wrench(t, q, qd, qd), (18,)),
    "forward_dynamics": (lambda b, t, q, qd: jb.forward_dynamics(b, t, q, qd, 10 * qd), (18,)),
    "inverse_dynamics": (lambda b, t, q, qd: jb.inverse_dynamics(b, t, q, qd, qd), (18,)),
    "step": (lambda b, t, q, qd: jb.step(b, t, jb.State(q, qd), 10 * qd, 1e-3).q, (18,)),
}


@pytest.mark.parametrize("name", sorted(FUNCTIONS))
def test_jit_vmap_grad_and_no_retrace(name, brace, torso, rng):
    fn, shape = FUNCTIONS[name]
    traces = []

    def counted(q, qd):
        traces.append(1)
        return fn(brace, torso, q, qd)

    batched = jax.jit(jax.vmap(counted))
    qs = jnp.asarray(np.stack([random_pose(rng) for _ in range(3)]))
    qds = jnp.asarray(rng.normal(size=(3, 18)) * 0.1)
    out = batched(qs, qds)
    assert out.shape == (3, *shape)
    assert np.all(np.isfinite(out))
    batched(qs + 1e-4, qds)  # new values, same shapes: no new trace
    assert len(traces) == 1
    # the vmapped result equals the per-sample one (jitted, tests/conftest.py)
    single = jax.jit(lambda q, qd: fn(brace, torso, q, qd))
    np.testing.assert_allclose(out[1], single(qs[1], qds[1]), rtol=1e-12, atol=1e-12)



# Reverse-mode compiles of the dynamics take 20-50 s each on 2 cores: the default suite
# differentiates the cheap functions and forward_dynamics; the rest run with -m slow.
SLOW_GRADS = {"inverse_dynamics", "step", "coriolis_forces"}


def _check_grad_finite(name, brace, torso, rng):
    fn, _ = FUNCTIONS[name]
    grad = jax.jit(jax.grad(lambda q, qd: jnp.sum(fn(brace, torso, q, qd) ** 2), argnums=(0, 1)))
    g = grad(jnp.asarray(random_pose(rng)), jnp.asarray(rng.normal(size=18) * 0.1))
    assert all(np.all(np.isfinite(x)) for x in g)
    assert any(np.abs(x).max() > 0 for x in g)


@pytest.mark.parametrize("name", sorted(set(FUNCTIONS) - SLOW_GRADS))
def test_grad_is_finite(name, brace, torso, rng):
    _check_grad_finite(name, brace, torso, rng)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SLOW_GRADS))
def test_grad_is_finite_slow(name, brace, torso, rng):
    _check_grad_finite(name, brace, torso, rng)
