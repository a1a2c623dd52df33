"""A checkpointed step whose reverse-mode derivative is one XLA CPU function per pass
(`_one_kernel.one_kernel_checkpoint`), the default of a single checkpointed gradient
(`jb.simulate`): the derivatives of the plain function, no marked call once batched, and the
choice made by what is traced."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbrace import _one_kernel, _simulate
from jaxbrace._one_kernel import batched_here, is_one_kernel_call, one_kernel_checkpoint, one_reverse_pass_here
from jaxbrace.experiments.bench import benchmark_case, gain_loss, traced_equations

MEASURED = bool(_simulate.rollout_compiler_options(one_kernel=True))  # a jaxlib the attributes were measured on
needs_one_kernel = pytest.mark.skipif(not MEASURED, reason="one-kernel calls not measured with this jaxlib")


def _step(scale, carry, k):
    """A scan step with what the rollout's has: a float carry, an integer carry and input, a
    closed-over parameter (scale), an output whose cotangent is zero (unused) and an integer
    output."""
    x, count = carry
    y = jnp.sin(x) * scale + 0.1 * jnp.roll(x, 1) * (k % 3).astype(x.dtype)
    return (y, count + 1), (jnp.sum(y ** 2), jnp.cos(x), count)


def _loss(scale, x0, marked):
    def body(carry, k):
        if marked:
            return one_kernel_checkpoint(lambda c, kk: _step(scale, c, kk), carry, k)
        return _step(scale, carry, k)

    _, (energy, _unused, _counts) = jax.lax.scan(body, (x0, jnp.asarray(0)), jnp.arange(5))
    return jnp.sum(energy)


@needs_one_kernel
@pytest.mark.parametrize("kept", [True, False])  # the linearisation kept, or recomputed (checkpointed)
def test_its_gradient_is_the_plain_gradient_and_batches_per_kernel(kept, monkeypatch):
    if not kept:
        monkeypatch.setattr(_one_kernel, "KEEP_LINEARISATION_BYTES", 0)
    x0, scale = jnp.linspace(0.1, 0.9, 6), jnp.asarray(1.3)
    grad = jax.grad(_loss, argnums=(0, 1))
    want = grad(scale, x0, False)
    compiled = jax.jit(grad, static_argnums=2).lower(scale, x0, True).compile()
    assert 'xla_cpu_small_call="true"' in compiled.as_text()
    for a, b in zip(compiled(scale, x0), want):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-13)
    # only the differentiated inputs are linearised: wrt x0 alone, the same
    np.testing.assert_allclose(np.asarray(jax.jit(jax.grad(_loss, argnums=1), static_argnums=2)(scale, x0, True)),
                               np.asarray(want[1]), rtol=1e-13)
    # batched (jax.vmap, and jax.jacrev's backward pass): per kernel, no marked call
    scales = jnp.asarray([0.7, 1.3])
    batched = jax.vmap(lambda s: jax.grad(_loss, argnums=1)(s, x0, True))
    assert traced_equations(jax.make_jaxpr(batched)(scales).jaxpr, is_one_kernel_call) == 0
    np.testing.assert_allclose(np.asarray(jax.jit(batched)(scales)),
                               np.asarray(jax.vmap(lambda s: jax.grad(_loss, argnums=1)(s, x0, False))(scales)),
                               rtol=1e-13)
    jacobian = jax.jit(jax.jacrev(lambda x: jnp.stack([_loss(scale, x, True), _loss(scale, x, True) ** 2])))(x0)
    plain = jax.jacrev(lambda x: jnp.stack([_loss(scale, x, False), _loss(scale, x, False) ** 2]))(x0)
    np.testing.assert_allclose(np.asarray(jacobian), np.asarray(plain), rtol=1e-13)


def test_forward_mode_through_it_raises():
    with pytest.raises(TypeError, match="custom_vjp"):
        jax.jvp(lambda s: _loss(s, jnp.ones(3), True), (1.0,), (1.0,))


def test_batched_here_sees_a_vmap_around_what_is_traced():
    seen = []

    def probe(x):
        seen.append(batched_here())
        return x

    probe(1.0)
    jax.jit(probe)(1.0)
    jax.grad(probe)(1.0)
    jax.vmap(probe)(jnp.ones(2))
    jax.vmap(jax.jit(jax.grad(lambda x: probe(x) * 2.0)))(jnp.ones(2))
    with _one_kernel.batch_minor_trace():
        probe(1.0)
    assert seen == [False, False, False, True, True, True]


def test_one_reverse_pass_here_sees_forward_mode_and_second_derivatives():
    seen = []

    def probe(x):
        seen.append(one_reverse_pass_here())
        return jnp.sin(x)

    x = jnp.ones(2)
    jax.grad(lambda y: probe(y).sum())(x)
    jax.jit(jax.value_and_grad(lambda y: probe(y).sum()))(x)
    jax.vjp(probe, x)
    jax.jvp(probe, (x,), (x,))
    jax.grad(lambda y: jax.grad(lambda z: probe(z).sum())(y).sum())(x)
    jax.jvp(jax.grad(lambda y: probe(y).sum()), (x,), (x,))  # a Hessian-vector product
    jax.hessian(lambda y: probe(y).sum())(x)
    jax.vmap(jax.grad(lambda y: probe(y).sum()))(x)
    assert seen == [True, True, True, False, False, False, False, False]


def _npic_gradient_marked(n_steps, one_kernel=None, batched=False):
    """The number of marked calls in the traced NPIC checkpointed gradient (wrt K1-K3)."""
    base, params, scenario = benchmark_case()
    gains = jnp.stack([params.controller.k1, params.controller.k2, params.controller.k3])
    sc = scenario._replace(n_steps=n_steps, remat=True)
    if batched:
        torsos = jax.tree.map(lambda a: jnp.stack([a, 1.3 * a]), base.torso)
        fn = jax.vmap(jax.grad(lambda g, t: gain_loss(params, g, sc, t, one_kernel=one_kernel)), in_axes=(None, 0))
        return traced_equations(jax.make_jaxpr(fn)(gains, torsos).jaxpr, is_one_kernel_call)
    fn = jax.grad(lambda g: gain_loss(params, g, sc, one_kernel=one_kernel))
    return traced_equations(jax.make_jaxpr(fn)(gains).jaxpr, is_one_kernel_call)


@needs_one_kernel
def test_a_single_checkpointed_gradient_is_one_kernel_per_pass(monkeypatch):
    # only traced here (compiling a gradient takes ~20 s); the values, and one_kernel=False's
    # per-kernel program: the slow test below
    assert _npic_gradient_marked(11) == 2  # the step's linearisation; in the backward scan its transpose
    assert _npic_gradient_marked(13, batched=True) == 0  # a jax.vmap in sight: per kernel
    # linearisations too large to keep (a new horizon: a traced rollout is cached by its
    # scenario): the step; in the backward scan its linearisation, recomputed, and its transpose
    monkeypatch.setattr(_one_kernel, "KEEP_LINEARISATION_BYTES", 0)
    assert _npic_gradient_marked(15) == 3
    monkeypatch.setattr(_simulate, "rollout_one_kernel", lambda: False)  # $JAXBRACE_ROLLOUT_PRESET=fast_compile
    assert _npic_gradient_marked(14) == 0


@pytest.mark.slow  # a second derivative through the rollout compiles for minutes
@needs_one_kernel
def test_second_derivatives_in_sight_take_the_per_kernel_program():
    base, params, scenario = benchmark_case()
    gains = jnp.stack([params.controller.k1, params.controller.k2, params.controller.k3])
    sc = scenario._replace(n_steps=4, remat=True)

    def loss(one_kernel):
        return lambda g: gain_loss(params, g, sc, one_kernel=one_kernel)

    def second(g, fn):  # the gradient of the gradient's sum
        return jax.grad(lambda h: jax.grad(fn)(h).sum())(g)

    assert traced_equations(jax.make_jaxpr(lambda g: second(g, loss(None)))(gains).jaxpr,
                            is_one_kernel_call) == 0
    tangent = jnp.ones_like(gains)
    got = jax.jit(lambda g: jax.jvp(jax.grad(loss(None)), (g,), (tangent,)))(gains)
    want = jax.jit(lambda g: jax.jvp(jax.grad(loss(False)), (g,), (tangent,)))(gains)
    for a, b in zip(got, want):  # the same program: bit for bit
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.all(np.asarray(got[1]) != 0.0)


@pytest.mark.slow  # eight gradient compiles (~4 min on 2 cores)
@needs_one_kernel
def test_the_one_kernel_checkpoint_gives_the_per_kernel_derivatives():
    base, params, scenario = benchmark_case()
    gains = jnp.stack([params.controller.k1, params.controller.k2, params.controller.k3])
    torsos = jax.tree.map(lambda a: jnp.stack([a, 1.3 * a]), base.torso)
    sc = scenario._replace(n_steps=60, remat=True)

    def derivatives(one_kernel):  # reverse mode, jax.jacrev, a jax.vmap of a jit traced alone first
        def loss(g, torso=None):
            return gain_loss(params, g, sc, torso, one_kernel=one_kernel)

        grad = jax.jit(jax.grad(loss))
        single = grad(gains, base.torso)
        jacobian = jax.jit(jax.jacrev(lambda g: jnp.stack([loss(g), loss(g) ** 2])))(gains)
        return single, jacobian, jax.vmap(grad, in_axes=(None, 0))(gains, torsos)

    want = derivatives(False)
    assert np.all(np.asarray(want[0]) != 0.0)
    for got in (derivatives(None), _recomputed(derivatives)):
        for a, b in zip(got, want):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12)


def _recomputed(derivatives):
    """derivatives(None) with the linearisations recomputed in the backward pass."""
    before = _one_kernel.KEEP_LINEARISATION_BYTES
    _one_kernel.KEEP_LINEARISATION_BYTES = 0
    jax.clear_caches()  # the rollout traced with the linearisations kept is cached by its scenario
    try:
        return derivatives(None)
    finally:
        _one_kernel.KEEP_LINEARISATION_BYTES = before
        jax.clear_caches()
