"""A backward pass's computation as one XLA CPU function (`_one_kernel.one_kernel_unless_batched`,
the building block of `one_kernel_checkpoint`): only the arguments it reads are passed (an
unread parameter made XLA CPU abort the process), and batched it runs per kernel."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbrace import _simulate
from jaxbrace._one_kernel import _read_inputs, is_one_kernel_call, one_kernel_unless_batched
from jaxbrace.experiments.bench import traced_equations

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
