"""A step of the rollout compiled by XLA's CPU backend as one function instead of one
kernel per operation.

XLA CPU (jaxlib 0.10) compiles a program into kernels, one per fused operation, and runs
them from its thunk executor: a step of the closed loop is ~196 such kernels, each a few
dozen flops on 6 x 6 blocks, so the launches, not the arithmetic, set a single rollout's
time (results/bench). The same backend has a second way to compile a computation: a `call`
that carries the frontend attribute `xla_cpu_small_call="true"` is emitted by its older IR
emitter as one LLVM function, loops included, run as a single thunk. XLA uses it itself for
while loops that touch less than 1 kB (its `SmallWhileLoopHoistingPass`; the threshold is a
backend option that only XLA_FLAGS can set, for every program of a process). Marking the
call ourselves puts one chosen computation on that path in one program only.

`one_kernel_call(fn, *args)` is that call: fn traced as its own jit, marked not inlineable
(`inlineable="false"`, or XLA's call inliner would dissolve it before the backend sees it)
and as a small call. JAX attaches the attributes to every operation traced inside, so the
calls inside fn are made inlineable again (`_inlined`): a call left out-of-line
inside the small call is emitted as a parallel loop that the small call's single function
cannot run (XLA then fails to compile: `__xla_cpu_runtime_ParallelForkJoin` not found).
XLA's YNNPACK fusions cannot be emitted inside it either ("Fusion kind not implemented on
CPU", which a `jax.vmap` over torsos met): `jb.rollout_compiler_options(one_kernel=True)`
turns them off.

The rollout marks each step of its scan (`jb.simulate(..., one_kernel=True)`); the loop
around it stays XLA's. Measured on 2 cores (2026-12-21, jaxlib 0.10.2, the paper's NPIC
rollout, 10,000 steps, the rollout's FAST_COMPILE preset, compiled in one process and run
alternately, 7 runs each, two processes): 16.7-18.6 us per step against 30.3-34.0 us for
the per-kernel program, for the same compile time (5.6-6.2 s against 5.8-6.2 s; in two bench
runs 0.92x and 1.13x the per-kernel compile). The whole
scan marked instead (this module's first use, session 24) ran 14.5-14.9 us per step but
compiled in 9.3-10.0 s: LLVM optimises a function with loops inside at greater cost than
the same straight-line step. The checkpointed gradient (`Scenario.remat`, the NPIC loss wrt
the 9 gains, 2,000 steps): 0.63x the per-kernel gradient's time (2.47x the per-kernel forward
loss against 3.91x), compile 16.8 s against 21.5 s, the gradient within 5.6e-14 of its
largest entry. The older emitter rounds differently from the fusion emitters (~1e-15
relative on the pose; regenerated with it, results/ moved by less than 2e-10 relative but
for the tuning landscape's high-gain points, which amplify round-off 1e6-1e12 times).
Since 2026-12-21 it is the program of `jb.simulate` called on arrays, the command line's
included (`jb.rollout_one_kernel`; $JAXBRACE_ROLLOUT_PRESET=fast_compile chooses the
per-kernel program).
Differentiated, the marked step works only when checkpointed (`Scenario.remat`, whose
contraction derivatives the tuning and identification gradients use): the reverse-mode
gradient of a step that is not checkpointed made XLA CPU abort the process (a failed check
in its IR emitter, "All or none of the slices should have an explicit index"), and
`jax.jacfwd`, which batches its tangents, did not compile ("Fusion kind not implemented").
Such a step is therefore a `one_kernel_forward`: marked when evaluated, differentiated as
the per-kernel step. A checkpointed step marked as `one_kernel_call` (`jb.simulate(...,
one_kernel=True)`, opt-in) is differentiated by JAX through the marked call: a `jax.jacrev`
(which batches the backward pass) or a `jax.vmap` of the caller's own jit of it does not
compile without the options above, and neither is visible when the rollout is traced.
Since 2026-12-22 a single checkpointed gradient is one-kernel by default all the same:
`jb.simulate`, traced with `Scenario.remat` where no `jax.vmap` is in sight
(`batched_here`), makes each step a `one_kernel_checkpoint`, a `jax.custom_vjp` whose
forward pass is one marked call, the step's linearisation (of the inputs the caller
differentiates only: linearised in every parameter of the brace, the gradient ran 1.3x the
per-kernel gradient's time), whose residuals (~32 kB per NPIC step) it keeps, and whose
backward pass is one marked call, their transpose (of the non-zero cotangents only). A
rollout whose residuals would exceed KEEP_LINEARISATION_BYTES (256 MiB, ~8,000 NPIC steps)
keeps the steps' arguments instead and recomputes each linearisation in the backward pass
(a third call). Each call is a `one_kernel_unless_batched`, so a batch that was not in sight
(a `jax.jacrev`, a `jax.vmap` of a jit traced alone) runs them per kernel and needs no
options. A `jax.vmap` in sight keeps the per-kernel program, bit for bit, so that the
batched jobs' results do not move. Measured on 2 cores (2026-12-22, the NPIC loss wrt K1-K3,
2,000 steps, compiled in one process and run alternately with the per-kernel forward
rollout, 9 rounds each, host load ~1; medians as multiples of that forward): in one process
the per-kernel gradient 3.47x (2.83-4.73), `one_kernel=True` 2.48x, the linearisations
recomputed 2.83x and kept 2.69x (1.85-2.99); in a second, `one_kernel=True` 2.51x
(2.08-2.70), recomputed 2.91x (2.33-3.17), kept 2.55x (1.90-2.87). Compile 14.0 s kept,
20.1 s recomputed, 16.0 s `one_kernel=True`, 19.5 s per kernel; XLA temporaries 64.5, 5.5,
13.6 and 13.6 MiB; the gradients within 9.2e-14 of the per-kernel one. Tried and not kept:
the linearisation under `jax.checkpoint` saving the solves' factors, its remainder
recomputed with the transpose (2.74x, compile 21.5 s); the recomputation and the transpose
in one call instead of two (2.53x against 2.38x in one comparison, compile 31.7 s against
25.9 s).
A marked call's arguments are passed as one flat vector per argument and dtype
(`_one_kernel_call_of_read`): with a parameter per leaf, XLA's simplifications inside the
transpose's call left a residual parameter unread (its reader, a select, simplified away)
and the process aborted (below).
Until 2026-12-22 a per-kernel checkpointed step could also run the brace's written-out
adjoint as one function (`Scenario.adjoint="one_kernel"`, opt-in): 0.83-1.02x the time of a
single gradient for 5-8 s more compile, 1.12x batched; with the one-kernel checkpoint the
default of a single gradient it applied only where it was slower, and it was removed.
Its abort, and a cause: XLA CPU (jaxlib 0.10.2) aborts the process ("All or none of the
slices should have an explicit index") compiling a marked call one of whose parameters no
instruction reads, as that adjoint's call had (a brace field); the kernel's buffer table
lists only the slices its instructions read. `one_kernel_unless_batched` passes only the
arguments its function reads. Whether the reverse-mode abort above had the same cause is
not checked.
Batches through `jax.vmap` keep the per-kernel program unless asked: there it compiles only
with the options above; the checkpointed gradient of 16 vmapped patients x 300 steps ran 0.88x the
time, compile 23.2 s against 25.8 s, within 3.9e-15 (with the whole scan marked, that
gradient did not compile: "Failed to materialize symbols"). `jb.vmap_minor` keeps the marked
call of a rollout it traces itself (`batch_minor_trace`, `traced_in_batch_minor`): its
interpreter evaluates the step batch-minor inside a call that stays marked
(`jaxbrace._minor_batch`), and it needs no compiler options (it unrolls the reductions that
XLA would hand to YNNPACK). A batch of 100 patients x 1,000 steps on one device: 0.57-0.66x
the per-kernel batch's time, compile 11.1 s against 13.7 s, within 5e-16 (2026-12-21, 5
alternating runs; before that session's change its interpreter inlined the marked call, and
the 0.87x measured then was the host's noise).
These gains were measured once each, on a shared host.

The closed loop around a plant outside JAX (`_closed_loop`) compiles its period program the
same way, and the MuJoCo twin's torso callback (`twin.TorsoCallback`, four calls per RK4 step)
its wrench: both are called once per step or stage from Python, where each kernel launch of
a program with a few hundred small operations counts.
"""

