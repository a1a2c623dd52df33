"""`jb.vmap_minor` computes what `jax.vmap` computes (the batch as the minor axis inside)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxbrace as jb
from jaxbrace._dynamics import brace_terms
from jaxbrace._layout_hints import reread
from jaxbrace.experiments.bench import traced_equations


def _close(a, b, rtol=1e-12, atol=1e-14):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        assert x.shape == y.shape and x.dtype == y.dtype
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)


@pytest.fixture(scope="module")
def params():
    return jb.load_params()


def test_brace_terms_agree_with_vmap(params):
    rng = np.random.default_rng(0)
    q = jnp.asarray(params.reference.initial_offset) + 0.01 * rng.normal(size=(5, 18))
    qd = 0.1 * rng.normal(size=(5, 18))

    def terms(q, qd):
        return brace_terms(params.brace, q, qd)

    _close(jax.jit(jb.vmap_minor(terms))(q, qd), jax.jit(jax.vmap(terms))(q, qd))


def test_the_closed_loop_rollout_agrees_with_vmap(params):
    """Every record and metric, over torsos that differ per patient; statuses identical."""
    sc = jb.load_scenario(controller="npic")._replace(n_steps=300)
    torsos = params.torso._replace(stiffness=params.torso.stiffness[None] * jnp.array([0.7, 1.0, 1.4])[:, None, None])

    def rollout(torso):
        return jb.simulate(params._replace(torso=torso), sc)

    axes = (jax.tree.map(lambda _: None, torsos)._replace(stiffness=0),)  # only the stiffness differs
    (traj_m, met_m) = jax.jit(jb.vmap_minor(rollout, in_axes=axes))(torsos)
    (traj_v, met_v) = jax.jit(jax.vmap(rollout, in_axes=axes))(torsos)
    np.testing.assert_array_equal(np.asarray(traj_m.status), np.asarray(traj_v.status))
    np.testing.assert_array_equal(np.asarray(traj_m.flags), np.asarray(traj_v.flags))
    _close((traj_m, met_m), (traj_v, met_v), rtol=1e-10, atol=1e-13)


def test_fallback_primitives_shared_inputs_and_in_axes_pytrees():
    """gather, scatter, while, cond, cumsum and sort go through jax.vmap's own rules;
    unbatched leaves (None in in_axes) stay shared."""
    def fn(x, shared):
        idx = jnp.argsort(x["a"])
        y = x["a"][idx] * shared[0] + jnp.cumsum(x["b"])
        y = y.at[1].set(x["b"][0])
        n = jax.lax.while_loop(lambda c: c[0] < 3, lambda c: (c[0] + 1, c[1] * 1.5), (0, y))[1]
        return jax.lax.cond(x["b"][0] > 0, lambda v: v + 1.0, lambda v: v - 1.0, n), jnp.sum(shared)

    rng = np.random.default_rng(1)
    x = {"a": jnp.asarray(rng.normal(size=(4, 6))), "b": jnp.asarray(rng.normal(size=(4, 6)))}
    shared = jnp.asarray(rng.normal(size=(6,)))
    _close(jb.vmap_minor(fn, in_axes=(0, None))(x, shared), jax.vmap(fn, in_axes=(0, None))(x, shared))
    _close(jb.vmap_minor(fn, in_axes=({"a": 0, "b": 0}, None))(x, shared),
           jax.vmap(fn, in_axes=({"a": 0, "b": 0}, None))(x, shared))


def test_a_dynamic_slice_at_an_unbatched_start_stays_batch_minor():
    """dynamic_slice of a batched operand at a start shared by the batch (gauss_jordan's
    column j inside its loop) is sliced in place, the batch axis appended (no transpose to
    the front and back), with jax.vmap's values; a batched start goes through vmap's rule."""
    def column(m, j):
        return jax.lax.dynamic_slice_in_dim(m, j, 1, axis=-1) * 2.0

    m = jnp.asarray(np.random.default_rng(3).normal(size=(4, 6, 7)))
    shared = jax.vmap(column, in_axes=(0, None))(m, 3)
    np.testing.assert_array_equal(jb.vmap_minor(column, in_axes=(0, None))(m, 3), shared)
    jaxpr = jax.make_jaxpr(jb.vmap_minor(column, in_axes=(0, None)))(m, 3).jaxpr
    # two transposes: the batch to the back at the input, to the front at the output
    assert traced_equations(jaxpr, "transpose") == 2
    starts = jnp.array([0, 2, 5, 6])
    np.testing.assert_array_equal(jb.vmap_minor(column)(m, starts), jax.vmap(column)(m, starts))


@pytest.mark.parametrize("args, in_axes, message", [
    ((jnp.ones((3, 2)), jnp.ones((4, 2))), 0, "one common leading size"),
    ((jnp.ones(3), jnp.ones(3)), None, "no batched input"),
    ((jnp.float64(1.0),), 0, "is a scalar"),
    ((jnp.ones((3, 2)),), (0, 0), "2 entries for 1 arguments"),
    ((jnp.ones((3, 2)),), 1, "0 or None"),
])
def test_bad_batches_fail_with_a_clear_message(args, in_axes, message):
    with pytest.raises(ValueError, match=message):
        jb.vmap_minor(lambda *a: sum(jnp.sum(v) for v in a), in_axes=in_axes)(*args)


def test_the_interpreted_equations_keep_their_name_scopes():
    """Profiles (benchmarks/profile_step.py --minor) attribute kernels by name scope."""
    def fn(x):
        with jax.named_scope("outer_part"):
            y = jax.jit(lambda v: jnp.sin(v) * 2.0)(x)
        with jax.named_scope("second_part"):
            return y + jnp.cos(x)

    hlo = jax.jit(jb.vmap_minor(fn)).lower(jnp.ones((4, 3))).compile().as_text()
    assert "outer_part" in hlo and "second_part" in hlo


def test_a_broadcast_predicate_is_computed_once_with_the_same_values():
    """A per-patient predicate over a larger array (as the rollout's freeze select) goes
    through `_computed_once` (a square root of 0 or 1: XLA then evaluates it once, not per
    element) and the values are jax.vmap's bit for bit, non-finite inputs included; a
    predicate of its operands' own size is left alone."""
    def freeze(x, big):
        bad = ~jnp.all(jnp.isfinite(x)) | (jnp.max(jnp.abs(x)) > 2.0)
        return jnp.where(bad, big, 2.0 * big), jnp.where(x > 0, x, -x)

    rng = np.random.default_rng(2)
    x, big = rng.normal(size=(5, 6)), rng.normal(size=(5, 96))
    x[1, 2], x[3, 0], x[4, 1] = np.nan, 5.0, -np.inf
    got, want = jax.jit(jb.vmap_minor(freeze))(x, big), jax.vmap(freeze)(x, big)
    for a, b in zip(got, want):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.asarray(got[0])[[1, 3, 4]].tolist() == big[[1, 3, 4]].tolist()
    assert traced_equations(jax.make_jaxpr(jb.vmap_minor(freeze))(x, big).jaxpr, "sqrt") == 1


def test_sin_and_cos_are_kept_in_a_kernel_of_their_own_with_the_same_values():
    """Batched sin and cos go through `_kept_in_a_kernel` (a division by exactly 1, which XLA
    does not copy into each consumer as it does sin and cos): jax.vmap's values bit for bit,
    non-finite inputs included; an unbatched sin is left alone."""
    def rotation_like(theta, c):
        t = jnp.sqrt(jnp.sum(theta * theta))
        return jnp.sin(t) * jnp.outer(theta, theta) + jnp.cos(theta)[:, None] + jnp.sin(c)

    rng = np.random.default_rng(4)
    theta = rng.normal(size=(6, 3))
    theta[1, 0], theta[2, 2], theta[3, 1] = np.nan, np.inf, 1e300
    c = jnp.asarray(0.3)
    got, want = jax.jit(jb.vmap_minor(rotation_like, in_axes=(0, None)))(theta, c), \
        jax.vmap(rotation_like, in_axes=(0, None))(theta, c)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    assert traced_equations(jax.make_jaxpr(jb.vmap_minor(rotation_like, in_axes=(0, None)))(theta, c).jaxpr,
                            "div") == 2


def _picked_row_update(m, pick, hint=lambda x: x):
    """m (6, 7) with every row moved towards the row that pick (6,) selects: the picked row,
    a cheap product, is read at every element of the update (through `hint`)."""
    row = hint(pick @ m)
    return m + pick[:, None] * (row[None, :] - m) + row[None, :] * m[:, :1]


def test_reread_is_the_identity_and_vmap_minor_keeps_it_in_a_kernel_of_its_own():
    """`reread` changes no value: the same compiled program as without it (one rollout, jax.vmap)
    and, under vmap_minor, one division by exactly 1 more in the jaxpr (its own kernel) and
    jax.vmap's values bit for bit, non-finite entries included."""
    plain, hinted = _picked_row_update, functools.partial(_picked_row_update, hint=reread)
    rng = np.random.default_rng(5)
    m, pick = rng.normal(size=(4, 6, 7)), np.eye(6)[[0, 3, 5, 2]]
    m[1, 0, 2], m[2, 4, 4] = np.nan, np.inf
    for batching, arg in ((lambda f: f, (m[0], pick[0])), (jax.vmap, (m, pick))):
        compiled = [jax.jit(batching(f)).lower(*arg).compile().as_text() for f in (plain, hinted)]
        ops = [[line.split("=")[1].split("(")[0].split()[-1] for line in text.splitlines()
                if " = " in line and "metadata" in line] for text in compiled]
        assert ops[0] == ops[1]
    got, want = jax.jit(jb.vmap_minor(hinted))(m, pick), jax.vmap(plain)(m, pick)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    divisions = [traced_equations(jax.make_jaxpr(jb.vmap_minor(f))(m, pick).jaxpr, "div")
                 for f in (plain, hinted)]
    assert divisions == [0, 1]


def test_vmap_minor_of_a_gradient_through_a_reread_value():
    """The gradient's transpose of a `reread` call has no output (vmap_minor read its first
    output and raised IndexError); the values are jax.vmap's."""
    def f(x):
        return jnp.sum(jnp.sin(reread(2.0 * x)) * x)

    x = np.random.default_rng(3).normal(size=(4, 5))
    rereads = [len(e.outvars) for e in jax.make_jaxpr(jax.grad(f))(x[0]).jaxpr.eqns
               if e.primitive.name in ("jit", "pjit") and e.params.get("name") == "reread"]
    assert 0 in rereads  # the case this test is about
    np.testing.assert_allclose(np.asarray(jax.jit(jb.vmap_minor(jax.grad(f)))(x)),
                               np.asarray(jax.vmap(jax.grad(f))(x)), rtol=1e-14)


def test_a_sum_over_a_stack_reduces_its_operands_without_writing_the_stack():
    """A sum of a stack over other axes (the legs' four 3 x 3 moments per platform) is the
    stack of its operands' sums: no (.., 6 legs, 4, 3, 3) array is written (its
    dynamic_update_slice writes would remain in the jaxpr), the same values as jax.vmap to
    round-off, bit for bit un-jitted; a stack whose operand has another consumer is written
    as before (reducing it one by one would compute that operand twice)."""
    def moments(a, x, y):
        blocks = jnp.stack([a[..., None] * x, x * y, a[..., None] * y], axis=1)  # (4, 3, 6, 3)
        return jnp.sum(blocks, axis=(0, 2)), jnp.sum(jnp.stack([x, x * y], axis=1), axis=0)

    rng = np.random.default_rng(3)
    a, x, y = rng.normal(size=(5, 4, 6)), rng.normal(size=(5, 4, 6, 3)), rng.normal(size=(5, 4, 6, 3))
    jaxpr = jax.make_jaxpr(jb.vmap_minor(moments))(a, x, y).jaxpr
    written = [e.outvars[0].aval.shape for e in jaxpr.eqns if e.primitive.name == "dynamic_update_slice"]
    assert (4, 3, 6, 3, 5) not in written  # the first stack, never written
    assert (4, 2, 6, 3, 5) in written  # the second: x also feeds x * y

    def kept(a, x, y):  # ... unless that operand is computed once (`reread`)
        r = reread(x * a[..., None])
        return jnp.sum(jnp.stack([r, r * y], axis=1), axis=0)

    jaxpr = jax.make_jaxpr(jb.vmap_minor(kept))(a, x, y).jaxpr
    assert (4, 2, 6, 3, 5) not in [e.outvars[0].aval.shape for e in jaxpr.eqns
                                   if e.primitive.name == "dynamic_update_slice"]
    np.testing.assert_allclose(np.asarray(jax.jit(jb.vmap_minor(kept))(a, x, y)),
                               np.asarray(jax.vmap(kept)(a, x, y)), rtol=1e-13, atol=1e-14)
    want = jax.vmap(moments)(a, x, y)
    for got in (jb.vmap_minor(moments)(a, x, y), jax.jit(jb.vmap_minor(moments))(a, x, y)):
        for g, w in zip(got, want):
            np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-13, atol=1e-14)
    def in_index_order(b):  # b (4, 6, 3): over the legs (axis 1), then axis 0
        legs = [sum(b[i, k] for k in range(6)) for i in range(4)]
        return sum(legs[1:], legs[0])

    eager = np.asarray(jb.vmap_minor(moments)(a, x, y)[0])
    for i in range(5):  # un-jitted, each sum in index order, as the written stack's
        expected = [in_index_order(b) for b in (a[i, ..., None] * x[i], x[i] * y[i], a[i, ..., None] * y[i])]
        np.testing.assert_array_equal(eager[i], np.stack(expected))


