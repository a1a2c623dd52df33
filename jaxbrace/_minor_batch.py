"""`vmap_minor`: `jax.vmap` with the batch as the LAST (minor) axis of every array inside.

`jax.vmap` puts the batch on the leading axis, so the brace's kernels loop over axes of 3,
6 and 18 for every patient and do not vectorise. `vmap_minor(fn)` computes the same values
as `jax.vmap(fn)` (to round-off: sums fuse in another order) by evaluating fn's jaxpr
with a trailing batch axis on every batched value; the model code is not rewritten, only
this interpreter knows the layout. Rules (a batched value of sample shape s is s + (B,)):
  elementwise operations: unbatched operands broadcast to s + (B,);
  a batched predicate broadcast (by an elementwise operation or broadcast_in_dim) over
  BROADCAST_ONCE_MIN or more times its size is first computed in a kernel of its own
  (`_computed_once`: XLA would evaluate it again for every element);
  broadcast, reshape, squeeze, slice, pad, transpose, reductions, argmax/argmin, and a
  dynamic_slice whose start is not batched: the same operation with the batch axis
  appended to their parameters;
  sin and cos, and the values the model marks with `_layout_hints.reread`: divided by
  exactly 1 (`_kept_in_a_kernel`), so that XLA computes them once instead of in every
  consumer (it copies cheap producers into each read of their elements);
  concatenate and stack: each operand written into a zero buffer (dynamic_update_slice):
  XLA's concatenate kernels along a non-minor axis do not vectorise; a stack or
  concatenate only reduced over other axes (the legs' moments, the point forces' [f, arm x f])
  is never written: its operands are reduced one by one and those results joined
  (`_deferred_joins`; an operand read elsewhere too only if it is a `reread` value);
  reductions over at most UNROLL_REDUCTION_MAX elements and dot_general: products and sums
  of slices in index order (XLA sends a reduce over a non-minor axis to YNNPACK kernels,
  ~10x slower here);
  jit, custom_jvp / custom_vjp calls, custom_linear_solve (its `solve`): bodies
  interpreted inline, so values, not custom derivatives, are what this preserves
  (differentiating the result differentiates the arithmetic); a one-kernel call
  (`_one_kernel.one_kernel_call`, the step of a rollout traced here) interpreted inside a
  call that stays marked, so XLA CPU still compiles it as one function;
  scan: its body interpreted, every carry and output batched;
  anything else (gather, scatter, random bits, while, cond, ...): the batch moved to the
  front, the operation batched by `jax.vmap`, moved back.
It reads jaxpr primitives by name and parameter, so it is tied to the pinned jax
(tests/test_minor_batch.py checks it against jax.vmap). Speed: benchmarks/minor_vmap_probe.py
and results/bench/README.md.
"""

import collections
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax._src import source_info_util  # name scopes of the interpreted equations
from jax.extend import core as jcore

from ._devices import shard_batch
from ._layout_hints import REREAD
from ._one_kernel import batch_minor_trace, is_one_kernel_call, one_kernel_call

_ELEMENTWISE = frozenset("""
    abs acos acosh add add_any and asin asinh atan atan2 atanh cbrt ceil clamp conj copy
    copy_p cos cosh div eq erf erf_inv erfc exp exp2 expm1 floor ge gt imag integer_pow
    is_finite le log log1p logistic lt max min mul ne neg nextafter not or pow real
    reduce_precision rem round rsqrt select_n shift_left shift_right_arithmetic
    shift_right_logical sign sin sinh sqrt square stop_gradient sub tan tanh xor
    convert_element_type population_count
""".split())
_REDUCTIONS = frozenset("reduce_sum reduce_max reduce_min reduce_prod reduce_and reduce_or argmax argmin".split())
_UNROLLED_REDUCTIONS = {"reduce_sum": lax.add, "reduce_max": lax.max, "reduce_min": lax.min,
                        "reduce_prod": lax.mul, "reduce_and": lax.bitwise_and, "reduce_or": lax.bitwise_or}