import contextlib

import numpy as np

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero
from jax.experimental.xla_metadata import set_xla_metadata

try:  # the tracer of a jaxpr being built (jb.vmap_minor's make_jaxpr), as jax 0.10 names it
    from jax._src.interpreters.partial_eval import DynamicJaxprTracer
except ImportError:  # another jax: no rollout traced by vmap_minor takes the one-kernel step
    DynamicJaxprTracer = None
try:  # the trace being built now, jax.vmap's, jax.jvp's and jax.grad's, as jax 0.10 names them
    from jax._src.core import trace_ctx as _trace_ctx
    from jax._src.interpreters.ad import JVPTrace as _JVPTrace
    from jax._src.interpreters.ad import LinearizeTrace as _LinearizeTrace
    from jax._src.interpreters.batching import BatchTrace as _BatchTrace
except ImportError:  # another jax: every rollout counts as batched (`batched_here`)
    _trace_ctx = _BatchTrace = _JVPTrace = _LinearizeTrace = None

# the attribute names of XLA CPU's call thunk path, as jaxlib 0.10 reads them
_OUT_OF_LINE = {"inlineable": "false", "xla_cpu_small_call": "true"}
_INLINE_AGAIN = {"inlineable": "true"}


def one_kernel_call(fn, *args):
    """fn(*args) compiled as one XLA CPU function (see the module docstring). fn must take
    and return pytrees of arrays."""
    with set_xla_metadata(**_OUT_OF_LINE):
        return jax.jit(_inlined(fn))(*args)