def test_vmap_varying_passes_shared_leaves_once_and_agrees_with_vmap():
    def fn(tree):
        return jnp.sin(tree["a"]) * tree["b"].sum() + tree["c"], tree["b"] * 2.0

    rows = {"a": jnp.linspace(0.0, 1.0, 12).reshape(4, 3), "b": jnp.broadcast_to(jnp.arange(3.0), (4, 3)),
            "c": jnp.full((4,), 0.5)}
    expected = jax.vmap(fn)(rows)
    for batching in (jb.vmap_minor, jax.vmap):
        call = jb.vmap_varying(fn, batching=batching)
        got = call(rows)
        for g, e in zip(got, expected):
            np.testing.assert_allclose(np.asarray(g), np.asarray(e), rtol=1e-14, atol=1e-15)
        # a chunk whose rows happen to agree in `a` keeps the pattern of the batch it came from
        chunk = jax.tree.map(lambda x: x[:1].repeat(4, axis=0), rows)
        np.testing.assert_allclose(np.asarray(call(chunk, like=rows)[0]), np.asarray(jax.vmap(fn)(chunk)[0]),
                                   rtol=1e-14)
    # every row equal: every leaf is batched (nothing to vary over is no error)
    same = jax.tree.map(lambda x: x[:1].repeat(4, axis=0), rows)
    np.testing.assert_allclose(np.asarray(jb.vmap_varying(fn)(same)[0]), np.asarray(jax.vmap(fn)(same)[0]), rtol=1e-14)