UNROLL_REDUCTION_MAX = 32  # reductions over at most this many elements become fused adds
_COPIED_BY_XLA = frozenset(("sin", "cos"))  # costly, counted cheap by XLA's fusion: `_kept_in_a_kernel`
BROADCAST_ONCE_MIN = 16  # a batched predicate spread over this many times its size: _computed_once
_INLINED = {"jit": "jaxpr", "pjit": "jaxpr", "closed_call": "call_jaxpr", "core_call": "call_jaxpr",
            "custom_jvp_call": "call_jaxpr", "custom_vjp_call": "call_jaxpr",
            "remat": "jaxpr", "checkpoint": "jaxpr"}


def _broadcast_to_batch(x, batched: bool, core_shape, size: int):
    """x as an array of shape core_shape + (size,).

    x has sample shape () or one of core_shape's rank (size-1 axes broadcast, as lax's
    elementwise operations do); batched, its last axis is the batch.
    """
    x = jnp.asarray(x)
    target = tuple(core_shape) + (size,)
    if x.shape == target and batched:
        return x
    rank = x.ndim - 1 if batched else x.ndim
    dims = tuple(range(rank)) if rank == len(core_shape) else ()
    if rank not in (0, len(core_shape)):
        raise ValueError(f"vmap_minor: cannot broadcast sample shape {x.shape} to {tuple(core_shape)}")
    return lax.broadcast_in_dim(x, target, dims + ((len(core_shape),) if batched else ()))


def _sample_shape(x, batched: bool):
    shape = np.shape(x)
    return shape[:-1] if batched else shape


def _all_batched(vals, flags, size):
    """Every value with the batch as its last axis (unbatched ones broadcast)."""
    return [_broadcast_to_batch(v, f, _sample_shape(v, f), size) for v, f in zip(vals, flags)]


def _computed_once(pred):
    """A boolean array, the same values, in a kernel of its own before it is broadcast.

    XLA copies a cheap producer into each of its consumers; a predicate broadcast over a
    larger array (the rollout's freeze select: one flag per patient over the 261 floats of
    the carry) would then be evaluated again for every element, here the whole divergence
    test (~80 operations; 6 % of a step at 100 patients). XLA does not copy an operation it
    counts as expensive, such as a square root, into a consumer that reuses its elements;
    sqrt(0) = 0 and sqrt(1) = 1 exactly, so the values are unchanged.
    """
    return lax.sqrt(pred.astype(jnp.float64)) > 0.5


def _once_if_spread(x, batched: bool, sample_shape):
    """x, through `_computed_once` if it is a batched predicate about to be broadcast to
    sample_shape, BROADCAST_ONCE_MIN or more times its own size."""
    if batched and x.dtype == jnp.bool_ and (
            math.prod(sample_shape) >= BROADCAST_ONCE_MIN * math.prod(_sample_shape(x, batched))):
        return _computed_once(x)
    return x


def _kept_in_a_kernel(x):
    """x, the same values, computed in a kernel of its own: divided by exactly 1.

    XLA's fusion counts multiply-adds, sin and cos as cheap and copies such a producer into
    every consumer, so a consumer that reads each of x's elements several times computes
    them again each time (the rotations' sin and cos were evaluated for each of the 27
    entries per ring they feed; a picked row of the pivoting for each entry it updates).
    A division it counts as expensive and keeps in a kernel of its own. The divisor
    (x != x) * 0 + 1 is exactly 1 for every x, NaN and inf included (0 or 1, times 0, plus
    1), and XLA folds neither x != x nor a float times 0.
    """
    return x / ((x != x).astype(x.dtype) * 0.0 + 1.0)


def _elementwise(prim, vals, flags, params, size):
    core = np.broadcast_shapes(*(_sample_shape(v, f) for v, f in zip(vals, flags)))
    vals = [_broadcast_to_batch(_once_if_spread(v, f, core), f, core, size)
            for v, f in zip(vals, flags)]
    out = prim.bind(*vals, **params)
    if prim.name in _COPIED_BY_XLA and flags[0] and jnp.issubdtype(out.dtype, jnp.floating):
        return _kept_in_a_kernel(out)
    return out