def one_kernel_forward(fn, *args):
    """`one_kernel_call(fn, *args)` when evaluated; differentiated (forward or reverse mode),
    fn itself, per kernel: a program that differentiates it computes fn's values and
    derivatives with no marked call. XLA CPU (jaxlib 0.10.2) aborts the process (a failed
    check in its IR emitter) compiling the reverse-mode derivative of a marked rollout step
    that is not checkpointed, and cannot compile a forward-mode one (`jax.jacfwd` batches
    its tangents: "Fusion kind not implemented"); a checkpointed step (`Scenario.remat`, its
    contraction derivatives) differentiates as a `one_kernel_call`."""
    # a custom_jvp function may not close over tracers (fn's over the rollout's parameters,
    # traced in a gradient): they become its explicit arguments
    closed, hoisted = jax.closure_convert(fn, *args)

    @jax.custom_jvp
    def call(*primals):
        return one_kernel_call(closed, *primals)

    @call.defjvp
    def _per_kernel_jvp(primals, tangents):
        return jax.jvp(closed, primals, tangents)

    return call(*args, *hoisted)


def is_one_kernel_call(eqn) -> bool:
    """Whether a jaxpr equation is a `one_kernel_call` (a jit carrying its attributes)."""
    metadata = getattr(eqn.ctx, "xla_metadata", None) or {}
    return eqn.primitive.name in ("jit", "pjit") and all(metadata.get(k) == v
                                                          for k, v in _OUT_OF_LINE.items())


def _inlined(fn):
    """fn with the calls traced inside it inlineable again (inside a `one_kernel_call`)."""
    def inner(*args):
        with set_xla_metadata(**_INLINE_AGAIN):
            return fn(*args)
    return inner


_BATCH_MINOR = [False]  # inside `batch_minor_trace`: a vmap_minor is tracing its function


@contextlib.contextmanager
def batch_minor_trace():
    """The context in which `jb.vmap_minor` traces its function: a rollout traced there
    compiles each step as one function (`traced_in_batch_minor`)."""
    before, _BATCH_MINOR[0] = _BATCH_MINOR[0], True
    try:
        yield
    finally:
        _BATCH_MINOR[0] = before


def traced_in_batch_minor(tree) -> bool:
    """Whether the leaves of `tree` are traced by `jb.vmap_minor` itself (its jaxpr), not by
    a transformation inside its function (a `jax.vmap`, whose one-kernel call would need
    compiler options, or a gradient)."""
    if not _BATCH_MINOR[0] or DynamicJaxprTracer is None:
        return False
    return all(type(leaf) is DynamicJaxprTracer for leaf in jax.tree.leaves(tree)
               if isinstance(leaf, jax.core.Tracer))



def _traces_in_sight() -> list:
    """The traces around what is traced now, innermost first (the trace being built and the
    `parent_trace` chain it stands on)."""
    traces, trace = [], _trace_ctx.trace
    while trace is not None:
        traces.append(trace)
        trace = getattr(trace, "parent_trace", None)
    return traces


def batched_here() -> bool:
    """Whether what is traced now is batched in sight: inside a `jax.vmap` (one of the traces
    around it) or `jb.vmap_minor`'s trace. A jit traced under a vmap counts (its trace
    stands on the vmap's); a jit traced alone and then vmapped (from JAX's cache) does not."""
    if _BATCH_MINOR[0] or _trace_ctx is None:
        return True
    return any(isinstance(trace, _BatchTrace) for trace in _traces_in_sight())


