"""The plain-XLA solves of jaxbrace/_linalg.py against LAPACK (numpy), with pivoting,
vmap, gradients and bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxbrace as jb
from conftest import random_pose
from jaxbrace.experiments.bench import traced_equations


@pytest.mark.parametrize("n", [1, 3, 6, 18])
def test_solve_matches_numpy(rng, n):
    for _ in range(5):
        a = rng.normal(size=(n, n))
        b = rng.normal(size=n)
        b2 = rng.normal(size=(n, 4))
        np.testing.assert_allclose(jb.solve(a, b), np.linalg.solve(a, b), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(jb.solve(a, b2), np.linalg.solve(a, b2), rtol=1e-10, atol=1e-12)


def test_solve_needs_and_uses_pivoting():
    # a zero leading pivot: elimination without row swaps would divide by zero
    a = np.array([[0.0, 1.0, 2.0], [1.0, 0.0, 3.0], [4.0, -3.0, 8.0]])
    b = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(jb.solve(a, b), np.linalg.solve(a, b), rtol=1e-12)
    # tiny pivot: without pivoting the error is ~1e-4, with it machine precision
    a = np.array([[1e-12, 1.0], [1.0, 1.0]])
    np.testing.assert_allclose(jb.solve(a, np.array([1.0, 2.0])), np.linalg.solve(a, [1.0, 2.0]),
                               rtol=1e-14)


def test_solve_spd_matches_numpy_on_mass_matrix(brace, rng):
    for _ in range(3):
        m = np.asarray(jb.mass_matrix(brace, jnp.asarray(random_pose(rng))))
        b = rng.normal(size=18)
        np.testing.assert_allclose(jb.solve_spd(m, b), np.linalg.solve(m, b), rtol=1e-10)


def test_solve_vmaps_and_differentiates_like_lapack(rng):
    a = jnp.asarray(rng.normal(size=(8, 18, 18)))
    b = jnp.asarray(rng.normal(size=(8, 18)))
    lapack = jax.vmap(jnp.linalg.solve)
    np.testing.assert_allclose(jax.vmap(jb.solve)(a, b), lapack(a, b), rtol=1e-9, atol=1e-11)

    def loss(solver, a, b):
        return jnp.sum(jnp.sin(solver(a, b)))

    ga, gb = jax.grad(loss, argnums=(1, 2))(jb.solve, a[0], b[0])
    ra, rb = jax.grad(loss, argnums=(1, 2))(jnp.linalg.solve, a[0], b[0])
    np.testing.assert_allclose(ga, ra, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(gb, rb, rtol=1e-8, atol=1e-10)


def test_solve_rejects_bad_shapes():
    with pytest.raises(ValueError, match="expected a"):
        jb.solve(np.ones((3, 2)), np.ones(3))
    with pytest.raises(ValueError, match="expected a"):
        jb.solve(np.eye(3), np.ones(4))


def test_structured_solves_match_lapack_on_the_brace(brace, torso, rng):
    """J^T tau = F by block back-substitution and (M + M_T) x = b by block elimination
    agree with LAPACK on the dense 18 x 18 systems, values and gradients."""
    from jaxbrace._linalg import (
        gauss_jordan,
        solve_block_lower_bidiagonal_transpose,
        solve_block_tridiagonal_spd,
    )

    q = jnp.asarray(random_pose(rng))
    # jitted: eagerly, every primitive of the model and of the unrolled eliminations would be
    # compiled and dispatched on its own
    jac = jax.jit(jb.jacobian)(brace, q)
    mass = jax.jit(jb.mass_matrix)(brace, q) + jnp.diag(torso.mass.reshape(-1))
    f = jnp.asarray(rng.normal(size=18))
    np.testing.assert_allclose(jax.jit(solve_block_lower_bidiagonal_transpose)(jac, f),
                               np.linalg.solve(np.asarray(jac).T, f), rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(jax.jit(solve_block_tridiagonal_spd)(mass, f), np.linalg.solve(mass, f),
                               rtol=1e-11, atol=1e-14)
    for ours, ref, a in [(solve_block_lower_bidiagonal_transpose, lambda a, b: jnp.linalg.solve(a.T, b), jac),
                         (solve_block_tridiagonal_spd, jnp.linalg.solve, mass)]:
        loss = lambda s, a, b: jnp.sum(jnp.sin(s(a, b)))  # noqa: E731
        g_ours = jax.jit(jax.grad(lambda a, b: loss(ours, a, b), argnums=(0, 1)))(a, f)
        g_ref = jax.jit(jax.grad(lambda a, b: loss(ref, a, b), argnums=(0, 1)))(a, f)
        for x, y in zip(g_ours, g_ref):
            np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-9 * np.max(np.abs(y)))
    # for reverse mode (contraction_tangents) the derivatives use the elimination's own
    # factors: the same values bit for bit, the same derivatives to round-off
    from jaxbrace._linalg import contraction_tangents
    for solve, a in [(solve_block_lower_bidiagonal_transpose, jac), (solve_block_tridiagonal_spd, mass)]:
        loss = lambda a, b: jnp.sum(jnp.sin(solve(a, b)) * jnp.cos(a).sum())  # noqa: E731

        def evaluate():  # new functions per call: a jitted function's trace is cached across the context switch
            return [jax.jit(lambda a, b: solve(a, b))(a, f), *jax.jit(jax.grad(loss, argnums=(0, 1)))(a, f),
                    *jax.jit(jax.jacfwd(loss, argnums=(0, 1)))(a, f)]

        plain = evaluate()
        with contraction_tangents():
            factored = evaluate()
        assert np.array_equal(factored[0], plain[0])
        for x, y in zip(factored[1:], plain[1:]):
            np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-13 * np.max(np.abs(y)))
    # the batched Gauss-Jordan pivots: a zero leading entry
    a = np.array([[[0.0, 1.0, 2.0], [1.0, 0.0, 3.0], [4.0, -3.0, 8.0]]] * 2)
    b = np.ones((2, 3, 2))
    np.testing.assert_allclose(jax.jit(gauss_jordan)(a, b), np.linalg.solve(a, b), rtol=1e-12)


def _gauss_jordan_unrolled(a, b, pivoting):
    """The elimination of `gauss_jordan` written out column by column (its form until
    2026-12-25), static slices: the reference its loop must reproduce bit for bit."""
    from jaxbrace._layout_hints import reread
    from jaxbrace._linalg import mv

    n = a.shape[-1]
    m = jnp.concatenate([a, b], axis=-1)
    rows = jnp.arange(n)
    for j in range(n):
        e_j = (rows == j).astype(m.dtype)
        if pivoting and j < n - 1:
            candidates = jnp.where(rows >= j, jnp.abs(m[..., :, j]), -1.0)
            pick = (rows == jnp.argmax(candidates, axis=-1)[..., None]).astype(m.dtype)
            row_p = reread(mv(jnp.swapaxes(m, -1, -2), pick))
            m = m + (e_j - pick)[..., :, None] * (row_p[..., None, :] - m[..., j:j + 1, :])
        pivot_row = m[..., j:j + 1, :] / m[..., j:j + 1, j:j + 1]
        m = m - (m[..., :, j:j + 1] - e_j[:, None]) * pivot_row
    return m[..., :, n:]


def _gauss_jordan_cases(rng, pivoting):
    """(a, b) pairs: the brace's three 6 x 6 pivot blocks with 7 right-hand sides, an 18 x 18
    system, a batch of 3 x 3; symmetric positive-definite a without pivoting."""
    for shape, k in [((3, 6, 6), 7), ((18, 18), 3), ((2, 3, 3), 2)]:
        a = rng.normal(size=shape)
        if not pivoting:  # no row moves
            a = np.swapaxes(a, -1, -2) @ a + shape[-1] * np.eye(shape[-1])
        yield a, rng.normal(size=shape[:-1] + (k,))


@pytest.mark.parametrize("pivoting", [True, False])
def test_gauss_jordan_loop_solves_as_the_unrolled_elimination(rng, pivoting):
    """The column loop agrees with the unrolled elimination and with LAPACK, under jax.vmap
    and jb.vmap_minor too, and traces one column's step instead of n. (Here, under the
    suite's LLVM -O0 and older emitter, to round-off; with the command line's XLA settings
    bit for bit: the next test.)"""
    from jaxbrace._linalg import gauss_jordan

    def close(got, want, rtol=1e-12):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=rtol,
                                   atol=rtol * np.max(np.abs(want)))

    for a, b in _gauss_jordan_cases(rng, pivoting):
        got = jax.jit(lambda a, b: gauss_jordan(a, b, pivoting))(a, b)
        close(got, jax.jit(lambda a, b: _gauss_jordan_unrolled(a, b, pivoting))(a, b))
        close(got, np.linalg.solve(a, b), rtol=1e-9)
    a, b = next(_gauss_jordan_cases(rng, pivoting))
    for batching in (jax.vmap, jb.vmap_minor):
        batched = jax.jit(batching(lambda a, b: gauss_jordan(a, b, pivoting)))
        close(batched(a, b), np.linalg.solve(a, b), rtol=1e-9)
    for n in (6, 18):  # one column's step traced (twice with pivoting: the last column's)
        loop, unrolled = (traced_equations(jax.make_jaxpr(lambda a, b: fn(a, b, pivoting))(
            np.eye(n), np.ones((n, 1))).jaxpr) for fn in (gauss_jordan, _gauss_jordan_unrolled))
        assert 2.5 * loop < unrolled, (n, loop, unrolled)


_BIT_FOR_BIT_PROBE = """
import jax, numpy as np
import jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
from jaxbrace._linalg import gauss_jordan
{reference}
{cases}
rng = np.random.default_rng(20261213)
same = []
for pivoting in (True, False):
    for a, b in _gauss_jordan_cases(rng, pivoting):
        for batching in (lambda f: f, jax.vmap)[:a.ndim - 1]:  # vmap over the batches of matrices
            got = jax.jit(batching(lambda a, b: gauss_jordan(a, b, pivoting)))(a, b)
            want = jax.jit(batching(lambda a, b: _gauss_jordan_unrolled(a, b, pivoting)))(a, b)
            same.append(bool(np.array_equal(np.asarray(got), np.asarray(want))))