def _fallback(prim, vals, flags, params, size):
    """vmap's own rule for `prim`, with the batch moved to the front and back."""
    bind_params = prim.get_bind_params(params)
    front = [jnp.moveaxis(v, -1, 0) if f else v for v, f in zip(vals, flags)]
    out = jax.vmap(lambda *a: prim.bind(*a, **bind_params),
                   in_axes=[0 if f else None for f in flags], axis_size=size)(*front)
    if prim.multiple_results:
        return [jnp.moveaxis(o, 0, -1) for o in out]
    return jnp.moveaxis(out, 0, -1)


def _unrolled_reduce(x, axes, combine):
    """Reduce a batched x (..., B) over `axes` (sample axes) by combining its slices in
    index order: elementwise operations that fuse with their producers (XLA would run a
    reduce over a non-minor axis as a kernel of its own)."""
    for axis in sorted(axes, reverse=True):
        parts = [lax.index_in_dim(x, i, axis, keepdims=False) for i in range(x.shape[axis])]
        x = parts[0]
        for part in parts[1:]:
            x = combine(x, part)
    return x


def _dot_general(lhs, rhs, flags, params, size):
    """dot_general of batched operands as a broadcast product and (fused) sum."""
    (lc, rc), (lb, rb) = params["dimension_numbers"]
    lhs_core, rhs_core = _sample_shape(lhs, flags[0]), _sample_shape(rhs, flags[1])
    lhs = _broadcast_to_batch(lhs, flags[0], lhs_core, size)
    rhs = _broadcast_to_batch(rhs, flags[1], rhs_core, size)
    lf = [d for d in range(len(lhs_core)) if d not in lc and d not in lb]
    rf = [d for d in range(len(rhs_core)) if d not in rc and d not in rb]
    nb, nlf, nrf, nc = len(lb), len(lf), len(rf), len(lc)
    shape = ([lhs_core[d] for d in lb] + [lhs_core[d] for d in lf] + [rhs_core[d] for d in rf]
             + [lhs_core[d] for d in lc] + [size])
    contract = list(range(nb + nlf + nrf, nb + nlf + nrf + nc))
    lhs_pos = {**{d: i for i, d in enumerate(lb)}, **{d: nb + i for i, d in enumerate(lf)},
               **{d: contract[i] for i, d in enumerate(lc)}}
    rhs_pos = {**{d: i for i, d in enumerate(rb)}, **{d: nb + nlf + i for i, d in enumerate(rf)},
               **{d: contract[i] for i, d in enumerate(rc)}}
    lhs_dims = [lhs_pos[d] for d in range(len(lhs_core))] + [len(shape) - 1]
    rhs_dims = [rhs_pos[d] for d in range(len(rhs_core))] + [len(shape) - 1]
    lhs_sorted = sorted(range(len(lhs_dims)), key=lambda i: lhs_dims[i])
    rhs_sorted = sorted(range(len(rhs_dims)), key=lambda i: rhs_dims[i])
    a = lax.broadcast_in_dim(lax.transpose(lhs, lhs_sorted), shape, sorted(lhs_dims))
    b = lax.broadcast_in_dim(lax.transpose(rhs, rhs_sorted), shape, sorted(rhs_dims))
    out_type = params.get("preferred_element_type") or jnp.result_type(lhs, rhs)
    product = (a * b).astype(out_type)
    if int(np.prod([shape[d] for d in contract])) <= UNROLL_REDUCTION_MAX:
        return _unrolled_reduce(product, contract, lax.add)
    return jnp.sum(product, axis=tuple(contract))


def _linear_solve(vals, flags, params, size):
    """custom_linear_solve evaluates its `solve` jaxpr on (solve's constants, b)."""
    lengths = list(params["const_lengths"])
    jaxprs = params["jaxprs"]
    start = lengths[0] + lengths[1]  # matvec, vecmat, solve, transpose_solve
    stop = start + lengths[2]
    n_consts = sum(lengths)
    args = list(vals[start:stop]) + list(vals[n_consts:])
    arg_flags = list(flags[start:stop]) + list(flags[n_consts:])
    outs, out_flags = _eval(jaxprs.solve.jaxpr, jaxprs.solve.consts, args, arg_flags, size)
    return _all_batched(outs, out_flags, size)


_JOIN_AXIS = {"stack": "axis", "concatenate": "dimension"}  # each join's axis parameter


