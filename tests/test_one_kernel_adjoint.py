"""The checkpointed gradient's brace adjoint as one XLA CPU function (`Scenario.adjoint =
"one_kernel"`, opt-in: `_one_kernel.one_kernel_unless_batched`,
`_dynamics._brace_terms_one_kernel_adjoint`): the same derivatives as the per-kernel adjoint
(the default), batched per kernel, and no process abort."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbrace import _simulate
from jaxbrace._one_kernel import _read_inputs, is_one_kernel_call, one_kernel_unless_batched
from jaxbrace.experiments.bench import benchmark_case, gain_loss, traced_equations

MEASURED = bool(_simulate.rollout_compiler_options(one_kernel=True))  # a jaxlib the attributes were measured on


def _cube_with_a_marked_backward(x, unread):
    """x ** 3 whose backward pass is a `one_kernel_unless_batched` call with an argument
    (`unread`) that it does not read."""
    @jax.custom_vjp
    def cube(x, unread):
        return x ** 3

    def forward(x, unread):
        return x ** 3, (x, unread)

    def backward(residuals, cotangent):
        x_saved, unread_saved = residuals
        x_bar = one_kernel_unless_batched(lambda a, u, c: 3.0 * a * a * c, x_saved, unread_saved, cotangent)
        return x_bar, jnp.zeros_like(unread_saved)

    cube.defvjp(forward, backward)
    return cube(x, unread)


def test_read_inputs_follows_what_the_outputs_depend_on():
    def fn(a, b, c, d):
        dead = jnp.sin(c)  # computed, never returned
        del dead
        return a * 2.0, jnp.cos(b)

    jaxpr = jax.make_jaxpr(fn)(1.0, 2.0, 3.0, 4.0).jaxpr
    assert _read_inputs(jaxpr) == [True, True, False, False]


@pytest.mark.skipif(not MEASURED, reason="one-kernel calls not measured with this jaxlib")
def test_a_marked_backward_with_an_unread_argument_compiles_and_batches_per_kernel():
    # XLA CPU (jaxlib 0.10.2) aborted the process compiling a marked call with a parameter no
    # instruction reads ("All or none of the slices should have an explicit index")
    x, unread = jnp.linspace(0.5, 2.0, 7), jnp.arange(3.0)
    loss = lambda x: jnp.sum(_cube_with_a_marked_backward(x, unread))  # noqa: E731
    compiled = jax.jit(jax.grad(loss)).lower(x).compile()
    assert 'xla_cpu_small_call="true"' in compiled.as_text()
    np.testing.assert_allclose(np.asarray(compiled(x)), 3.0 * np.asarray(x) ** 2, rtol=1e-15)
    # batched: fn by jax.vmap, no marked call (a batched one needs the one-kernel compiler options)
    xs = jnp.stack([x, 2.0 * x])
    batched = jax.vmap(jax.grad(loss))
    assert traced_equations(jax.make_jaxpr(batched)(xs).jaxpr, is_one_kernel_call) == 0
    np.testing.assert_allclose(np.asarray(jax.jit(batched)(xs)), 3.0 * np.asarray(xs) ** 2, rtol=1e-15)
    jacobian = jax.jit(jax.jacrev(lambda x: _cube_with_a_marked_backward(x, unread)))(x)
    np.testing.assert_allclose(np.asarray(jacobian), np.diag(3.0 * np.asarray(x) ** 2), rtol=1e-15)


def _npic_gradient_jaxpr(n_steps, adjoint="one_kernel"):
    """The per-kernel checkpointed gradient's jaxpr (a single gradient's default is the
    one-kernel checkpoint, `tests/test_one_kernel_checkpoint.py`; the adjoint applies to the
    per-kernel one: a batch's, or asked for by one_kernel=False)."""
    _, params, scenario = benchmark_case()
    gains = jnp.stack([params.controller.k1, params.controller.k2, params.controller.k3])
    sc = scenario._replace(n_steps=n_steps, remat=True, adjoint=adjoint)
    return jax.make_jaxpr(jax.grad(lambda g: gain_loss(params, g, sc, one_kernel=False)))(gains).jaxpr


@pytest.mark.skipif(not MEASURED, reason="one-kernel calls not measured with this jaxlib")
def test_the_checkpointed_gradient_traces_the_brace_adjoint_as_one_marked_call(monkeypatch):
    # only traced here (compiling a gradient takes ~20 s); the values: the slow test below
    marked = traced_equations(_npic_gradient_jaxpr(11), is_one_kernel_call)
    assert marked == 1  # the backward step's brace adjoint, once, in the backward scan's body
    default = _simulate.Scenario().adjoint
    assert traced_equations(_npic_gradient_jaxpr(12, adjoint=default), is_one_kernel_call) == 0
    monkeypatch.setattr(_simulate, "rollout_one_kernel", lambda: False)  # $JAXBRACE_ROLLOUT_PRESET=fast_compile
    assert traced_equations(_npic_gradient_jaxpr(13), is_one_kernel_call) == 0


def test_an_unknown_adjoint_is_refused_by_name():
    _, params, scenario = benchmark_case()
    with pytest.raises(ValueError, match="scenario.adjoint: 'fused' is not one of"):
        _simulate.simulate_trajectory(params, scenario._replace(n_steps=5, adjoint="fused"))


@pytest.mark.slow  # six gradient compiles (~2 min on 2 cores)
@pytest.mark.skipif(not MEASURED, reason="one-kernel calls not measured with this jaxlib")
def test_the_one_kernel_adjoint_gives_the_per_kernel_derivatives():
    base, params, scenario = benchmark_case()
    gains = jnp.stack([params.controller.k1, params.controller.k2, params.controller.k3])
    torsos = jax.tree.map(lambda a: jnp.stack([a, 1.3 * a]), base.torso)

    def derivatives(adjoint):  # reverse mode, jax.jacrev (a batched backward pass), jax.vmap of a jit
        sc = scenario._replace(n_steps=40, remat=True, adjoint=adjoint)

        def loss(g, torso=None):
            return gain_loss(params, g, sc, torso, one_kernel=False)

        grad = jax.jit(jax.grad(loss))
        jacobian = jax.jit(jax.jacrev(lambda g: jnp.stack([loss(g), loss(g) ** 2])))(gains)
        return grad(gains), jacobian, jax.vmap(grad, in_axes=(None, 0))(gains, torsos)

    got, want = derivatives("one_kernel"), derivatives("per_kernel")
    assert np.all(np.asarray(want[0]) != 0.0)
    for a, b in zip(got, want):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12)