print(same)
"""


def test_gauss_jordan_loop_is_the_unrolled_elimination_bit_for_bit():
    """With XLA's default settings (the command line's; a fresh process without the suite's
    XLA_FLAGS), the loop's solutions are the unrolled elimination's bit for bit, batched or
    not: why the Euler rollout's records and gradients did not move when it replaced it
    (`benchmarks/bit_identity.py`; an RK4 rollout's moved by round-off)."""
    import inspect
    import os
    import subprocess
    import sys

    script = _BIT_FOR_BIT_PROBE.format(reference=inspect.getsource(_gauss_jordan_unrolled),
                                       cases=inspect.getsource(_gauss_jordan_cases))
    suite_only = ("XLA_FLAGS", jb._devices.FAST_COMPILE_ENV)
    env = {k: v for k, v in os.environ.items() if k not in suite_only}
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True)
    assert out.stdout.strip() == str([True] * 10), out.stdout + out.stderr[-2000:]


def test_contraction_tangents_change_the_derivatives_code_not_the_numbers(rng):
    """Inside contraction_tangents() the small products (mv, mm, the dynamics' cross
    product) are differentiated through contractions or written-out cotangents: same values
    bit for bit, the same derivatives to round-off in reverse mode, with either operand held
    fixed, and in forward mode for mv and mm; forward mode through the cross product's
    custom cotangents raises instead of computing anything."""
    from jaxbrace._dynamics import _cross
    from jaxbrace._linalg import contraction_tangents, mm, mv

    cases = [(mv, rng.normal(size=(4, 6, 6)), rng.normal(size=(4, 6))),
             (mm, rng.normal(size=(2, 3, 3)), rng.normal(size=(2, 3, 5))),
             (_cross, rng.normal(size=(3, 1, 3)), rng.normal(size=(3, 6, 3))),  # broadcasting
             (_cross, rng.normal(size=(6, 3)), rng.normal(size=(2, 1, 3)))]
    for product, a, b in cases:
        def loss(a_, b_):
            return jnp.sum(jnp.sin(product(a_, b_)) * jnp.cos(a_).sum())

        # (each derivative jitted, tests/conftest.py)
        plain_value = jax.jit(product)(a, b)
        plain_grad = jax.jit(jax.grad(loss, argnums=(0, 1)))(a, b)
        plain_fwd = jax.jit(jax.jacfwd(loss))(a, b)
        with contraction_tangents():  # (read when tracing: each jit below is a new function)
            value = jax.jit(lambda x, y: product(x, y))(a, b)
            grads = jax.jit(jax.grad(loss, argnums=(0, 1)))(a, b)
            grad_b_only = jax.jit(jax.grad(lambda b_: loss(a, b_)))(b)  # a is a constant: a symbolic zero
            if product is _cross:
                with pytest.raises(TypeError, match="forward-mode"):
                    jax.jit(jax.jacfwd(loss))(a, b)
                fwd = plain_fwd
            else:
                fwd = jax.jit(jax.jacfwd(loss))(a, b)
        assert np.array_equal(value, plain_value), product
        for g, h in [(grads[0], plain_grad[0]), (grads[1], plain_grad[1]), (fwd, plain_fwd),
                     (grad_b_only, plain_grad[1])]:
            assert g.shape == h.shape
            np.testing.assert_allclose(g, h, rtol=1e-13, atol=1e-13)
    assert np.allclose(_cross(cases[2][1], cases[2][2]), np.cross(cases[2][1], cases[2][2]), rtol=0, atol=1e-15)