def _join_operands(name, vals, flags, params, size):
    """(the operands of a stack / concatenate, batched; its axis). A stack's operands
    broadcast to their common sample shape and do not have the new axis yet."""
    if name == "stack":
        core = np.broadcast_shapes(*(_sample_shape(v, f) for v, f in zip(vals, flags)))
        return [_broadcast_to_batch(v, f, core, size) for v, f in zip(vals, flags)], params["axis"]
    return _all_batched(vals, flags, size), params["dimension"]


def _joined(name, vals, flags, params, size):
    """concatenate / stack as writes of each operand into a zero buffer
    (dynamic_update_slice): XLA's concatenate kernels over a non-minor axis did not
    vectorise (the whole step 1.4x slower that way: benchmarks/minor_vmap_probe.py)."""
    ops, axis = _join_operands(name, vals, flags, params, size)
    if name == "stack":
        ops = [lax.expand_dims(op, (axis,)) for op in ops]
    shape = list(ops[0].shape)
    shape[axis] = sum(op.shape[axis] for op in ops)
    out, start = jnp.zeros(shape, jnp.result_type(*ops)), 0
    for op in ops:
        index = [0] * len(shape)
        index[axis] = start
        out = lax.dynamic_update_slice(out, op.astype(out.dtype), index)
        start += op.shape[axis]
    return out


def _unrolled_reduce_of_join(join, axes, combine, size):
    """A reduction over sample `axes` of a stack / concatenate along another axis, as the
    join of its operands' reductions: each output the same elements combined in the same
    order as `_unrolled_reduce` of the joined array, without writing that array (XLA keeps
    a dynamic_update_slice's buffer in memory; its producers fuse into a reduction)."""
    name, vals, flags, params = join
    ops, axis = _join_operands(name, vals, flags, params, size)
    op_axes = [a - (a > axis) for a in axes] if name == "stack" else list(axes)
    reduced = [_unrolled_reduce(op, op_axes, combine) for op in ops]
    joined_axis = axis - sum(a < axis for a in axes)
    return _joined(name, reduced, [True] * len(reduced), {_JOIN_AXIS[name]: joined_axis}, size)


def _is_reread(eqn):
    """Whether eqn is a `_layout_hints.reread` call."""
    return eqn.primitive.name in ("jit", "pjit") and eqn.params.get("name") == REREAD


def _deferred_joins(jaxpr):
    """The stack / concatenate equations of jaxpr that `_eval` leaves unevaluated: those
    whose one consumer is an unrolled reduction over other axes and whose operands have no
    other consumer or are `reread` values (computed in a kernel of their own), so that
    reducing the operands one by one (`_unrolled_reduce_of_join`) computes nothing twice.
    -> the set of their output variables."""
    uses = collections.Counter(v for e in jaxpr.eqns for v in e.invars if isinstance(v, jcore.Var))
    uses.update(v for v in jaxpr.outvars if isinstance(v, jcore.Var))
    consumer = {v: e for e in jaxpr.eqns for v in e.invars if isinstance(v, jcore.Var) and uses[v] == 1}
    # computed once: may be read again (a transposed reread, in a gradient, may have no output)
    kept = {v for e in jaxpr.eqns if _is_reread(e) for v in e.outvars}
    deferred = set()
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name not in _JOIN_AXIS or uses[eqn.outvars[0]] != 1:
            continue
        reduction = consumer.get(eqn.outvars[0])
        if reduction is None or reduction.primitive.name not in _UNROLLED_REDUCTIONS:
            continue
        axes, shape = reduction.params["axes"], eqn.outvars[0].aval.shape
        axis = eqn.params[_JOIN_AXIS[name]]
        if (axis not in axes and math.prod(shape[a] for a in axes) <= UNROLL_REDUCTION_MAX
                and all(uses[v] == 1 or v in kept for v in eqn.invars if isinstance(v, jcore.Var))):
            deferred.add(eqn.outvars[0])
    return deferred


