"""Small dense linear solves in plain XLA operations (no LAPACK custom call).

Why not `jnp.linalg.solve` inside the rollout: on CPU, jaxlib 0.10 factors a batch of
matrices (`lapack_dgetrf_ffi`) by splitting the batch over XLA's intra-op thread pool
and waiting, on a pool thread, for the pieces. Two such factorisations running at once
(the IDC's J^T and the plant's mass matrix, independent within one vmapped control
period) on a two-thread pool each hold a thread while waiting for work that can only
run on the other one: the process deadlocks with every thread idle (gdb: two
`ParallelBatchMap` waits under `LuDecomposition`; it hung the 125-patient benchmark
every time). Gaussian elimination written in array operations has no custom call, so it
cannot deadlock, and it vmaps and shards like any other jnp code; for a batch of 125
18 x 18 systems it is about as fast as the batched LAPACK call.

The elimination is unrolled over the n columns (n is static and small: 3, 6 or 18) and
works on the shrinking trailing block (~n^3/3 flops). Derivatives go through
`lax.custom_linear_solve`, as jnp.linalg.solve's do (implicit differentiation: a
tangent or cotangent costs one more solve, with a or a^T), instead of differentiating
through the elimination.
"""

import jax
import jax.numpy as jnp


def _eliminate(a, b, pivoting: bool):
    """x (n, k) with a x = b (n, k): elimination of the augmented [a | b], then back substitution.

    Step k works on the trailing n - k rows and brings the row with the largest |entry| of
    the leading column to the top with a one-hot swap, which under vmap stays a dense,
    fused operation (no gather or scatter).
    """
    n = a.shape[0]
    m = jnp.concatenate([a, b], axis=1)
    rows = []  # row k of [U | c]: (n - k + k_rhs,)
    for _ in range(n):
        if pivoting and m.shape[0] > 1:
            size = m.shape[0]
            pick = (jnp.arange(size) == jnp.argmax(jnp.abs(m[:, 0]))).astype(m.dtype)
            top = (jnp.arange(size) == 0).astype(m.dtype)
            m = m + jnp.outer(top - pick, pick @ m - m[0])
        rows.append(m[0])
        below = m[1:]
        m = below[:, 1:] - (below[:, 0] / m[0, 0])[:, None] * m[0, 1:][None, :]
    x = None
    for k in reversed(range(n)):
        rhs = rows[k][n - k:]
        if x is not None:
            rhs = rhs - rows[k][1:n - k] @ x
        xk = (rhs / rows[k][0])[None]
        x = xk if x is None else jnp.concatenate([xk, x])
    return x


def _check(a, b):
    n = a.shape[-1]
    if a.shape != (n, n) or b.ndim not in (1, 2) or b.shape[0] != n:
        raise ValueError(f"solve: expected a (n, n) and b (n,) or (n, k); got {a.shape} and {b.shape}")


def _linear_solve(a, b, pivoting: bool, symmetric: bool):
    a, b = jnp.asarray(a), jnp.asarray(b)
    _check(a, b)
    dtype = jnp.result_type(a, b)
    a, b = a.astype(dtype), b.astype(dtype)
    fixed = jax.lax.stop_gradient(a)

    def solver(matrix):
        def run(_, v):
            return _eliminate(matrix, v[:, None], pivoting)[:, 0] if v.ndim == 1 else _eliminate(matrix, v, pivoting)
        return run

    return jax.lax.custom_linear_solve(
        lambda x: a @ x, b, solve=solver(fixed),
        transpose_solve=None if symmetric else solver(fixed.T), symmetric=symmetric)


@jax.jit  # unrolled: many small ops, so compile once per shape even when called eagerly
def solve(a, b):
    """x with a x = b for a general non-singular a (n, n); b (n,) or (n, k).

    LU with partial (row) pivoting: LAPACK getrf/getrs' algorithm.
    """
    return _linear_solve(a, b, pivoting=True, symmetric=False)


@jax.jit
def solve_spd(a, b):
    """x with a x = b for a symmetric positive-definite a (n, n), e.g. a mass matrix.

    Elimination without pivoting, which is backward stable for SPD matrices (every pivot
    is a ratio of positive leading principal minors), at about half the cost of `solve`.
    """
    return _linear_solve(a, b, pivoting=False, symmetric=True)