def one_reverse_pass_here() -> bool:
    """Whether what is traced now is, in sight, at most one reverse-mode derivative and nothing
    that `one_kernel_checkpoint` cannot take: not batched (`batched_here`), no forward mode
    (`jax.jvp`, and so a Hessian-vector product `jax.jvp(jax.grad(f))`: a custom_vjp has no
    forward-mode rule) and no second linearisation (`jax.grad(jax.grad(f))`: its marked calls
    have no derivative). `jax.grad`, `jax.vjp`, `jax.value_and_grad` and `jax.linearize` all
    linearise the same way, so a `jax.linearize` whose linear map is then evaluated counts as
    one reverse pass (and raises), as does a transformation of a jit traced alone first."""
    if _BATCH_MINOR[0] or _trace_ctx is None:  # as `batched_here`
        return False
    traces = _traces_in_sight()  # walked once for the three kinds
    return (not any(isinstance(trace, (_BatchTrace, _JVPTrace)) for trace in traces)
            and sum(isinstance(trace, _LinearizeTrace) for trace in traces) <= 1)


def one_kernel_unless_batched(fn, *args):
    """`fn(*args)` compiled as one XLA CPU function, like `one_kernel_call`; batched (by
    `jax.vmap`, `jax.jacrev`, a `jax.vmap` of a jit around it), fn batched per kernel
    instead: a batched marked call compiles only with `jb.rollout_compiler_options(
    one_kernel=True)` on the outermost jit, which the caller's own jit does not set. For a
    backward pass's computation (the brace's adjoint, `_dynamics`): it is not differentiable.

    Only the arguments fn reads are passed to the call: XLA CPU (jaxlib 0.10.2) aborts the
    process compiling a marked call with an unused parameter (a failed check in its IR
    emitter, "All or none of the slices should have an explicit index": the kernel's buffer
    table lists the slices its instructions read, and no instruction reads that parameter).
    """
    @jax.custom_batching.custom_vmap
    def call(*primals):
        return _one_kernel_call_of_read(fn, *primals)

    @call.def_vmap
    def _per_kernel(axis_size, in_batched, *primals):
        in_axes = tuple(jax.tree.map(lambda batched: 0 if batched else None, b) for b in in_batched)
        out = jax.vmap(fn, in_axes=in_axes, axis_size=axis_size)(*primals)
        return out, jax.tree.map(lambda _: True, out)

    return call(*args)


def _one_kernel_call_of_read(fn, *args):
    """`one_kernel_call(fn, *args)` with the leaves of args that fn does not read left out
    (zeros of their shape inside, which XLA removes with the code that would read them), and
    the leaves of each argument passed as one flat vector per dtype (`_packed`): XLA's own
    simplifications inside the call may leave a parameter unread though fn reads it (a
    select whose two sides agree), and a vector of many leaves keeps a reader. fn is traced
    once (`_Traced`; or was already): its jaxpr gives the liveness and is evaluated in the
    call."""
    traced = fn if isinstance(fn, _Traced) else _Traced(fn, *args)
    leaves = jax.tree.leaves(args)
    read = _read_inputs(traced.jaxpr.jaxpr)
    arg_of = [i for i, arg in enumerate(args) for _ in jax.tree.leaves(arg)]
    groups = [[x for x, r, a in zip(leaves, read, arg_of) if r and a == i] for i in range(len(args))]
    packed = [_packed(g) for g in groups]

    def on_read(*vectors):
        given = iter([x for (_, layout), v in zip(packed, vectors) for x in _unpacked(v, layout)])
        full = [next(given) if r else jnp.zeros(jnp.shape(x), jnp.result_type(x)) for x, r in zip(leaves, read)]
        return traced.evaluate(full)

    return one_kernel_call(on_read, *(v for v, _ in packed))