def _rule(prim, vals, flags, params, size):
    """The batched outputs of one equation (every output batched)."""
    name = prim.name
    x = vals[0]
    if name in _ELEMENTWISE:
        return _elementwise(prim, vals, flags, params, size)
    if name == "bitcast_convert_type" and jnp.dtype(params["new_dtype"]).itemsize == x.dtype.itemsize:
        return _elementwise(prim, vals, flags, params, size)
    if name == "broadcast_in_dim" and len(vals) == 1:
        shape = tuple(params["shape"])
        x = _once_if_spread(x, flags[0], shape)
        return prim.bind(x, **{**params, "shape": shape + (size,),
                               "broadcast_dimensions": tuple(params["broadcast_dimensions"]) + (len(shape),)})
    if name == "reshape" and len(vals) == 1 and params.get("dimensions") is None:
        return prim.bind(x, **{**params, "new_sizes": tuple(params["new_sizes"]) + (size,)})
    if name == "squeeze":
        return prim.bind(x, **params)
    if name == "slice":
        strides = params["strides"]
        return prim.bind(x, start_indices=tuple(params["start_indices"]) + (0,),
                         limit_indices=tuple(params["limit_indices"]) + (size,),
                         strides=None if strides is None else tuple(strides) + (1,))
    if name == "dynamic_slice" and flags[0] and not any(flags[1:]) and len(vals) == x.ndim > 1:
        # a slice at the same (unbatched) place in every sample: gauss_jordan's column j
        batch_start = jnp.zeros((), vals[1].dtype)
        sizes = tuple(params["slice_sizes"]) + (size,)
        return prim.bind(x, *vals[1:], batch_start, slice_sizes=sizes)
    if name == "transpose":
        perm = tuple(params["permutation"])
        return prim.bind(x, permutation=perm + (len(perm),))
    if name in _UNROLLED_REDUCTIONS and int(np.prod([x.shape[a] for a in params["axes"]])) <= UNROLL_REDUCTION_MAX:
        return _unrolled_reduce(x, params["axes"], _UNROLLED_REDUCTIONS[name])
    if name in _REDUCTIONS:
        return prim.bind(x, **params)
    if name == "dot_general":
        return _dot_general(vals[0], vals[1], flags, params, size)
    if name == "pad" and flags[0] and not flags[1]:
        return prim.bind(x, vals[1], padding_config=tuple(params["padding_config"]) + ((0, 0, 0),))
    if name in ("concatenate", "stack"):
        return _joined(name, vals, flags, params, size)
    if name == "optimization_barrier":
        return prim.bind(*_all_batched(vals, flags, size), **params)
    return _fallback(prim, vals, flags, params, size)


def _scan(vals, flags, params, size):
    n_consts, n_carry = params["num_consts"], params["num_carry"]
    body = params["jaxpr"]
    consts, flags_c = vals[:n_consts], flags[:n_consts]
    carry0 = _all_batched(vals[n_consts:n_consts + n_carry], flags[n_consts:n_consts + n_carry], size)
    xs, flags_x = vals[n_consts + n_carry:], flags[n_consts + n_carry:]

    def step(carry, x):
        outs, out_flags = _eval(body.jaxpr, body.consts, list(consts) + list(carry) + list(x),
                                list(flags_c) + [True] * n_carry + list(flags_x), size)
        outs = _all_batched(outs, out_flags, size)
        return outs[:n_carry], outs[n_carry:]

    carry, ys = lax.scan(step, carry0, xs, length=params["length"], reverse=params["reverse"],
                         unroll=params["unroll"])
    return list(carry) + list(ys)


def _equation(eqn, vals, in_flags, size):
    """One equation's (outputs, their batched flags)."""
    prim, params = eqn.primitive, eqn.params
    if not any(in_flags):
        outs = prim.bind(*vals, **prim.get_bind_params(params))
        outs = outs if prim.multiple_results else [outs]
        return outs, [False] * len(outs)
    if prim.name in _INLINED and _INLINED[prim.name] in params:
        inner = params[_INLINED[prim.name]]
        inner_jaxpr, inner_consts = (inner.jaxpr, inner.consts) if hasattr(inner, "consts") else (inner, ())
        if is_one_kernel_call(eqn):  # kept a call of its own, its body batch-minor inside
            return _one_kernel_equation(inner_jaxpr, inner_consts, vals, in_flags, size)
        outs, out_flags = _eval(inner_jaxpr, inner_consts, vals, in_flags, size)
        if _is_reread(eqn):
            outs = [_kept_in_a_kernel(o) if f and jnp.issubdtype(o.dtype, jnp.floating) else o
                    for o, f in zip(outs, out_flags)]
        return outs, out_flags
    if prim.name == "custom_linear_solve":
        outs = _linear_solve(vals, in_flags, params, size)
    elif prim.name == "scan":
        outs = _scan(vals, in_flags, params, size)
    else:
        outs = _rule(prim, list(vals), list(in_flags), params, size)
        outs = outs if prim.multiple_results else [outs]
    return outs, [True] * len(outs)


