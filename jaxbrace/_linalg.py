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

`solve`'s elimination is unrolled over the n columns (n is static and small: 3, 6 or 18)
and works on the shrinking trailing block (~n^3/3 flops); the brace's structured solves
eliminate their 6 x 6 blocks by Gauss-Jordan steps in a loop (`gauss_jordan`).
Derivatives go through `lax.custom_linear_solve`, as jnp.linalg.solve's do (implicit
differentiation: a tangent or cotangent costs one more solve, with a or a^T), instead of
differentiating through the elimination; for reverse mode (`contraction_tangents`), the
brace's two structured solves instead keep the inverses of their 6 x 6 pivot blocks from
the same elimination, so that a cotangent costs matrix-vector products.
"""

import contextlib
import contextvars

import jax
import jax.numpy as jnp
from jax import lax
from jax.ad_checkpoint import checkpoint_name
from jax.custom_derivatives import SymbolicZero

from ._layout_hints import reread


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


# ---------------------------------------------------------------------------------------
# Batched Gauss-Jordan on small blocks and the brace's two structured solves.
#
# The rollout solves two 18 x 18 systems per step whose 6 x 6 block structure follows
# from the platforms: SGP k's legs depend only on rings k-1 and k, so
#   J   (legs x q) is block lower-bidiagonal: J^T tau = F is block back-substitution;
#   M   (q x q) is block-tridiagonal (platform k couples rings k-1 and k).
# Both reduce to a few 6 x 6 eliminations done at once for several blocks (a leading
# batch axis), so one step of XLA operations serves every block: 6 sequential steps for
# J^T, 12 for M, against 18 each (and ~10x the flops) for the dense 18 x 18 eliminations.
# Derivatives go through the arithmetic (plain array operations, so jvp, vjp, vmap and
# checkpointing work like on any jnp code).


UNROLL_MAX = 6  # contractions up to this length are written as multiply-adds


def with_dot_tangent(unrolled, contraction):
    """The bilinear product `unrolled(a, b)` with its derivative written by `contraction`.

    `unrolled` is a product written as elementwise multiply-adds (it fuses with its
    neighbours in the rollout's step); `contraction` is the same product as one einsum
    (or one broadcast product and sum, `_mm_multiply_reduce`).
    Evaluating, nothing changes. Differentiating, the tangent is
    contraction(da, b) + contraction(a, db) (a bilinear map's derivative), whose transpose
    is again one contraction per operand, where reverse mode through the multiply-adds
    gets a slice, a pad and an add per term, which XLA keeps as separate kernels. Measured
    on the 2000-step NPIC loss (remat, 2 cores): the backward step 608 -> 521 XLA
    operations, 0.54-0.82x the time (per-pair medians of three interleaved runs), 0.75x
    vmapped over 16 patients. Forward mode with many tangents prefers the multiply-adds
    (batched contractions run as loops: 1.4x slower with 9 tangents; a multiply-and-reduce
    tangent is no better there and slower under vmap), so the products take this form
    only while `contraction_tangents()` is on.
    """
    product = jax.custom_jvp(unrolled)

    def jvp(primals, tangents):
        (a, b), (da, db) = primals, tangents
        out = unrolled(a, b)
        # An operand that is not differentiated (a constant, a parameter held fixed)
        # comes as a symbolic zero: leave its term out rather than multiply zeros.
        terms = []
        if not isinstance(da, SymbolicZero):
            terms.append(contraction(da, b))
        if not isinstance(db, SymbolicZero):
            terms.append(contraction(a, db))
        if not terms:
            return out, jnp.zeros_like(out)
        return out, terms[0] if len(terms) == 1 else terms[0] + terms[1]

    product.defjvp(jvp, symbolic_zeros=True)
    return product


def cross_unrolled(a, b):
    """a x b over the last axis (broadcasting), as plain multiplies (fuses with its users)."""
    a0, a1, a2 = _components(a)
    b0, b1, b2 = _components(b)
    return jnp.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _components(v):
    """The entries of the last axis, each indexed once (each index is two traced equations:
    the unrolled products are most of a step's, and tracing time grows with them)."""
    return tuple(v[..., i] for i in range(v.shape[-1]))


def outer(u, v):
    """u v^T over the last axis (broadcasting): (..., n), (..., m) -> (..., n, m)."""
    return u[..., :, None] * v[..., None, :]


def _sum_to_shape(g, shape):
    """g summed over the axes that broadcasting added to an operand of `shape`."""
    lead = g.ndim - len(shape)
    g = jnp.sum(g, axis=tuple(range(lead))) if lead else g
    grown = tuple(i for i, (n, m) in enumerate(zip(g.shape, shape)) if m == 1 and n != 1)
    return jnp.sum(g, axis=grown, keepdims=True) if grown else g


def with_cotangents(product, cotangent_a, cotangent_b):
    """The bilinear, broadcasting `product(a, b)` with its reverse-mode cotangents written
    out: `cotangent_a(b, ct)` and `cotangent_b(a, ct)` (each in the broadcast shape, summed
    back to its operand's here). For a product whose transposed contraction XLA CPU would
    run as tiny library dots (the cross product's Levi-Civita form: 39 of the 59 dots of the
    NPIC gradient's backward step). A `jax.custom_vjp`: forward mode through it raises
    JAX's "can't apply forward-mode autodiff (jvp) to a custom_vjp function", so it is
    used only inside `contraction_tangents()`, which is for reverse mode.
    """
    fn = jax.custom_vjp(product)

    def forward(a, b):
        return product(a, b), (a, b)

    def backward(operands, ct):
        a, b = operands
        return (_sum_to_shape(cotangent_a(b, ct), jnp.shape(a)),
                _sum_to_shape(cotangent_b(a, ct), jnp.shape(b)))

    fn.defvjp(forward, backward)
    return fn


# x[..., j:j + 1] and a[..., :, j:j + 1] are one slice each, where x[..., None, j] traces a
# slice, a squeeze and a reshape: the same XLA computation, a sixth fewer equations per step
def _mv_unrolled(a, x):
    out = a[..., 0] * x[..., 0:1]
    for j in range(1, a.shape[-1]):
        out = out + a[..., j] * x[..., j:j + 1]
    return out


def _mv_contraction(a, x):
    return jnp.einsum("...ij,...j->...i", a, x)


def _mm_unrolled(a, b):
    out = a[..., :, 0:1] * b[..., 0:1, :]
    for j in range(1, a.shape[-1]):
        out = out + a[..., :, j:j + 1] * b[..., j:j + 1, :]
    return out


def trace_time_flag(name: str):
    """A flag that traced code reads: (setting, on): `setting(enabled=True)` a context
    manager (also a decorator) in force for what is traced within it, `on()` its value there."""
    flag = contextvars.ContextVar(name, default=False)

    @contextlib.contextmanager
    def setting(enabled: bool = True):
        token = flag.set(enabled)
        try:
            yield
        finally:
            flag.reset(token)

    return setting, flag.get


_contraction_tangents_setting, contraction_tangents_on = trace_time_flag("contraction_tangents")


def contraction_tangents():
    """Within this block, `mv` and `mm` are traced with contraction derivatives
    (`with_dot_tangent`), the dynamics' cross product with its cotangents written out
    (`with_cotangents`: forward mode through it raises) and the brace's two structured
    solves with derivatives by their own factors (`_factor_tangent_solve`), each through
    `reverse_mode_variant`: for code that will be differentiated in reverse mode only. The
    choice is made when a function is traced; evaluating is unchanged, bit for bit. Also a decorator (`contraction_tangents()(fn)`), as `simulate_trajectory`
    wraps its step when `Scenario.remat` is set. `contraction_tangents_on()`: whether it is in
    force."""
    return _contraction_tangents_setting()


def reverse_mode_variant(plain, reverse):
    """`plain(*args)`; traced inside `contraction_tangents()`, `reverse(*args)`: the same
    values with derivatives written for reverse mode."""
    def chosen(*args):
        return (reverse if contraction_tangents_on() else plain)(*args)
    return chosen


def small_product(unrolled, contraction):
    """`unrolled(a, b)`; traced inside `contraction_tangents()`, the same product with
    `contraction` derivatives (`with_dot_tangent`)."""
    return reverse_mode_variant(unrolled, with_dot_tangent(unrolled, contraction))


def mv(a, x):
    """(..., n, k) @ (..., k) -> (..., n).

    For k <= UNROLL_MAX as k elementwise multiply-adds: XLA fuses them with their
    neighbours, where a dot would be one more operation to launch per step (CPU) and a
    batch of tiny matrix products under vmap.
    """
    if a.shape[-1] > UNROLL_MAX:
        return _mv_contraction(a, x)
    return _mv_small(a, x)


_mv_small = small_product(_mv_unrolled, _mv_contraction)


def mm(a, b):
    """(..., n, k) @ (..., k, m) -> (..., n, m); for k <= UNROLL_MAX as k multiply-adds (see mv)."""
    if a.shape[-1] > UNROLL_MAX:
        return jnp.matmul(a, b)
    return _mm_small(a, b)


def _mm_multiply_reduce(a, b):
    """a @ b as a broadcast product summed over k: the contraction form of `mm`'s derivative.
    Its transpose is elementwise products and sums, which fuse; as `jnp.matmul` every
    batch of 3 x 3 products was a dot of its own (XLA CPU runs each as a library call).
    On the 2000-step NPIC gradient (remat): backward step 424 -> 382 XLA operations (dots
    88 -> 59), 0.96x the time (min of 21 interleaved runs), unchanged vmapped over 16
    patients, the same gradient bit for bit. Tried and slower: `mv` in this form (1.08x,
    with the cross product's tangent written as multiply-adds), the cross product as a
    Levi-Civita product and sum (1.5x vmapped over 16 patients)."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


_mm_small = small_product(_mm_unrolled, _mm_multiply_reduce)


def gauss_jordan(a, b, pivoting: bool = True):
    """x = a^-1 b for a batch of small systems, by Gauss-Jordan elimination.

    Args:
      a: (..., n, n) non-singular matrices (n static, small).
      b: (..., n, k) right-hand sides.
      pivoting: swap the row with the largest |entry| of column j (among rows >= j) to
        position j before eliminating column j (partial pivoting, for general a); without
        it (symmetric positive-definite a) every pivot is positive and no row moves.
    Returns:
      x (..., n, k).

    One elimination step per column clears the column above and below the pivot at once, so
    the n steps are all the sequential work (no back-substitution pass). The steps are a
    `lax.scan` over j (column and row j read by `dynamic_slice`), so XLA and LLVM compile
    one step instead of n: the values are those of the step written out n times with static
    slices, bit for bit under XLA's default settings (tests/test_linalg.py) and in the Euler
    rollouts and gradients of benchmarks/bit_identity.py (its seven fingerprints unchanged),
    to round-off elsewhere (the reproduction's RK4 rollouts, one-kernel, moved by up to
    1.7e-13 relative). Inside the rollout's one kernel the loop runs as fast (12.7 against
    13.2 us per step, median of 15 interleaved 10,000-step NPIC rollouts; vmap_minor over
    1,000 patients within noise, 6.3-6.8 against 5.9-6.7 us per patient-step). What it saves
    is compile work (2026-12-25): the step traced with 2,886 equations instead of 3,520,
    LLVM given 13 % fewer lines of IR for the rollout (45,400 -> 39,528) and 8 % fewer for
    the checkpointed gradient (113,799 -> 104,433); the 2,000-step gradient's lower +
    compile 11.2-14.5 s against 12.7-16.8 s (four fresh processes each, alternately, on a
    shared 2-core host).
    """
    n = a.shape[-1]
    m = jnp.concatenate([a, b], axis=-1)  # (..., n, n + k)
    rows = jnp.arange(n)

    def eliminate(m, j, pivot: bool):
        """m with column j cleared (j a traced index); row j swapped first if pivot."""
        e_j = (rows == j).astype(m.dtype)
        row_j = lax.dynamic_slice_in_dim(m, j, 1, axis=-2)  # (..., 1, n + k)
        if pivot:
            column = lax.dynamic_slice_in_dim(m, j, 1, axis=-1)[..., 0]  # (..., n)
            candidates = jnp.where(rows >= j, jnp.abs(column), -1.0)
            pick = (rows == jnp.argmax(candidates, axis=-1)[..., None]).astype(m.dtype)
            row_p = reread(mv(jnp.swapaxes(m, -1, -2), pick))  # the picked row
            m = m + (e_j - pick)[..., :, None] * (row_p[..., None, :] - row_j)
            row_j = lax.dynamic_slice_in_dim(m, j, 1, axis=-2)
        pivot_row = row_j / lax.dynamic_slice_in_dim(row_j, j, 1, axis=-1)  # (..., 1, n + k)
        # row j becomes pivot_row; every other row i loses m[i, j] * pivot_row.
        return m - (lax.dynamic_slice_in_dim(m, j, 1, axis=-1) - e_j[:, None]) * pivot_row

    # The columns as a loop (one step compiled once) rather than unrolled: ~n times less
    # code for LLVM, the same values but for round-off in some programs (see the docstring).
    # The last column has no row below it to swap in, so with pivoting it comes after the loop.
    n_looped = n - 1 if pivoting else n
    m, _ = lax.scan(lambda m, j: (eliminate(m, j, pivoting), None), m, jnp.arange(n_looped))
    if n_looped < n:
        m = eliminate(m, n - 1, False)
    return m[..., :, n:]


def _blocks(a, n_blocks: int):
    """(N, N) -> (n_blocks, n_blocks, N / n_blocks, N / n_blocks) view of a matrix's blocks."""
    size = a.shape[-1] // n_blocks
    return a.reshape(n_blocks, size, n_blocks, size).swapaxes(1, 2)


def _jt_back_substitution(jac, f, factors: bool = False):
    """tau with jac^T tau = f (see `solve_block_lower_bidiagonal_transpose`); with
    `factors`, (tau, (J_kk^-T, z)) for `_jt_apply_factors`: the same elimination carries
    the identity as six more right-hand sides (its other columns are unchanged, bit for bit)."""
    blocks = _blocks(jac, 3)  # [leg block, q block]
    diag_t = jnp.swapaxes(blocks[jnp.arange(3), jnp.arange(3)], -1, -2)  # (3, 6, 6) J_kk^T
    sub_t = jnp.swapaxes(blocks[jnp.arange(1, 3), jnp.arange(2)], -1, -2)  # (2, 6, 6) J_{k+1,k}^T
    coupling = jnp.concatenate([sub_t, jnp.zeros_like(sub_t[:1])])  # (3, 6, 6)
    columns = [f.reshape(3, 6, 1), coupling]
    if factors:
        columns.append(jnp.broadcast_to(jnp.eye(6, dtype=diag_t.dtype), diag_t.shape))
    x = gauss_jordan(diag_t, jnp.concatenate(columns, axis=-1), pivoting=True)  # (3, 6, 7 [+ 6])
    y, z = x[..., 0], x[..., 1:7]  # tau_k = y_k - z_k tau_{k+1}
    tau = _upper_sweep(y, z, mv)
    return (tau, (x[..., 7:], z)) if factors else tau


def _upper_sweep(y, z, product):
    """tau (18,) from tau_3 = y_3, tau_k = y_k - z_k tau_{k+1} (y (3, 6), z (3, 6, 6))."""
    tau3 = y[2]
    tau2 = y[1] - product(z[1], tau3)
    tau1 = y[0] - product(z[0], tau2)
    return jnp.concatenate([tau1, tau2, tau3])


def _jt_apply_factors(factors, r):
    """J^-T r (18,) from `_jt_back_substitution`'s factors: matrix-vector products only."""
    inverse_t, z = factors
    return _upper_sweep(_mv_contraction(inverse_t, r.reshape(3, 6)), z, _mv_contraction)


def _j_forward_substitution(jac, g):
    """x with jac x = g (block lower-bidiagonal jac): J_kk x_k = g_k - J_{k,k-1} x_{k-1}."""
    blocks = _blocks(jac, 3)
    diag = blocks[jnp.arange(3), jnp.arange(3)]  # (3, 6, 6)
    sub = blocks[jnp.arange(1, 3), jnp.arange(2)]  # (2, 6, 6) J_{k,k-1}, k = 1, 2
    coupling = jnp.concatenate([jnp.zeros_like(sub[:1]), sub])  # (3, 6, 6)
    rhs = jnp.concatenate([g.reshape(3, 6, 1), coupling], axis=-1)
    x = gauss_jordan(diag, rhs, pivoting=True)
    y, z = x[..., 0], x[..., 1:]  # x_k = y_k - z_k x_{k-1}
    x1 = y[0]
    x2 = y[1] - mv(z[1], x1)
    x3 = y[2] - mv(z[2], x2)
    return jnp.concatenate([x1, x2, x3])


def solve_block_lower_bidiagonal_transpose(jac, f):
    """tau with jac^T tau = f, for the brace's leg Jacobian (18, 18): block lower-bidiagonal
    in 6 x 6 blocks (legs of SGP k over the coordinates of rings k-1 and k).

    Args:
      jac: (18, 18) J = d leg_lengths / dq (only its diagonal and sub-diagonal blocks are read).
      f: (18,) generalised force (N, N m).
    Returns:
      tau (18,) leg forces (N).

    Block row k of J^T tau = f reads J_kk^T tau_k + J_{k+1,k}^T tau_{k+1} = f_k: one batched
    pivoted Gauss-Jordan gives J_kk^-T [f_k | J_{k+1,k}^T] for every k, then tau follows from
    the last platform down (two 6 x 6 mat-vecs). Derivatives by implicit differentiation
    (`lax.custom_linear_solve`, as `solve`): the transposed system J x = g is the same
    elimination run forwards; in reverse mode (`contraction_tangents`) by the elimination's
    own factors instead (`_factor_tangent_solve`).
    """
    return _jt_solve(jnp.asarray(jac), jnp.asarray(f))


def _jt_implicit(jac, f):
    fixed = jax.lax.stop_gradient(jac)
    return jax.lax.custom_linear_solve(
        lambda x: mv(jac.T, x), f,
        solve=lambda _, v: _jt_back_substitution(fixed, v),
        transpose_solve=lambda _, v: _j_forward_substitution(fixed, v))


def _tridiagonal_elimination(a, b, factors: bool = False):
    """x with a x = b (see `solve_block_tridiagonal_spd`); with `factors`, (x, factors) for
    `_tridiagonal_apply_factors`: the eliminations carry the identity as more right-hand
    sides (their other columns are unchanged, bit for bit)."""
    blocks = _blocks(a, 3)
    bb = b.reshape(3, 6)
    outer = jnp.stack([blocks[0, 0], blocks[2, 2]])  # (2, 6, 6)
    couple = jnp.stack([blocks[0, 1], blocks[2, 1]])  # (2, 6, 6) a_12, a_32
    eye = jnp.eye(6, dtype=outer.dtype)
    columns = [couple, jnp.stack([bb[0], bb[2]])[..., None]]
    if factors:
        columns.append(jnp.broadcast_to(eye, outer.shape))
    reduced = gauss_jordan(outer, jnp.concatenate(columns, axis=-1), pivoting=False)
    xc, y = reduced[..., :6], reduced[..., 6]  # a_kk^-1 a_k2, a_kk^-1 b_k
    back = jnp.stack([blocks[1, 0], blocks[1, 2]])  # a_21, a_23
    schur = blocks[1, 1] - jnp.sum(mm(back, xc), axis=0)
    r = bb[1] - jnp.sum(mv(back, y), axis=0)
    columns = [r[:, None]] + ([eye] if factors else [])
    middle = gauss_jordan(schur, jnp.concatenate(columns, axis=-1), pivoting=False)
    x = _outer_rings_back(y, xc, middle[:, 0], mv)
    return (x, (reduced[..., 7:], xc, back, middle[:, 1:])) if factors else x


def _outer_rings_back(y, xc, x2, product):
    """x (18,) from the middle ring's x2 (6,): x_k = y_k - (a_kk^-1 a_k2) x2, k = 1, 3."""
    x13 = y - product(xc, x2)
    return jnp.concatenate([x13[0], x2, x13[1]])


def _tridiagonal_apply_factors(factors, r):
    """a^-1 r (18,) from `_tridiagonal_elimination`'s factors (a_kk^-1 for the outer rings,
    a_kk^-1 a_k2, [a_21, a_23], S^-1): the same block elimination by matrix-vector products."""
    outer_inverse, xc, back, schur_inverse = factors
    rr = r.reshape(3, 6)
    y = _mv_contraction(outer_inverse, jnp.stack([rr[0], rr[2]]))
    x2 = _mv_contraction(schur_inverse, rr[1] - jnp.sum(_mv_contraction(back, y), axis=0))
    return _outer_rings_back(y, xc, x2, _mv_contraction)


SOLVE_FACTORS = "linear_solve_factors"  # checkpoint name of a factor-tangent solve's (x, factors)


def _factor_tangent_solve(solve_with_factors, apply_factors, tangent_matvec):
    """x = solve(a, b) whose derivative reuses the elimination's own factors:
    x' = a^-1 (b' - a' x), applied by `apply_factors` (matrix-vector products), so that
    reverse mode transposes a few products instead of running a transposed elimination.
    The jvp rule names (x, factors) `SOLVE_FACTORS`, so that a checkpoint policy can keep
    them and the backward step needs no elimination at all: on the 2000-step NPIC loss
    (remat, 2 cores) the backward step 531 -> 424 XLA operations, the forward pass 166 ->
    177 (the saved values), the gradient 0.91x the time (min of 9 interleaved runs), its
    memory 0.107 -> 0.293 GiB for 16 patients x 3000 steps.

    Args:
      solve_with_factors: (a, b) -> (x, factors); x bit for bit the plain solve's.
      apply_factors: (factors, r) -> a^-1 r, linear in r.
      tangent_matvec: (a', x) -> a' x, for the system's own a (a = J^T for the legs).
    """
    @jax.custom_jvp
    def solve(a, b):
        return solve_with_factors(a, b)[0]

    @solve.defjvp
    def _(primals, tangents):
        (a, b), (da, db) = primals, tangents
        x, factors = checkpoint_name(solve_with_factors(a, b), SOLVE_FACTORS)
        return x, apply_factors(factors, db - tangent_matvec(da, x))

    return solve


_jt_solve = reverse_mode_variant(_jt_implicit, _factor_tangent_solve(
    lambda jac, f: _jt_back_substitution(jac, f, factors=True), _jt_apply_factors,
    lambda djac, tau: jnp.einsum("ji,j->i", djac, tau)))  # (d J)^T tau


def solve_block_tridiagonal_spd(a, b):
    """x with a x = b for a symmetric positive-definite, block-tridiagonal a (18, 18) in
    3 x 3 blocks of 6 x 6 (the brace's mass matrix plus the torso's); b (18,).

    The outer rings are eliminated first, both in one batched Gauss-Jordan
    (a_kk^-1 [a_k2 | b_k], k = 1, 3), leaving the 6 x 6 Schur complement of the middle
    ring, S = a_22 - a_21 a_11^-1 a_12 - a_23 a_33^-1 a_32 (SPD), then one more.
    No pivoting: positive pivots throughout, as for a Cholesky factorisation.
    Derivatives by implicit differentiation (`lax.custom_linear_solve`, symmetric); in
    reverse mode (`contraction_tangents`) by the eliminations' own factors instead
    (`_factor_tangent_solve`).
    """
    return _tridiagonal_solve(jnp.asarray(a), jnp.asarray(b))


def _tridiagonal_implicit(a, b):
    fixed = jax.lax.stop_gradient(a)
    return jax.lax.custom_linear_solve(
        lambda x: mv(a, x), b, solve=lambda _, v: _tridiagonal_elimination(fixed, v), symmetric=True)


_tridiagonal_solve = reverse_mode_variant(_tridiagonal_implicit, _factor_tangent_solve(
    lambda a, b: _tridiagonal_elimination(a, b, factors=True), _tridiagonal_apply_factors,
    lambda da, x: jnp.einsum("ij,j->i", da, x)))