class _Traced:
    """fn traced once for args like these: its jaxpr (`jaxpr`), its outputs' shapes
    (`out_shapes`, a pytree of ShapeDtypeStructs); called, the jaxpr is evaluated instead of
    fn traced again (a marked call's function was traced for the liveness of its inputs, again
    inside its jit, and a step's linearisation a third time for its residuals' size: with one
    trace each the NPIC gradient's trace and lowering went from 2.57-3.03 s to 2.24-2.33 s,
    2,000 steps, fresh processes alternately, 2026-12-22; the same program, bit for bit)."""

    def __init__(self, fn, *args):
        leaves, self._in_tree = jax.tree.flatten(args)
        self.jaxpr, self.out_shapes = jax.make_jaxpr(lambda *xs: fn(*self._in_tree.unflatten(xs)),
                                                     return_shape=True)(*leaves)
        self._out_tree = jax.tree.structure(self.out_shapes)

    def evaluate(self, leaves):
        """fn's outputs for the flat input leaves (in the order of the traced args' leaves)."""
        return self._out_tree.unflatten(jax.core.eval_jaxpr(self.jaxpr.jaxpr, self.jaxpr.consts, *leaves))

    def __call__(self, *args):
        leaves, in_tree = jax.tree.flatten(args)
        assert in_tree == self._in_tree, (in_tree, self._in_tree)
        return self.evaluate(leaves)


def _packed(leaves):
    """leaves as one flat vector per dtype (a 1-D leaf alone of its dtype passes as it is):
    (vectors, layout), `_unpacked(vectors, layout)` gives the leaves back."""
    dtypes = sorted({jnp.result_type(x) for x in leaves}, key=str)
    vectors = []
    for d in dtypes:
        same = [x for x in leaves if jnp.result_type(x) == d]
        vectors.append(same[0] if len(same) == 1 and jnp.ndim(same[0]) == 1
                       else jnp.concatenate([jnp.ravel(x) for x in same]))
    layout = []
    offsets = [0] * len(dtypes)
    for x in leaves:
        i = dtypes.index(jnp.result_type(x))
        layout.append((i, offsets[i], jnp.shape(x)))
        offsets[i] += int(np.prod(jnp.shape(x)))
    return vectors, layout


def _unpacked(vectors, layout):
    """The leaves of `_packed`'s (vectors, layout)."""
    return [vectors[i][o:o + int(np.prod(shape))].reshape(shape) for i, o, shape in layout]


def _read_inputs(jaxpr) -> list:
    """Per input of a jaxpr: whether an output depends on it (liveness, walked backwards)."""
    from jax.extend.core import Var

    live = {v for v in jaxpr.outvars if isinstance(v, Var)}
    for eqn in reversed(jaxpr.eqns):
        if eqn.effects or any(v in live for v in eqn.outvars):
            live.update(v for v in eqn.invars if isinstance(v, Var))
    return [v in live for v in jaxpr.invars]


# The most bytes that a `one_kernel_checkpoint` keeps of its linearisations (all its calls,
# e.g. every step of a rollout) instead of recomputing them in the backward pass: the NPIC
# step's is ~32 kB, so rollouts of up to ~8,000 steps keep theirs.
KEEP_LINEARISATION_BYTES = 256 * 2**20