def _one_kernel_equation(jaxpr, consts, vals, in_flags, size):
    """A one-kernel call's body interpreted batch-minor inside a `one_kernel_call` of its
    own, so that it stays one XLA CPU function: (outputs, their batched flags)."""
    out_flags = []

    def body(*args):
        outs, flags = _eval(jaxpr, consts, list(args), list(in_flags), size)
        out_flags.extend(flags)
        return list(outs)

    return one_kernel_call(body, *vals), out_flags


def _eval(jaxpr, consts, args, flags, size):
    """Evaluate `jaxpr` on args (batched ones with a trailing axis of `size`):
    (outputs, their batched flags)."""
    env = {}

    def read(v):
        if isinstance(v, jcore.Literal):
            return v.val, False
        return env[v]

    for var, val in zip(jaxpr.constvars, consts):
        env[var] = (val, False)
    for var, val, flag in zip(jaxpr.invars, args, flags):
        env[var] = (val, flag)
    # stacks and concatenates only summed over (the legs' moments): their operands'
    # reductions are joined instead, so the joined array is never written
    deferred, joins = _deferred_joins(jaxpr), {}  # joins: output variable -> its operands
    for eqn in jaxpr.eqns:
        first = eqn.invars[0] if eqn.invars else None
        join = joins.pop(first) if isinstance(first, jcore.Var) and first in joins else None
        if join is None:
            vals, in_flags = zip(*(read(v) for v in eqn.invars)) if eqn.invars else ((), ())
            if eqn.outvars and eqn.outvars[0] in deferred and any(in_flags):  # for its reduction
                joins[eqn.outvars[0]] = (eqn.primitive.name, vals, in_flags, eqn.params)
                continue
        # the equation's name scopes and traceback carry over, as in jax's own
        # eval_jaxpr, so profiles and HLO metadata name the model's functions
        name_stack = source_info_util.current_name_stack() + eqn.source_info.name_stack
        with source_info_util.user_context(eqn.source_info.traceback, name_stack=name_stack), eqn.ctx.manager:
            if join is not None:
                outs, out_flags = [_unrolled_reduce_of_join(
                    join, eqn.params["axes"], _UNROLLED_REDUCTIONS[eqn.primitive.name], size)], [True]
            else:
                outs, out_flags = _equation(eqn, vals, in_flags, size)
        for var, val, flag in zip(eqn.outvars, outs, out_flags):
            if not isinstance(var, jcore.DropVar):
                env[var] = (val, flag)
    return zip(*(read(v) for v in jaxpr.outvars)) if jaxpr.outvars else ((), ())


def _leaf_axes(arg, axes):
    """0 / None for each leaf of one positional argument (axes: 0, None or a pytree
    prefix of the argument with 0 / None at its leaves)."""
    if axes is None or isinstance(axes, int):
        return [axes] * len(jax.tree.leaves(arg))
    per_subtree = jax.tree.map(lambda ax, sub: [ax] * len(jax.tree.leaves(sub)), axes, arg,
                               is_leaf=lambda v: v is None)
    return [ax for group in jax.tree.leaves(per_subtree, is_leaf=lambda v: isinstance(v, list))
            for ax in group]


