"""A loop compiled by XLA's CPU backend as one function instead of one kernel per operation.

XLA CPU (jaxlib 0.10) compiles a program into kernels, one per fused operation, and runs
them from its thunk executor: a step of the closed loop is ~196 such kernels, each a few
dozen flops on 6 x 6 blocks, so the launches, not the arithmetic, set a single rollout's
time (results/bench). The same backend has a second way to compile a computation: a `call`
that carries the frontend attribute `xla_cpu_small_call="true"` is emitted by its older IR
emitter as one LLVM function, loops included, run as a single thunk. XLA uses it itself for
while loops that touch less than 1 kB (its `SmallWhileLoopHoistingPass`; the threshold is a
backend option that only XLA_FLAGS can set, for every program of a process). Marking the
call ourselves puts one chosen loop, the rollout's scan, on that path in one program only.

`one_kernel_call(fn, *args)` is that call: fn traced as its own jit, marked not inlineable
(`inlineable="false"`, or XLA's call inliner would dissolve it before the backend sees it)
and as a small call. JAX attaches the attributes to every operation traced inside, so the
calls inside fn must be made inlineable again (`inlined(fn)`): a call left out-of-line
inside the small call is emitted as a parallel loop that the small call's single function
cannot run (XLA then fails to compile: `__xla_cpu_runtime_ParallelForkJoin` not found).

Measured on 2 cores (2026-12-21, jaxlib 0.10.2, the paper's NPIC rollout, 4,000 steps, the
rollout's FAST_COMPILE preset): 11.5-12.4 us per step against 36-59 us for the per-kernel
program in the same minutes, compile 10.9-11.8 s against 6.3-7.5 s. The older emitter
rounds differently from the fusion emitters: the records move by up to ~1e-15 relative
(positions, forces) and 1.6e-13 (the RLS estimate), so `results/` keeps the per-kernel
program and this is chosen by `$JAXBRACE_ROLLOUT_PRESET=one_kernel` (`jb.simulate`).
"""

import jax
from jax.experimental.xla_metadata import set_xla_metadata

# the attribute names of XLA CPU's call thunk path, as jaxlib 0.10 reads them
_OUT_OF_LINE = dict(inlineable="false", xla_cpu_small_call="true")
_INLINE_AGAIN = dict(inlineable="true")


def one_kernel_call(fn, *args):
    """fn(*args) compiled as one XLA CPU function (see the module docstring). fn must take
    and return pytrees of arrays; the calls it makes should go through `inlined`."""
    with set_xla_metadata(**_OUT_OF_LINE):
        return jax.jit(fn)(*args)


def inlined(fn):
    """fn with the calls traced inside it inlineable again (inside a `one_kernel_call`)."""
    def inner(*args):
        with set_xla_metadata(**_INLINE_AGAIN):
            return fn(*args)
    return inner