def one_kernel_checkpoint(fn, *args, calls: int = 1):
    """fn(*args) as one XLA CPU function, differentiated in reverse mode as one XLA CPU
    function per pass: the forward pass computes fn's linearisation (one function, its
    residuals packed into a few vectors) and the backward pass runs its transpose (a
    second). Where the residuals of `calls` such calls (the steps of a scan) would exceed
    KEEP_LINEARISATION_BYTES, it is checkpointed instead: the forward pass computes fn alone
    and keeps its arguments, and the backward pass recomputes the linearisation (a third
    function). Only the inputs that the caller differentiates are linearised, and only the
    outputs whose cotangents are not zero are transposed. Batched (`jax.vmap`,
    `jax.jacrev`, a `jax.vmap` of a jit around it), each runs per kernel
    (`one_kernel_unless_batched`), and the linearisations are kept (or not) as decided
    for one call, so a batch of B keeps B times the bytes. A `jax.custom_vjp`: forward mode
    through it raises, and so does a second reverse-mode derivative ("Linearization failed
    to produce known values": its marked calls have no derivative); `jb.simulate` takes the
    per-kernel step where it sees either (`one_reverse_pass_here`), and `jb.simulate(...,
    one_kernel=False)` gives it everywhere. fn
    may close over tracers (a gradient's parameters): they are its arguments here, passed
    apart from args (in a scan they do not change from step to step, and XLA packs them
    once, outside the loop)."""
    closed, hoisted = jax.closure_convert(fn, *args)
    leaves, tree = jax.tree.flatten((*args, *hoisted))
    n_args = len(jax.tree.leaves(args))
    residual_layouts = {}  # per differentiated pattern: set when the linearisation is traced

    def evaluated(own, fixed):  # the step's own leaves (args) and the fixed ones (hoisted)
        return closed(*tree.unflatten([*own, *fixed]))

    def roles(differentiated):  # per leaf: (the step's own, differentiated)
        return [(i < n_args, d) for i, d in enumerate(differentiated)]

    def linearized(differentiated):
        """groups (`_ROLES`) -> (fn's outputs, the residual vectors of its linearisation)."""
        def linearize(*groups):
            n_own = len(groups[0])

            def of_differentiated(*xs):
                given = {role: iter(g) for role, g in zip(_ROLES, (xs[:n_own], xs[n_own:], *groups[2:]))}
                merged = [next(given[r]) for r in roles(differentiated)]
                return evaluated(merged[:n_args], merged[n_args:])

            out, pullback = jax.vjp(of_differentiated, *groups[0], *groups[1])
            pullback_leaves, pullback_tree = jax.tree.flatten(pullback)
            vectors, layout = _packed(pullback_leaves)
            residual_layouts[differentiated] = (pullback_tree, layout)
            return out, vectors
        return linearize

    @jax.custom_vjp
    def call(*xs):
        return one_kernel_unless_batched(evaluated, xs[:n_args], xs[n_args:])

    def fwd(*xs):
        values, differentiated = [x.value for x in xs], tuple(x.perturbed for x in xs)
        groups = _grouped(values, roles(differentiated))
        linearization = _Traced(linearized(differentiated), *groups)  # traced once: sized, then called
        kept = linearization.out_shapes[1]
        if calls * sum(v.size * v.dtype.itemsize for v in kept) <= KEEP_LINEARISATION_BYTES:
            out, vectors = one_kernel_unless_batched(linearization, *groups)
            return out, (vectors, _Static((differentiated, True)))
        out = one_kernel_unless_batched(evaluated, values[:n_args], values[n_args:])
        return out, (values, _Static((differentiated, False)))

    def bwd(residuals, ct):
        saved, (differentiated, kept) = residuals[0], residuals[1].value
        if kept:
            vectors = saved
        else:  # recomputed from the arguments
            vectors = one_kernel_unless_batched(lambda *g: linearized(differentiated)(*g)[1],
                                                *_grouped(saved, roles(differentiated)))
        ct_leaves, ct_tree = jax.tree.flatten(ct, is_leaf=lambda c: isinstance(c, SymbolicZero))
        live = [not isinstance(c, SymbolicZero) and jnp.result_type(c) != jax.dtypes.float0 for c in ct_leaves]

        def transposed(vectors, live_cts):
            pullback_tree, layout = residual_layouts[differentiated]
            pullback = pullback_tree.unflatten(_unpacked(vectors, layout))
            given = iter(live_cts)
            return pullback(ct_tree.unflatten([next(given) if l else zero_cotangent(c)
                                               for c, l in zip(ct_leaves, live)]))

        cts = iter(one_kernel_unless_batched(transposed, vectors, [c for c, l in zip(ct_leaves, live) if l]))
        return tuple(next(cts) if d else None for d in differentiated)

    call.defvjp(fwd, bwd, symbolic_zeros=True)
    return call(*leaves)


def _grouped(xs, roles):
    """xs in the groups of `_ROLES` (each a list)."""
    return [[x for x, r in zip(xs, roles) if r == role] for role in _ROLES]


# the leaves of a `one_kernel_checkpoint` by role: (the step's own, differentiated), in the
# order its linearisation takes them (each group a vector per dtype of its own)
_ROLES = ((True, True), (False, True), (True, False), (False, False))


@jax.tree_util.register_static
class _Static:
    """A residual's static part (the differentiated leaves' pattern): no array, kept as is."""

    def __init__(self, value):
        self.value = value

    def __eq__(self, other):
        return isinstance(other, _Static) and self.value == other.value

    def __hash__(self):
        return hash(self.value)


def zero_cotangent(c):
    """The zero cotangent, as an array, of an output whose cotangent is c (a custom_vjp's
    SymbolicZero, or float0 zeros of an integer output)."""
    aval = c.aval if isinstance(c, SymbolicZero) else jax.typeof(c)
    if aval.dtype == jax.dtypes.float0 or not jnp.issubdtype(aval.dtype, jnp.inexact):
        return np.zeros(aval.shape, jax.dtypes.float0)
    return jnp.zeros(aval.shape, aval.dtype)
