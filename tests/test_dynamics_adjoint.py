"""The written-out reverse-mode adjoint of brace_terms (jaxbrace/_dynamics_adjoint.py) against
JAX's own reverse mode of the same function."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_pose

from jaxbrace import _dynamics
from jaxbrace.experiments.bench import traced_equations
from jaxbrace._linalg import contraction_tangents


def _written_out(brace, q, qd):
    with contraction_tangents():  # brace_terms traced with its custom_vjp
        return _dynamics.brace_terms(brace, q, qd)


def _by_jax(brace, q, qd):
    return _dynamics.brace_terms(brace, q, qd)


def _case(rng, brace, batch=()):
    """q, qd (*batch, 18) and random cotangents of every output of brace_terms."""
    n = int(np.prod(batch))
    q = jnp.asarray(np.stack([random_pose(rng) for _ in range(n)]).reshape(batch + (18,)))
    qd = jnp.asarray(rng.normal(size=batch + (18,)) * 0.5)
    shapes = jax.eval_shape(lambda a, b: _by_jax(brace, a, b), q.reshape(-1, 18)[0], qd.reshape(-1, 18)[0])
    cotangents = type(shapes)(*(jnp.asarray(rng.normal(size=batch + s.shape)) for s in shapes))
    return q, qd, cotangents


def _relative_error(got, want):
    """Largest |got - want| over max |want|, per array (an all-zero want must come out zero)."""
    errors = []
    for g, w in zip(got, want):
        scale = float(np.max(np.abs(w)))
        errors.append(float(np.max(np.abs(g - w))) / (scale if scale > 0 else 1.0))
    return max(errors)


def _pullback(fn, brace):
    """jit((q, qd, cotangents) -> (values, (q_bar, qd_bar))), vmapped over a leading batch axis."""
    def one(q, qd, cotangents):
        values, pullback = jax.vjp(lambda a, b: fn(brace, a, b), q, qd)
        return values, pullback(cotangents)
    return jax.jit(jax.vmap(one))


def test_cotangents_of_q_and_qd_equal_jax_reverse_mode(brace, rng):
    q, qd, cotangents = _case(rng, brace, batch=(3,))
    written_out, by_jax = _pullback(_written_out, brace), _pullback(_by_jax, brace)
    for output in (None,) + cotangents._fields:  # all at once, then one output's at a time
        ct = cotangents if output is None else cotangents._replace(
            **{f: jnp.zeros_like(x) for f, x in cotangents._asdict().items() if f != output})
        (values, got), (want_values, want) = written_out(q, qd, ct), by_jax(q, qd, ct)
        # (M, J and the lengths do not depend on qd: their qd cotangents must come out zero)
        assert _relative_error(got, want) < 1e-13, output
        # the same operations; compiled in other fusions, XLA may round them differently
        assert _relative_error(values, want_values) < 1e-13, output


def test_cotangent_of_the_brace_parameters(brace, rng):
    q, qd, cotangents = _case(rng, brace)
    def brace_bar(fn):
        return jax.jit(lambda b, c: jax.vjp(lambda x: fn(x, q, qd), b)[1](c)[0])(brace, cotangents)

    want, got = brace_bar(_by_jax), brace_bar(_written_out)
    for field in brace._fields:
        np.testing.assert_allclose(getattr(got, field), getattr(want, field), rtol=1e-13, atol=1e-13, err_msg=field)


def test_forward_mode_through_the_written_out_adjoint_raises(brace, rng):
    q, qd, _ = _case(rng, brace)
    with pytest.raises(TypeError, match="forward-mode"):
        # (jitted: raised while tracing, not after evaluating the model op by op)
        jax.jit(lambda a, t: jax.jvp(lambda x: _written_out(brace, x, qd).mass, (a,), (t,)))(q, jnp.ones(18))


def test_unused_outputs_and_an_undifferentiated_brace(brace, rng):
    """Symbolic zeros: outputs nothing depends on, and a brace that is not differentiated,
    whose pullback the backward pass then does not trace (the rollouts' gradients)."""
    q, qd, _ = _case(rng, brace)

    def lengths_loss(fn, b, a):
        return jnp.sum(fn(b, a, qd).lengths ** 2)  # M, the bias and J unused

    # each gradient traced once: its equations are counted, then it is compiled and run
    want = jax.jit(jax.grad(lambda b, a: lengths_loss(_by_jax, b, a), (0, 1))).trace(brace, q)
    with_brace = jax.jit(jax.grad(lambda b, a: lengths_loss(_written_out, b, a), (0, 1))).trace(brace, q)
    q_only = jax.jit(jax.grad(lambda b, a: lengths_loss(_written_out, b, a), 1)).trace(brace, q)
    want, got, got_q = (t.lower().compile()(brace, q) for t in (want, with_brace, q_only))
    assert _relative_error(jax.tree.leaves(got), jax.tree.leaves(want)) < 1e-13
    assert _relative_error([got_q], [want[1]]) < 1e-13
    # with the brace not differentiated, its pullback is not traced
    q_only, with_brace = (traced_equations(t.jaxpr.jaxpr) for t in (q_only, with_brace))
    assert q_only < 0.8 * with_brace, (q_only, with_brace)
