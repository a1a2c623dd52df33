"""Where a step of the rollout spends its time: XLA kernels per part of the loop.

    python benchmarks/profile_step.py [PATIENTS] [STEPS] [--minor] [--grad]   (default 0 = one rollout, 200)

Wraps the loop's parts (brace_terms, the two block eliminations, the RLS, sensors,
status, ...) in `jax.named_scope`s, compiles the NPIC rollout (vmapped over PATIENTS
torsos when PATIENTS > 0; with `--minor` through `jb.vmap_minor` instead of `jax.vmap`), runs it once under `jax.profiler.trace` and reads the trace
back with jaxlib's profile reader. Prints, per part, the kernels it launches per step
and their time per step, then the 30 slowest kernels with their output shapes. With
`--grad`, the checkpointed reverse-mode gradient of the rollout's mean position MPE with
respect to K1-K3 (`Scenario.remat`, as `jaxbrace bench` times it) instead; a part's
backward kernels (transposes) are listed as "backward <part>", the step's recomputation
under the part's own name.

The profiler adds its own cost to every kernel: read the shares, not the absolute times
(`jaxbrace bench` has those). What it showed on 2026-12-16 (2 cores): batched over 200
patients, brace_terms took ~62 % of a step and the two block eliminations ~30 %; the
slow kernels are fusions whose output elements recompute their inputs over axes of 3 or
6, with the batch as the major axis.
With `--minor` on 2026-12-18 (100 patients, one device, 256 kernels per step): brace_terms
60 %, the J^T elimination 12 %, the M elimination 8 %, the status and freeze select 6 %
(one f64[261, B] fusion: the flat carry's 20 buffer writes and the select, ~4 ns per
element: it evaluated the whole divergence test for each element; since 2026-12-20 the
predicate is computed once, `_minor_batch._computed_once`, and the status part takes 21 us
of ~2000 per step instead of 155); the slowest kernels were the legs' (3, 6, 4, 3, 3, B) mass-matrix moments
(~10 kernels at 25-48 us, writing the per-leg blocks) and one rotation-derivative fusion that evaluated sin
and cos for each of its 27 outputs per ring (~70 us; XLA counts sin and cos of reals as cheap and
copies them into each consumer; the optimization barrier is removed before fusion on CPU).
Since 2026-12-20 the moments are summed without writing the per-leg blocks
(`_minor_batch._deferred_joins`) and sin and cos are divided by exactly 1 (`_kept_in_a_kernel`:
a division XLA does not copy): no (3, 6, 4, 3, 3, B) kernel is left, brace_terms ~55 % of a
step (100 patients, 135 kernels), the J^T elimination ~15 %, the M elimination ~10 %; the
slowest kernels are the elimination's (3, 6, 13, B) row updates, the controller's M qdd
product (18, 18, B) and the moments' sums (3, 4, 3, 3, B).
Later on 2026-12-20 (200 patients) the row updates took ~72 us each: each element computed
the picked row (6 multiply-adds) again for each of the three entries of the swapped matrix it
reads. With the picked row and the other values such kernels reread marked
(`_layout_hints.reread`, kept in kernels of their own by vmap_minor) they take ~45 us, the
J^T elimination 463 -> ~350-400 us per step; the slowest kernels left are the moments' joins
(3, 4, 3, 3, B), the point forces (3, 6, 3, B) and the row updates, each 40-60 us.
With `--grad` (one rollout, 300 steps, after the cross product's written-out cotangents;
314 XLA ops per backward step): the backward pass of brace_terms (its transposes: 190
kernels per step, mostly pads, concatenates and small reductions over its (3, 6, 3) leg
arrays) 41 % of the gradient's time, its recomputation 13 %, the two eliminations and
their backward passes 15 %, the rest (the freeze select and flat carry, sensors, RLS) 31 %.
After brace_terms' adjoint was written out (`_dynamics_adjoint`, 2026-12-18, 316 ops per
backward step; the parts split by named scopes on its functions): the recomputed forward pass
with the adjoint's intermediates 108 kernels per step, 25 % of the gradient's time (the
plain forward pass: 59 kernels), the legs' 6 x 6 block cotangents 44 kernels (9 %), the rest
of the adjoint ~40 kernels (~8 %): the recomputation, whose intermediates XLA CPU writes out
as separate fusions, is now the larger share.
"""

import collections
import functools
import glob
import importlib
import re
import shutil
import sys
import tempfile

import jax

import jaxbrace as jb
from jaxbrace.experiments.bench import _patients, benchmark_case, gain_loss, hlo_index, scan_body_op_count