def vmap_minor(fn, in_axes=0):
    """`jax.vmap(fn, in_axes)` (batch axis 0 of the batched inputs and of every output),
    evaluated with the batch as the minor axis inside (the rules: module docstring).

    in_axes: per positional argument 0 (batched on its leading axis), None (shared), or a
    pytree prefix of 0 / None over the argument's leaves. A `jb.simulate` that fn calls on
    its own arguments compiles each step as one XLA CPU function, as on arrays
    (`jb.rollout_one_kernel`; ~0.6x the time of the per-kernel batch).
    """
    def batched(*args):
        axes = in_axes if isinstance(in_axes, (tuple, list)) else (in_axes,) * len(args)
        if len(axes) != len(args):
            raise ValueError(f"vmap_minor: in_axes has {len(axes)} entries for {len(args)} arguments")
        leaves, treedef = jax.tree.flatten(args)
        leaf_axes = [ax for arg, axes_of_arg in zip(args, axes) for ax in _leaf_axes(arg, axes_of_arg)]
        if len(leaf_axes) != len(leaves) or any(a not in (0, None) for a in leaf_axes):
            raise ValueError("vmap_minor: in_axes must give 0 or None for every leaf")
        if any(a == 0 and np.ndim(x) == 0 for x, a in zip(leaves, leaf_axes)):
            raise ValueError("vmap_minor: a batched input is a scalar (it needs a leading batch axis)")
        sizes = {np.shape(x)[0] for x, a in zip(leaves, leaf_axes) if a == 0}
        if len(sizes) != 1:
            raise ValueError("vmap_minor: the batched inputs need one common leading size, got "
                             f"{sorted(sizes) if sizes else 'no batched input'}")
        size = sizes.pop()
        samples = [jax.ShapeDtypeStruct(np.shape(x)[1:] if a == 0 else np.shape(x), jnp.result_type(x))
                   for x, a in zip(leaves, leaf_axes)]
        with batch_minor_trace():  # a rollout inside compiles each step as one function
            closed, out_shape = jax.make_jaxpr(lambda *flat: fn(*jax.tree.unflatten(treedef, flat)),
                                               return_shape=True)(*samples)
        minor = [jnp.moveaxis(jnp.asarray(x), 0, -1) if a == 0 else x for x, a in zip(leaves, leaf_axes)]
        outs, flags = _eval(closed.jaxpr, closed.consts, minor, [a == 0 for a in leaf_axes], size)
        outs = [jnp.moveaxis(o, -1, 0) for o in _all_batched(outs, flags, size)]
        return jax.tree.unflatten(jax.tree.structure(out_shape), outs)

    return batched


def _varying_leaves(leaves):
    """For each leaf (leading axis: rows), whether its rows differ (host arrays; a NaN
    counts as differing). A batch whose rows are all equal varies in every leaf."""
    host = [np.asarray(x) for x in leaves]
    varying = [not bool(np.all(x == x[:1])) for x in host]
    return varying if any(varying) else [True] * len(leaves)


def vmap_varying(fn, batching=vmap_minor):
    """fn over the rows of a pytree batch (every leaf with the same leading size), batching
    only the leaves whose rows differ: a leaf equal in every row (the brace, the gains of a
    Monte Carlo over torsos) is passed once, so its work is done once per call instead of
    once per row (the Monte Carlo batch of `tune mc`: 0.87x the time of `vmap_minor` with
    every leaf batched, CHANGELOG 2026-12-18).

    Returns `call(batch, like=None)` -> fn's outputs with a leading row axis. Which leaves
    vary is read on the host, from `like` when given (the whole batch that `batch` is a
    chunk of, so that its chunks share one pattern and one compile); one compiled function
    per pattern and batch size, the varying leaves split across the devices
    (`shard_batch`). batching: `vmap_minor` or `jax.vmap`. A row's numbers may differ in their last bits between patterns (the shared
    work is batched or not). The batch must be addressable from this process (not a
    multi-process global array).
    """
    compiled = {}

    def call(batch, like=None):
        leaves, treedef = jax.tree.flatten(batch)
        varying = _varying_leaves(leaves if like is None else jax.tree.leaves(like))
        key = (treedef, tuple(varying), tuple((np.shape(x), jnp.result_type(x)) for x in leaves))
        if key not in compiled:
            def per_row(rows, shared):
                rows, shared = iter(rows), iter(shared)
                return fn(jax.tree.unflatten(treedef, [next(rows) if v else next(shared) for v in varying]))
            compiled[key] = jax.jit(batching(per_row, in_axes=(0, None)))
        rows = shard_batch([x for x, v in zip(leaves, varying) if v])
        shared = [jnp.asarray(x)[0] for x, v in zip(leaves, varying) if not v]
        return compiled[key](rows, shared)

    return call