# module -> functions it calls in the loop, each profiled under its own scope
PARTS = {
    "jaxbrace._eom": ["brace_terms", "solve_block_lower_bidiagonal_transpose", "solve_block_tridiagonal_spd"],
    "jaxbrace._control": ["rls_update", "cubic_trajectory", "npic_desired_force", "admittance_step"],
    "jaxbrace._plants": ["torso_wrench", "forward_dynamics_from_terms"],
    "jaxbrace._simulate": ["sense", "sensor_noise", "controller_step", "jax_plant_step", "_status"],
}
_PREFIX = "P_"


def _scoped(name, fn):
    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.named_scope(_PREFIX + name):
            return fn(*args, **kwargs)
    return wrapped


def _install_scopes():
    for module, names in PARTS.items():
        mod = importlib.import_module(module)
        for name in names:
            if hasattr(mod, name):
                setattr(mod, name, _scoped(name, getattr(mod, name)))


def _part_of(line):
    name = re.search(r'op_name="([^"]+)"', line)
    parts = re.findall(_PREFIX + r"(\w+)", name.group(1)) if name else []
    part = "/".join(parts) if parts else "other"
    return f"backward {part}" if name and "transpose(" in name.group(1) else part


def _kernel_part(kernel, comps, insts):
    """The part most of a kernel's (fused) instructions come from; None: not a kernel."""
    line = insts.get(kernel)
    if line is None:
        return None
    called = re.search(r"calls=%?([\w.\-]+)", line)
    if called:
        votes = collections.Counter(_part_of(l) for l in comps.get(called.group(1), []) if "op_name" in l)
        if votes:
            return votes.most_common(1)[0][0]
    return _part_of(line)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    minor, grad = "--minor" in argv, "--grad" in argv
    argv = [a for a in argv if a not in ("--minor", "--grad")]
    n_patients = int(argv[0]) if argv else 0
    n_steps = int(argv[1]) if len(argv) > 1 else 200
    _install_scopes()
    base, params, scenario = benchmark_case()
    scenario = scenario._replace(n_steps=n_steps)

    def rollout(torso):
        return jb.simulate(params._replace(torso=torso), scenario)[1].position_mpe

    if grad:  # the bench's gradient: reverse mode through the checkpointed rollout, wrt K1-K3
        sc_remat = scenario._replace(remat=True)
        c = params.controller
        fn = jax.jit(jax.grad(lambda gains: gain_loss(params, gains, sc_remat)))
        arg = jax.numpy.stack([c.k1, c.k2, c.k3])
    elif n_patients:
        batched = jb.vmap_minor(rollout) if minor else jax.vmap(rollout)
        fn, arg = jax.jit(batched), _patients(base.torso, n_patients)
    else:
        fn, arg = jax.jit(rollout), base.torso
    compiled = fn.lower(arg).compile()
    hlo = compiled.as_text()
    jax.block_until_ready(compiled(arg))  # warm-up
    folder = tempfile.mkdtemp()
    try:
        with jax.profiler.trace(folder):
            jax.block_until_ready(compiled(arg))
        from jax._src.lib import _profile_data  # jaxlib's reader of the trace (xplane.pb)

        trace = _profile_data.ProfileData.from_file(glob.glob(f"{folder}/**/*.xplane.pb", recursive=True)[0])
        total_ns, count = collections.Counter(), collections.Counter()
        for plane in trace.planes:
            for line in plane.lines:
                for event in line.events:
                    total_ns[event.name] += event.duration_ns
                    count[event.name] += 1
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    comps, insts = hlo_index(hlo)
    per_part, kernels, everything = collections.Counter(), collections.Counter(), 0
    for kernel, ns in total_ns.items():
        part = _kernel_part(kernel, comps, insts)
        if part is not None:
            per_part[part] += ns
            kernels[part] += count[kernel]
            everything += ns
    what = "gradient of one rollout" if grad else (f"patients {n_patients}" if n_patients else "one rollout")
    print(f"{what}{' (vmap_minor)' if minor and not grad else ''}, {n_steps} steps; "
          f"scan body: {scan_body_op_count(hlo)['total']} XLA ops per step")
    for part, ns in per_part.most_common():
        print(f"{ns / 1e3 / n_steps:10.1f} us/step {100 * ns / everything:5.1f} %  "
              f"{kernels[part] / n_steps:6.1f} kernels/step  {part}")
    print("slowest kernels (us per step, output shape, part):")
    shown = 0
    for kernel, ns in total_ns.most_common():
        part = _kernel_part(kernel, comps, insts)
        if part is None:
            continue
        shape = re.search(r"= (\S+) ", insts[kernel]).group(1)
        print(f"{ns / 1e3 / n_steps:10.1f}  {kernel[:40]:40s} {shape[:36]:36s} {part}")
        shown += 1
        if shown == 30:
            break


if __name__ == "__main__":
    main()
