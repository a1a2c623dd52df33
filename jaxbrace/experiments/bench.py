"""`jaxbrace bench`: the cost of a closed-loop step, beside its peers, in one run (issue 11).

    python -m jaxbrace.experiments.bench [--out results] [--quick] [--devices N]

Writes <out>/bench/bench.json, <out>/bench/README.md and <out>/bench/bench.png. Every
number in them is measured by the run that writes them (medians after a warm-up; compile
times are the first call's lower + compile). The scenario is the paper's: NPIC with gain
set 1, semi-implicit Euler, dt = 1 ms, full model with limb masses; the MuJoCo peers step
the project's own twin (`twin.build_model(twin.massless_limbs(brace), torso)`: massless
legs, so a little less work than our model).

What is measured:
 1. one rollout: us per step, compile time, XLA ops of the compiled scan body;
 2. batches of patients (torso stiffness and damping spread) on all XLA CPU devices
    (`jb.use_cpu_devices`, `jb.shard_batch`): patient-steps per second, wall time per
    patient-step, XLA's buffer estimate per call;
 3. gradients of a position loss wrt the 9 NPIC gains: reverse mode with and without
    checkpointing (`Scenario.remat`), forward mode, as multiples of one forward rollout;
 4. peers: NumPy loop, Numba, MuJoCo C open loop (Euler, RK4), MuJoCo C closed loop driven
    by the JAX controller (`jb.MujocoPlant` + `jb.run_closed_loop`), MJX single and batched;
 5. the limit: flops of one period (XLA's cost analysis), the fraction of a single core's
    measured dgemm rate that the single and batched runs reach.
"""

import datetime
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

# Sizes: (full, quick).
SIZES = dict(
    single_steps=(10_000, 2_000),
    batch=((100, 4_000), (1_000, 4_000), (10_000, 300)),
    batch_quick=((100, 500), (1_000, 500)),
    grad_steps=(2_000, 500),
    numpy_steps=(300, 50),
    numba_steps=(5_000, 0),  # 0: skipped (its compile alone takes ~1 min)
    mujoco_steps=(20_000, 5_000),
    mujoco_closed_steps=(1_000, 200),
    mjx_steps=(500, 100),
    mjx_batch=(64, 16),
    pairs=(7, 3),  # alternations of the single rollout with MuJoCo's open loop
    grad_pairs=(5, 3),  # alternations of each gradient with the forward rollout
)
MEMORY_CHECK = (16, 3_000)  # patients, steps of the reverse-mode memory target (full mode only)
# Patients per device per compiled call. 2026-12-17 (2 cores, 2 devices, 1,000 patients x 400
# steps): 50 -> 8.6, 100 -> 7.3, 250 -> 8.8, 500 -> 10.9 us per patient-step.
CHUNK_PER_DEVICE = 100
BATCHINGS = ("vmap", "vmap_minor")  # jax.vmap, jb.vmap_minor: each batch runs with both


def _wall(fn):
    """Wall time (s) of one call of fn (which blocks on its result)."""
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def _median_time(fn, repeats=3):
    """Median wall time (s) of fn() over `repeats` calls (fn blocks on its result)."""
    return float(np.median([_wall(fn) for _ in range(repeats)]))


def _ratio_summary(ratios) -> dict:
    """median, min and max of per-pair ratios (the target reads the median)."""
    return dict(median=float(np.median(ratios)), min=float(np.min(ratios)), max=float(np.max(ratios)),
                pairs=len(ratios))


def _paired(ours, n_ours, theirs, n_theirs, pairs):
    """ours() and theirs() run alternately `pairs` times: (us per step of each run, per-pair
    ratio summary). Each ratio divides two runs made seconds apart under the same load, so
    it holds still on a shared machine where the times themselves move by 2x."""
    a, b = [], []
    for _ in range(pairs):
        a.append(1e6 * _wall(ours) / n_ours)
        b.append(1e6 * _wall(theirs) / n_theirs)
    return a, b, _ratio_summary(np.asarray(a) / np.asarray(b))


def _bracketed(ours, n_ours, theirs, n_theirs, repeats):
    """ours() timed `repeats` times, each run between two runs of theirs(): (ours' wall
    times in s, summary of ratios of ours' time per step to the mean of its two neighbours').
    For runs too long to repeat in pairs (a batch of 1,000 patients), the two neighbours
    average out a load that changes during the run."""
    walls, ratios = [], []
    before = _wall(theirs) / n_theirs
    for _ in range(repeats):
        walls.append(_wall(ours))
        after = _wall(theirs) / n_theirs
        ratios.append(walls[-1] / n_ours / (0.5 * (before + after)))
        before = after
    return walls, _ratio_summary(ratios)


def benchmark_case():
    """(base SimParams, NPIC gain-set-1 SimParams, NPIC Scenario): the run every part of the
    benchmark times, from the packaged configs (`benchmarks/profile_step.py` profiles it too)."""
    import jaxbrace as jb

    base = jb.load_params()
    _, sets, _ = jb.load_controller()
    params = base._replace(controller=jb.with_npic_gains(base.controller, sets["set1"]))
    return base, params, jb.load_scenario(controller="npic")


def gain_loss(params, gains, scenario, torso=None, one_kernel=None):
    """The loss whose gradient the benchmark times: gains (3, 3) rows K1, K2, K3 (per ring)
    -> mean over the rings of the rollout's position MPE (%); torso: params' own if None;
    one_kernel: as `jb.simulate`'s."""
    import jax.numpy as jnp

    import jaxbrace as jb

    c = params.controller._replace(k1=gains[0], k2=gains[1], k3=gains[2])
    p = params._replace(controller=c, torso=params.torso if torso is None else torso)
    return jnp.mean(jb.simulate(p, scenario, one_kernel=one_kernel)[1].position_mpe)


_CACHED_COMPILE = """
import sys, time
import jaxbrace as jb
jb.use_fast_compile()
jb.use_compile_cache(sys.argv[1])
import jax
from jaxbrace.experiments.bench import benchmark_case
_, params, sc = benchmark_case()
sc = sc._replace(n_steps=int(sys.argv[2]))
t = time.perf_counter()
jax.jit(lambda p: jb.simulate(p, sc, one_kernel=jb.rollout_one_kernel())[1].position_mpe,
        compiler_options=jb.rollout_compiler_options()).lower(params).compile()
print(time.perf_counter() - t)
"""


def _persistent_cache_compile_s(n_steps: int):
    """Lower + compile of the single rollout in two fresh processes sharing an empty
    `jb.use_compile_cache` folder: (first: compiles and writes, second: loads), seconds."""
    import tempfile

    with tempfile.TemporaryDirectory() as folder:  # an explicit folder: the environment has no say
        return tuple(float(subprocess.run([sys.executable, "-c", _CACHED_COMPILE, folder, str(n_steps)],
                                          check=True, capture_output=True, text=True)
                           .stdout.split()[-1]) for _ in range(2))


def _compile(jitted, *args, options=None):
    """(compiled, seconds) of jitted.lower(*args).compile(compiler_options=options)."""
    t = time.perf_counter()
    compiled = jitted.lower(*args).compile(compiler_options=options)
    return compiled, time.perf_counter() - t


# the order in which `_emitters` compiles a program with each of XLA's CPU loop emitters: each
# twice, ABBA, so that neither gains from its place (2026-12-22, the 2,000-step checkpointed
# gradient: one lowering compiled older then default took 6.9 and 9.9 s; fresh lowerings in
# this order 9.06, 7.61, 8.29 and 8.40 s)
EMITTER_ORDER = ("older", "default", "default", "older")


def _emitters(make_jitted, arg, compiled, n_per_call, pairs, fast_compile):
    """XLA's two CPU loop emitters on one program: fresh lowerings of it compiled by XLA with
    each (the default fusion emitters, and the older one of `jb.use_fast_compile`), in
    EMITTER_ORDER, JAX's caches cleared before each lowering; XLA's compile alone is timed, so
    that neither side pays for the process's first trace, which the program's own compile
    time includes. The program with the emitter this process does not use then runs
    alternately with `compiled`: {"default": {"xla_compile_s": median, "xla_compile_s_each"},
    "older": {...}, "run_time_older_over_default": per-pair ratio summary}."""
    import jax

    seconds, programs = {"older": [], "default": []}, {}
    for name in EMITTER_ORDER:
        jax.clear_caches()  # a lowering of its own: no compile found in a cache
        lowered = make_jitted().lower(arg)
        t = time.perf_counter()
        programs[name] = lowered.compile(compiler_options={"xla_cpu_use_fusion_emitters": name == "default"})
        seconds[name].append(time.perf_counter() - t)
    other = programs["default" if fast_compile else "older"]
    jax.block_until_ready(other(arg))
    older, default = (compiled, other) if fast_compile else (other, compiled)
    _, _, ratio = _paired(lambda: jax.block_until_ready(older(arg)), n_per_call,
                          lambda: jax.block_until_ready(default(arg)), n_per_call, pairs)
    return {**{name: dict(xla_compile_s=float(np.median(each)), xla_compile_s_each=each)
               for name, each in seconds.items()},
            "run_time_older_over_default": ratio}


def _opt_preset(make_jitted, arg, compiled, compile_s, n_per_call, pairs):
    """The per-kernel rollout compiled with XLA's default CPU preset instead of its own
    (`jb.rollout_compiler_options`), both run alternately: {"preset", "preset_compile_s",
    "default_compile_s", "ops_per_step_default", "run_time_over_default": per-pair ratio
    summary}; {} when the rollout has no preset of its own."""
    import jax

    import jaxbrace as jb

    preset = jb.rollout_compiler_options(one_kernel=False).get("xla_cpu_opt_preset")
    if preset is None:
        return {}
    other, other_s = _compile(make_jitted(), arg, options={"xla_cpu_opt_preset": "CPU_OPT_PRESET_DEFAULT"})
    jax.block_until_ready(other(arg))
    _, _, ratio = _paired(lambda: jax.block_until_ready(compiled(arg)), n_per_call,
                          lambda: jax.block_until_ready(other(arg)), n_per_call, pairs)
    return dict(preset=preset, preset_compile_s=compile_s, default_compile_s=other_s,
                ops_per_step_default=scan_body_op_count(other.as_text())["total"],
                run_time_over_default=ratio)


_PRESET_OF = {"one-kernel": "one_kernel", "per-kernel": "fast_compile"}  # $JAXBRACE_ROLLOUT_PRESET


def program_name(one_kernel: bool) -> str:
    """"one-kernel" or "per-kernel": a rollout program's name in bench.json and the README."""
    return "one-kernel" if one_kernel else "per-kernel"


def _other_program(params, scenario, one_kernel, mujoco_loop, n_mujoco, pairs):
    """The rollout compiled as the program that `jb.simulate` on arrays does not use (one_kernel
    True: each step of its scan as one XLA CPU function, `jaxbrace/_one_kernel.py`; False: a
    kernel per operation), run alternately with MuJoCo's loop: {"program", "compile_s",
    "us_per_step", "scan_body_ops", "paired_with_mujoco_euler", "records_max_rel_diff" (the
    largest difference of a float record from the default program's, relative to that
    record's largest magnitude), "position_mpe_max_rel_diff"}, and the compiled program;
    ({}, None) on a jaxlib the one-kernel rollout was not measured on."""
    import jax

    import jaxbrace as jb

    if not jb.rollout_compiler_options(one_kernel=True):
        return {}, None
    compiled, compile_s = _compile(jax.jit(lambda p: jb.simulate(p, scenario, one_kernel=one_kernel),
                                           compiler_options=jb.rollout_compiler_options(one_kernel=one_kernel)),
                                   params)
    got = jax.block_until_ready(compiled(params))
    want = jb.simulate(params, scenario)  # the default program, as results/ runs it
    n = scenario.n_steps
    ours, theirs, ratio = _paired(lambda: jax.block_until_ready(compiled(params)), n, mujoco_loop, n_mujoco, pairs)
    rel = max(_max_rel_diff(a, b) for a, b in zip(jax.tree.leaves(got[0]), jax.tree.leaves(want[0]))
              if np.asarray(b).dtype.kind == "f")
    mpe_a, mpe_b = np.asarray(got[1].position_mpe), np.asarray(want[1].position_mpe)
    return dict(program=program_name(one_kernel), compile_s=compile_s, us_per_step=float(np.median(ours)),
                scan_body_ops=scan_body_op_count(compiled.as_text()),
                paired_with_mujoco_euler=dict(us_per_step=ours, mujoco_us_per_step=theirs, ratio=ratio),
                records_max_rel_diff=rel,
                position_mpe_max_rel_diff=float(np.max(np.abs(mpe_a - mpe_b) / np.abs(mpe_b)))), compiled


ONE_KERNEL_GRADIENT = "reverse, checkpointed, one-kernel rollout (opt-in)"
PER_KERNEL_GRADIENT = "reverse, checkpointed, per kernel (a batch's program)"


def _one_kernel_gradient(params, gains0, scenario, compiled, gradient, checkpointed_gradient, pairs):
    """The checkpointed gradient through the one-kernel rollout (`gain_loss(...,
    one_kernel=True)`) against the one-kernel forward loss, run alternately, and against the
    per-kernel gradient: {"multiple_of_one_kernel_forward" (paired ratios),
    "one_kernel_forward_compile_s", "gradient_max_rel_diff" (largest difference from the
    per-kernel checkpointed gradient, relative to its largest magnitude)}."""
    import jax

    fwd, compile_s = _compile(jax.jit(lambda g: gain_loss(params, g, scenario, one_kernel=True)), gains0)
    jax.block_until_ready(fwd(gains0))
    _, _, ratio = _paired(lambda: jax.block_until_ready(compiled(gains0)), 1,
                          lambda: jax.block_until_ready(fwd(gains0)), 1, pairs)
    return dict(multiple_of_one_kernel_forward=ratio, one_kernel_forward_compile_s=compile_s,
                gradient_max_rel_diff=_max_rel_diff(gradient, checkpointed_gradient))


def _max_rel_diff(got, want) -> float:
    """Largest |got - want| relative to the largest |want| (arrays of one shape)."""
    got, want = np.asarray(got, dtype=float), np.asarray(want, dtype=float)
    return float(np.max(np.abs(got - want)) / max(float(np.max(np.abs(want))), 1e-300))


def traced_equations(jaxpr, primitive=None) -> int:
    """Equations of a jaxpr, those of the jaxprs inside its equations (loop bodies, calls,
    custom rules) included: what JAX's transformations and lowering walk. primitive: count
    only the equations of this primitive (a name, e.g. "sqrt"), or those for which this
    function of an equation is true (e.g. `_one_kernel.is_one_kernel_call`)."""
    from jax.extend.core import jaxprs_in_params

    def counted(e):
        if primitive is None:
            return True
        return primitive(e) if callable(primitive) else e.primitive.name == primitive

    return sum(counted(e) + sum(traced_equations(sub, primitive) for sub in jaxprs_in_params(e.params))
               for e in jaxpr.eqns)


def _fresh_trace_and_lower(make_jitted, arg) -> dict:
    """JAX's share of a compile: a trace and lowering with JAX's caches cleared (seconds; as
    in a fresh process: with them warm, the inner jitted rollout's trace and linearisation are
    reused, 0.32 against ~1 s for the rollout, 0.69 against ~6 s for the checkpointed gradient,
    2026-12-20) and the traced equations. Compiled executables held elsewhere stay valid."""
    import jax

    jax.clear_caches()
    t = time.perf_counter()
    traced = make_jitted().trace(arg)
    traced.lower()
    return dict(trace_and_lower_s=time.perf_counter() - t, traced_equations=traced_equations(traced.jaxpr.jaxpr))


def _memory_bytes(compiled):
    """XLA's buffer assignment of one call: arguments + outputs + temporaries (bytes)."""
    try:
        m = compiled.memory_analysis()
        return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes)
    except Exception:  # not every backend reports it
        return None


_KERNEL_FREE = {"get-tuple-element", "bitcast", "constant", "tuple", "parameter"}
# "%name = SHAPE opcode(": SHAPE is one array or a tuple of them, e.g. a multi-output fusion's
# "(f64[3]{0}, s64[3]{0})" (one level of nesting allowed)
_OPCODE = re.compile(r"= (?:\((?:[^()]|\([^()]*\))*\)|\S+) ([\w\-]+)\(")


def hlo_index(hlo_text: str):
    """(computations: name -> instruction lines, instructions: name -> line) of the text of
    a compiled HLO module (`compiled.as_text()`)."""
    comps, insts, current = {}, {}, None
    for line in hlo_text.splitlines():
        head = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if head and not line.startswith(" "):
            current = comps.setdefault(head.group(1), [])
        elif current is not None and line.startswith("  "):
            current.append(line)
            inst = re.match(r"\s+(?:ROOT )?%([\w.\-]+) = ", line)
            if inst:
                insts[inst.group(1)] = line
    return comps, insts


def scan_body_op_count(hlo_text: str, rank: int = 0) -> dict:
    """XLA operations executed per step of the rollout's scan.

    The step is the body of the longest while loop (`rank` 1: the next longest, e.g. a
    checkpointed gradient's forward pass beside its backward loop); it counts the instructions that do
    work (not get-tuple-element, bitcast, constant, tuple, parameter); a while loop nested
    in it counts with its body's ops times its known trip count, a conditional with its
    largest branch's (an upper bound: it runs one). The rollout runs its steps
    in blocks (an outer loop over blocks of periods, which draws the sensor noise of a
    block at once): the outer body's own ops count divided by the block length. A one-kernel
    step (`jaxbrace/_one_kernel.py`) is the loop whose body calls the marked function; that call
    counts as one operation, whatever loops its function holds.
    """
    comps, _ = hlo_index(hlo_text)

    def trips_of(line):
        trips = re.search(r'"known_trip_count":\{"n":"(\d+)"', line)
        return int(trips.group(1)) if trips else 1

    def ops(name, seen=(), skip_body=None):
        counts = {}
        for line in comps.get(name, []):
            m = _OPCODE.search(line)
            if not m or m.group(1) in _KERNEL_FREE:
                continue
            op = m.group(1)
            if op == "conditional":  # it runs one branch: count the largest
                names = re.search(r"branch_computations=\{([^}]*)\}", line)
                names = (names.group(1).split(",") if names else
                         re.search(r"true_computation=(%?[\w.\-]+), false_computation=(%?[\w.\-]+)", line).groups())
                branches = [ops(n.strip().lstrip("%"), seen + (name,)) for n in names]
                counts[op] = counts.get(op, 0) + 1
                for k, v in max(branches, key=lambda c: sum(c.values())).items():
                    counts[k] = counts.get(k, 0) + v
                continue
            if op == "while":
                body = re.search(r"body=%?([\w.\-]+)", line).group(1)
                if body == skip_body or name in seen:
                    continue
                counts[op] = counts.get(op, 0) + 1
                for k, v in ops(body, seen + (name,)).items():
                    counts[k] = counts.get(k, 0) + trips_of(line) * v
            else:
                counts[op] = counts.get(op, 0) + 1
        return counts

    whiles = [(name, re.search(r"body=%?([\w.\-]+)", l).group(1), l)
              for name, ls in comps.items() for l in ls if " while(" in l]
    # the loops inside a one-kernel step are not the scan's (a small loop that XLA hoisted
    # into a call of its own is, when it is the only one)
    inside = _inside_one_kernel_calls(comps)
    whiles = [w for w in whiles if w[0] not in inside] or whiles
    if not whiles:
        return {"total": 0}
    # a one-kernel rollout's step is the loop whose body calls the step's function (the block
    # loop around it has more lines); otherwise the longest body. The loops with a marked call
    # come first (a checkpointed gradient's backward loop, whose brace adjoint is one), then
    # the others by length (its forward pass)
    marked = [w for w in whiles if any(_is_marked_call(line) for line in comps.get(w[1], []))]
    whiles_by_length = (sorted(marked, key=lambda w: -len(comps.get(w[1], [])))
                        + sorted((w for w in whiles if w not in marked), key=lambda w: -len(comps.get(w[1], []))))
    _, body, _ = whiles_by_length[min(rank, len(whiles_by_length) - 1)]
    counts = {k: float(v) for k, v in ops(body).items()}
    for outer, inner, line in whiles:  # the block loop around the step loop
        if inner == body:
            n = trips_of(line)
            for k, v in ops(outer, skip_body=body).items():
                counts[k] = counts.get(k, 0.0) + v / n
    counts = {k: round(v, 2) for k, v in counts.items()}
    return {"total": round(sum(counts.values()), 1), **dict(sorted(counts.items(), key=lambda x: -x[1]))}


def _is_marked_call(line: str) -> bool:
    """Whether an HLO instruction line is a call marked `xla_cpu_small_call` (a one-kernel call)."""
    return " call(" in line and 'xla_cpu_small_call="true"' in line


def _inside_one_kernel_calls(comps) -> set:
    """Names of the computations that a call marked `xla_cpu_small_call` runs, with those
    they call in turn: one XLA CPU function each (`jaxbrace/_one_kernel.py`), so the marked
    call counts as one operation of the loop around it."""
    todo = [re.search(r"to_apply=%?([\w.\-]+)", line).group(1)
            for lines in comps.values() for line in lines
            if _is_marked_call(line) and "to_apply=" in line]
    seen = set()
    while todo:
        name = todo.pop()
        if name in seen or name not in comps:
            continue
        seen.add(name)
        todo += [n for line in comps[name] for n in re.findall(r"%([\w.\-]+)", line) if n in comps]
    return seen


def _dgemm_rate_one_core(n=1024):
    """Flops/s of a float64 n x n matmul (NumPy's BLAS) in a child pinned to one thread."""
    code = ("import numpy as np, time\n"
            f"a = np.random.rand({n}, {n}); b = np.random.rand({n}, {n}); a @ b\n"
            "ts = []\n"
            "for _ in range(5):\n"
            "    t = time.perf_counter(); a @ b; ts.append(time.perf_counter() - t)\n"
            f"print(2 * {n}**3 / min(ts))\n")
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True)
    return float(out.stdout.strip())


def _machine():
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return dict(cpu=cpu, cores=os.cpu_count(), platform=platform.platform(),
                python=platform.python_version(), load_avg_1min_at_start=os.getloadavg()[0])


def _versions():
    import importlib.metadata as md

    out = {}
    for pkg in ("jax", "jaxlib", "numpy", "mujoco", "mujoco-mjx", "numba"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out


def _patients(base_torso, n, seed=0):
    """Torsos of n patients: stiffness and damping x lognormal(0, 0.2), shapes (n, 3, 6)."""
    import jax.numpy as jnp

    rng = np.random.default_rng(seed)
    k = np.exp(rng.normal(0.0, 0.2, size=(n, 1, 1)))
    c = np.exp(rng.normal(0.0, 0.2, size=(n, 1, 1)))
    return base_torso._replace(
        stiffness=jnp.asarray(np.asarray(base_torso.stiffness)[None] * k),
        damping=jnp.asarray(np.asarray(base_torso.damping)[None] * c),
        mass=jnp.broadcast_to(base_torso.mass, (n, 3, 6)),
        rest_pose=jnp.broadcast_to(base_torso.rest_pose, (n, 18)),
    )


def run_bench(out_root="results", quick=False, devices=None, log=print) -> dict:
    """Run every measurement; write <out_root>/bench/{bench.json, README.md, bench.png}.

    `devices`: XLA CPU devices for the batched part (default one per core); must run
    before any JAX computation in the process. Returns the dict written to bench.json.
    """
    import jaxbrace as jb

    fast_compile = jb.use_fast_compile()  # as the command line; before the backend starts
    n_devices = jb.use_cpu_devices(devices)
    import jax
    import jax.numpy as jnp

    from jaxbrace import twin
    from .files import write_json, write_text_atomic
    from .peers import numba_loop, numpy_loop

    pick = 1 if quick else 0
    size = {k: (v[pick] if isinstance(v, tuple) and len(v) == 2 and not isinstance(v[0], tuple)
                else v) for k, v in SIZES.items()}
    batches = SIZES["batch_quick"] if quick else SIZES["batch"]
    t_start = time.perf_counter()
    res = dict(date_utc=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
               quick=bool(quick), xla_cpu_devices=n_devices, xla_fast_compile=fast_compile,
               xla_flags=os.environ.get("XLA_FLAGS", ""), machine=_machine(), versions=_versions(),
               scenario="NPIC, gain set 1, semi-implicit Euler, dt = 1 ms, full model with limb masses")

    base, params, sc0 = benchmark_case()
    dt = sc0.dt

    import mujoco

    # MuJoCo C stepping the twin open loop, holding the home-pose static forces: the
    # reference every ratio target divides by, so it is built first and run beside the
    # single rollout and each batch (`_paired`), as well as on its own (peers, 4c).
    brace_ml = twin.massless_limbs(base.brace)
    tau_hold = np.asarray(jb.inverse_dynamics(brace_ml, base.torso, jnp.zeros(18), jnp.zeros(18),
                                              jnp.zeros(18)))
    nm = size["mujoco_steps"]

    def mujoco_open_loop(integrator):
        model = twin.build_model(brace_ml, base.torso, timestep=dt, integrator=integrator)
        data = mujoco.MjData(model)

        def loop():
            mujoco.mj_resetData(model, data)
            data.ctrl[:] = tau_hold
            for _ in range(nm):
                mujoco.mj_step(model, data)

        loop()
        return loop

    mujoco_euler = mujoco_open_loop("Euler")

    # 1. one rollout ------------------------------------------------------------------
    n1 = size["single_steps"]
    sc1 = sc0._replace(n_steps=n1)
    one_kernel = jb.rollout_one_kernel()  # the program of `jb.simulate` on arrays

    def make_program(one_kernel):  # compiled as `jb.simulate` compiles the rollout (its XLA preset)
        return jax.jit(lambda p: jb.simulate(p, sc1, one_kernel=one_kernel)[1].position_mpe,
                       compiler_options=jb.rollout_compiler_options(one_kernel=one_kernel))

    def make_roll():  # the program of `jb.simulate` on arrays
        return make_program(one_kernel)

    compiled, compile_s = _compile(make_roll(), params)
    jax.block_until_ready(compiled(params))
    run_s = _median_time(lambda: jax.block_until_ready(compiled(params)))
    single_us = 1e6 * run_s / n1
    res["single"] = dict(n_steps=n1, program=program_name(one_kernel), us_per_step=single_us,
                         compile_s=compile_s, scan_body_ops=scan_body_op_count(compiled.as_text()))
    ours, theirs, ratio = _paired(lambda: jax.block_until_ready(compiled(params)), n1, mujoco_euler, nm,
                                  size["pairs"])
    res["single"]["paired_with_mujoco_euler"] = dict(us_per_step=ours, mujoco_us_per_step=theirs,
                                                     ratio=ratio)
    res["single"]["emitters"] = _emitters(make_roll, params, compiled, n1, size["pairs"], fast_compile)
    res["single"]["other_program"], other = _other_program(params, sc1, not one_kernel, mujoco_euler, nm,
                                                           size["pairs"])
    if not one_kernel or other is not None:  # the preset against XLA's default, on the per-kernel program
        per_kernel, per_kernel_s = ((compiled, compile_s) if not one_kernel else
                                    (other, res["single"]["other_program"]["compile_s"]))
        res["single"]["opt_preset"] = _opt_preset(lambda: make_program(False), params, per_kernel, per_kernel_s,
                                                  n1, size["pairs"])
    cold, warm = _persistent_cache_compile_s(n1)
    res["single"]["persistent_cache_compile_s"] = dict(first_process=cold, second_process=warm)
    log(f"single rollout: {single_us:.2f} us/step, compile {compile_s:.1f} s, "
        f"{res['single']['scan_body_ops']['total']} XLA ops per step; "
        f"{ratio['median']:.2f}x MuJoCo's step (pairs: {ratio['min']:.2f}-{ratio['max']:.2f}x)")

    # 5a. flops of one period (controller + plant)
    carry0 = jb.loop_init(params, sc1)
    period = jax.jit(lambda p, c: jb.loop_step(p, sc1, c, jnp.asarray(1))[0])
    cost = period.lower(params, carry0).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    flops = float(cost.get("flops", float("nan")))
    peak = _dgemm_rate_one_core()
    res["limit"] = dict(flops_per_step=flops, dgemm_flops_per_s_one_core=peak,
                        single_fraction_of_core_peak=flops / (single_us * 1e-6) / peak)

    # 2. batches --------------------------------------------------------------------
    res["batched"] = []

    def metrics_of(torsos, sc):
        return jb.simulate(params._replace(torso=torsos), sc)[1].position_mpe

    # each batch twice: jax.vmap (the batch the leading axis) and jb.vmap_minor (the last)
    for (n_pat, n_steps), batching in [(b, m) for b in batches for m in BATCHINGS]:
        sc = sc0._replace(n_steps=n_steps)
        chunk = min(n_pat // n_devices, CHUNK_PER_DEVICE) * n_devices
        vectorise = jb.vmap_minor if batching == "vmap_minor" else jax.vmap
        fn = jax.jit(vectorise(lambda t: metrics_of(t, sc)))
        torsos = _patients(base.torso, n_pat)
        chunks = [jax.tree.map(lambda a: a[i:i + chunk], torsos) for i in range(0, n_pat, chunk)]
        chunks = [jb.shard_batch(c) for c in chunks if jax.tree.leaves(c)[0].shape[0] == chunk]
        compiled, comp_s = _compile(fn, chunks[0])
        jax.block_until_ready(compiled(chunks[0]))  # warm-up

        def run_all():
            outs = [compiled(c) for c in chunks]
            return [np.asarray(o) for o in outs]

        done = len(chunks) * chunk
        # vmap_minor's batches, the ones the batched targets read, three times whatever
        # their size (a few s each), so that their ratio comes with a range
        walls, ratio = _bracketed(run_all, done * n_steps, mujoco_euler, nm,
                                  repeats=3 if batching == "vmap_minor" or n_pat * n_steps <= 2e6 else 1)
        wall = float(np.median(walls))
        entry = dict(patients=done, n_steps=n_steps, chunk=chunk, batching=batching, compile_s=comp_s,
                     wall_s=wall, patient_steps_per_s=done * n_steps / wall,
                     us_per_patient_step=1e6 * wall / (done * n_steps),
                     ratio_to_adjacent_mujoco_euler=ratio,
                     xla_bytes_per_call=_memory_bytes(compiled))
        res["batched"].append(entry)
        log(f"batched {done} x {n_steps} ({batching}): {entry['patient_steps_per_s']:.0f} patient-steps/s, "
            f"{entry['us_per_patient_step']:.2f} us per patient-step, wall {wall:.1f} s")
    best = max(res["batched"], key=lambda e: e["patient_steps_per_s"])
    res["limit"]["batched_fraction_of_core_peak"] = (
        flops * best["patient_steps_per_s"] / (peak * n_devices))

    # 3. gradients ------------------------------------------------------------------
    ng = size["grad_steps"]
    gains0 = jnp.stack([params.controller.k1, params.controller.k2, params.controller.k3])

    def loss(gains, sc, torso=None):
        return gain_loss(params, gains, sc, torso)

    scg = sc0._replace(n_steps=ng)
    fwd = jax.jit(lambda g: loss(g, scg))
    fwd_c, fwd_compile = _compile(fwd, gains0)
    jax.block_until_ready(fwd_c(gains0))
    fwd_s = _median_time(lambda: jax.block_until_ready(fwd_c(gains0)))
    # the multiples divide by this forward pass, compiled as the gradients are (XLA's default
    # preset: a rollout inside another jit takes that jit's options); the rollout's own
    # program (its preset, `jb.rollout_compiler_options`) is timed beside it
    fwd_own = jax.jit(lambda g: loss(g, scg), compiler_options=jb.rollout_compiler_options())
    fwd_own_c, _ = _compile(fwd_own, gains0)
    jax.block_until_ready(fwd_own_c(gains0))
    _, _, own_ratio = _paired(lambda: jax.block_until_ready(fwd_own_c(gains0)), 1,
                              lambda: jax.block_until_ready(fwd_c(gains0)), 1, size["grad_pairs"])
    res["gradients"] = dict(n_steps=ng, forward_s=fwd_s, forward_compile_s=fwd_compile, modes={},
                            forward_own_preset_over_forward=own_ratio)
    def make_checkpointed():
        return jax.jit(jax.grad(lambda g: loss(g, scg._replace(remat=True))))

    modes = {
        "reverse, checkpointed": make_checkpointed(),
        "reverse, no checkpoint": jax.jit(jax.grad(lambda g: loss(g, scg))),
        "forward (9 tangents)": jax.jit(jax.jacfwd(lambda g: loss(g, scg))),
    }
    if jb.rollout_one_kernel():  # the default above is one-kernel per pass; a batch's is per kernel
        modes[PER_KERNEL_GRADIENT] = jax.jit(jax.grad(
            lambda g: gain_loss(params, g, scg._replace(remat=True), one_kernel=False)))
    if jb.rollout_compiler_options(one_kernel=True):  # opt-in, beside the targets (other round-off)
        modes[ONE_KERNEL_GRADIENT] = jax.jit(jax.grad(
            lambda g: gain_loss(params, g, scg._replace(remat=True), one_kernel=True)))
    if quick:
        modes = {"reverse, checkpointed": modes["reverse, checkpointed"]}
    for name, fn in modes.items():
        c, comp_s = _compile(fn, gains0)
        g = np.asarray(c(gains0))
        # alternating with the forward rollout: the multiple is a median of per-pair ratios
        grad_us, _, ratio = _paired(lambda: jax.block_until_ready(c(gains0)), 1,
                                    lambda: jax.block_until_ready(fwd_c(gains0)), 1, size["grad_pairs"])
        res["gradients"]["modes"][name] = dict(
            s=float(np.median(grad_us)) * 1e-6, multiple_of_forward=ratio["median"],
            paired_with_forward=ratio, compile_s=comp_s, xla_bytes=_memory_bytes(c),
            finite=bool(np.all(np.isfinite(g))), longest_loop_body_ops=scan_body_op_count(c.as_text()),
            second_loop_body_ops=scan_body_op_count(c.as_text(), rank=1))
        log(f"gradient {name}: {ratio['median']:.2f} x forward, compile {comp_s:.1f} s")
        if name == "reverse, checkpointed":
            res["gradients"]["modes"][name]["emitters"] = _emitters(
                make_checkpointed, gains0, c, 1, size["grad_pairs"], fast_compile)
            checkpointed_gradient = g
        if name == ONE_KERNEL_GRADIENT:
            res["gradients"]["modes"][name].update(_one_kernel_gradient(
                params, gains0, scg, c, g, checkpointed_gradient, size["grad_pairs"]))
    if not quick:
        n_pat, n_steps = MEMORY_CHECK
        scm = sc0._replace(n_steps=n_steps, remat=True)
        torsos = _patients(base.torso, n_pat, seed=1)
        batch_grad = jax.jit(jax.grad(lambda g: jnp.mean(jax.vmap(lambda t: loss(g, scm, t))(torsos))))
        c, comp_s = _compile(batch_grad, gains0)
        res["gradients"]["memory"] = dict(patients=n_pat, n_steps=n_steps, compile_s=comp_s,
                                          xla_bytes=_memory_bytes(c))

    # 4. peers ----------------------------------------------------------------------
    peers = {}
    nn = size["numpy_steps"]
    packed = numpy_loop.pack(params, sc0)
    t = time.perf_counter()
    numpy_loop.rollout(*packed, nn)
    peers["numpy loop"] = dict(n_steps=nn, us_per_step=1e6 * (time.perf_counter() - t) / nn)
    log(f"numpy loop: {peers['numpy loop']['us_per_step']:.0f} us/step")
    nb = size["numba_steps"]
    if nb and numba_loop.available():
        t = time.perf_counter()
        numba_loop.rollout(*packed, 2)
        comp_s = time.perf_counter() - t
        run = _median_time(lambda: numba_loop.rollout(*packed, nb))
        peers["numba"] = dict(n_steps=nb, us_per_step=1e6 * run / nb, compile_s=comp_s)
        log(f"numba: {peers['numba']['us_per_step']:.1f} us/step (compile {comp_s:.0f} s)")
    else:
        peers["numba"] = dict(skipped="quick mode" if not nb else "numba not installed")

    for integrator, loop in (("Euler", mujoco_euler), ("RK4", mujoco_open_loop("RK4"))):
        peers[f"mujoco C open loop ({integrator})"] = dict(
            n_steps=nm, us_per_step=1e6 * _median_time(loop) / nm)
    log(f"mujoco C open loop: {peers['mujoco C open loop (Euler)']['us_per_step']:.2f} us/step (Euler)")

    params_ml = params._replace(brace=brace_ml)
    nc = size["mujoco_closed_steps"]
    sc_c = sc0._replace(n_steps=nc)
    controller = jb.make_controller(params_ml, sc_c)

    def closed_loop(n):
        plant = jb.MujocoPlant(brace_ml, base.torso, dt)
        return jb.run_closed_loop(plant, controller, n, params_ml.sensors, sc_c.sensors, params_ml.seed)

    closed_loop(2)  # compile the controller period
    t = time.perf_counter()
    closed_loop(nc)
    peers["mujoco C closed loop, JAX controller"] = dict(
        n_steps=nc, us_per_step=1e6 * (time.perf_counter() - t) / nc,
        note="MuJoCo C RK4 plant (jb.MujocoPlant, the torso wrench a JAX call at each of its 4 "
             "stages) and the JAX sensors + controller period (jb.run_closed_loop), one compiled "
             "program per period")

    from mujoco import mjx

    m = mjx.put_model(twin.build_model(brace_ml, base.torso, timestep=dt, integrator="Euler"))
    nx = size["mjx_steps"]
    taus = jnp.broadcast_to(jnp.asarray(tau_hold), (nx, 18))
    s0 = jb.State(jnp.zeros(18), jnp.zeros(18))
    single = jax.jit(lambda tt: twin.mjx_rollout(m, brace_ml, base.torso, s0, tt, torso_mode="step").q)
    c, comp_s = _compile(single, taus)
    jax.block_until_ready(c(taus))
    peers["mjx single"] = dict(n_steps=nx, compile_s=comp_s,
                               us_per_step=1e6 * _median_time(lambda: jax.block_until_ready(c(taus))) / nx)
    nbx = size["mjx_batch"] // n_devices * n_devices
    stiff = _patients(base.torso, nbx).stiffness
    sharding = jb.batch_sharding(nbx)
    if sharding is not None:  # the model's arrays replicated on every device of the batch
        replicated = jax.sharding.NamedSharding(sharding.mesh, jax.sharding.PartitionSpec())
        m = jax.tree.map(lambda a: jax.device_put(a, replicated) if isinstance(a, jax.Array) else a, m)
        stiff = jax.device_put(stiff, sharding)
    t = time.perf_counter()
    jax.block_until_ready(twin.mjx_batched_rollout(m, brace_ml, base.torso, stiff, s0, taus, torso_mode="step").q)
    comp_s = time.perf_counter() - t
    wall = _median_time(lambda: jax.block_until_ready(
        twin.mjx_batched_rollout(m, brace_ml, base.torso, stiff, s0, taus, torso_mode="step").q), repeats=2)
    peers["mjx batched"] = dict(patients=nbx, n_steps=nx, compile_plus_first_s=comp_s,
                                us_per_patient_step=1e6 * wall / (nbx * nx),
                                patient_steps_per_s=nbx * nx / wall)
    log(f"mjx single {peers['mjx single']['us_per_step']:.1f} us/step; batched "
        f"{peers['mjx batched']['us_per_patient_step']:.2f} us per patient-step")
    res["peers"] = peers

    # JAX's share of the compile times, last: it clears JAX's caches (which every timing above
    # would otherwise see in another state than before)
    res["single"].update(_fresh_trace_and_lower(make_roll, params))
    if "reverse, checkpointed" in res["gradients"]["modes"]:
        res["gradients"]["modes"]["reverse, checkpointed"].update(
            _fresh_trace_and_lower(make_checkpointed, gains0))

    res["targets"] = _targets(res)
    res["bench_wall_s"] = time.perf_counter() - t_start
    out = Path(out_root) / "bench"
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "bench.json", res)
    _plot(res, out / "bench.png")
    write_text_atomic(out / "README.md", _readme(res))
    log(f"wrote {out}/bench.json, README.md, bench.png ({res['bench_wall_s']:.0f} s)")
    return res


def _targets(res):
    """Each target of issue 11 as (value, limit, met) from this run's numbers."""
    single = res["single"]["us_per_step"]
    peers = res["peers"]
    t = []

    def add(name, value, limit, sense, unit="", pairs=None):
        met = None if value is None else (value <= limit if sense == "<=" else value >= limit)
        t.append(dict(target=name, value=value, limit=limit, sense=sense, met=met, unit=unit))
        if pairs is not None:  # a median of per-pair ratios: does every pair agree with it?
            t[-1]["pairs_range"] = [pairs["min"], pairs["max"]]
            t[-1]["every_pair"] = pairs["max"] <= limit if sense == "<=" else pairs["min"] >= limit

    # the ratio targets read the medians of per-pair ratios (`_paired`), not ratios of medians
    single_pairs = res["single"]["paired_with_mujoco_euler"]["ratio"]
    add("single step / MuJoCo C open-loop Euler step", single_pairs["median"], 3.0, "<=", "x", single_pairs)
    other = res["single"].get("other_program")
    if other:  # beside the target: the program that `jb.simulate` on arrays does not use
        pairs = other["paired_with_mujoco_euler"]["ratio"]
        add(f"single step, {other['program']} rollout (`JAXBRACE_ROLLOUT_PRESET={_PRESET_OF[other['program']]}`)"
            " / MuJoCo C open-loop Euler step", pairs["median"], 3.0, "<=", "x", pairs)
    add("NumPy loop step / single step", peers["numpy loop"]["us_per_step"] / single, 30.0, ">=", "x")
    nb = peers["numba"].get("us_per_step")
    add("single step / Numba step", None if nb is None else single / nb, 2.0, "<=", "x")
    b1000 = sorted((b for b in res["batched"] if b["patients"] == 1000), key=lambda b: b["wall_s"])
    if b1000:  # the faster of jax.vmap and jb.vmap_minor (a bench.json of before 2026-12-18 has one)
        how = f" ({b1000[0]['batching']})" if "batching" in b1000[0] else ""
        pairs = b1000[0]["ratio_to_adjacent_mujoco_euler"]
        add(f"batched (1000, all cores{how}) wall per patient-step / MuJoCo C Euler step",
            pairs["median"], 0.5, "<=", "x", pairs)
        if b1000[0]["n_steps"] == 4000:
            add(f"Monte Carlo 1000 x 4000 wall{how}", b1000[0]["wall_s"], 12.0, "<=", "s")
    g = res["gradients"]["modes"]
    add("reverse-mode gradient (checkpointed) / forward rollout",
        g["reverse, checkpointed"]["multiple_of_forward"], 3.0, "<=", "x",
        g["reverse, checkpointed"].get("paired_with_forward"))
    per_kernel = g.get(PER_KERNEL_GRADIENT)
    if per_kernel:  # beside the target: the program a batch of gradients gets
        add("reverse-mode gradient (checkpointed), per kernel (a batch's program, `one_kernel=False`) / "
            "forward rollout", per_kernel["multiple_of_forward"], 3.0, "<=", "x", per_kernel["paired_with_forward"])
    one = g.get(ONE_KERNEL_GRADIENT)
    if one:  # beside the target, as the one-kernel rollout's row
        add("reverse-mode gradient (checkpointed) through the one-kernel rollout (opt-in, "
            "`one_kernel=True`) / forward rollout", one["multiple_of_forward"], 3.0, "<=", "x",
            one["paired_with_forward"])
    mem = res["gradients"].get("memory")
    if mem and mem["xla_bytes"] is not None:
        add(f"gradient memory, {mem['patients']} patients x {mem['n_steps']} steps (XLA buffers)",
            mem["xla_bytes"] / 2**30, 1.0, "<", "GiB")
        t[-1]["met"] = t[-1]["value"] < 1.0
    add("compile, rollout", res["single"]["compile_s"], 3.0, "<=", "s")
    add("compile, reverse-mode gradient (checkpointed)", g["reverse, checkpointed"]["compile_s"],
        8.0, "<=", "s")
    return t


def _plot(res, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [("JAX single rollout", res["single"]["us_per_step"])]
    for b in res["batched"]:
        rows.append((f"JAX batched {b['patients']} {b.get('batching', 'vmap')} (per patient)", b["us_per_patient_step"]))
    for name, p in res["peers"].items():
        v = p.get("us_per_step", p.get("us_per_patient_step"))
        if v is not None:
            rows.append((name + (" (per patient)" if "us_per_patient_step" in p else ""), v))
    fig, ax = plt.subplots(figsize=(7, 0.35 * len(rows) + 1))
    ax.barh([r[0] for r in rows][::-1], [r[1] for r in rows][::-1],
            color=["C0" if r[0].startswith("JAX") else "C7" for r in rows][::-1])
    ax.set_xscale("log")
    ax.set_xlabel("wall time per (patient-)step (us), log scale")
    ax.set_title("closed-loop step cost, one run (" + res["date_utc"][:10] + ")", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _count(n) -> str:
    """An integer with thousands separators; '?' for a bench.json that lacks it."""
    return "?" if n is None else f"{n:,}"


def _fmt(v, digits=3):
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def _backward_sentence(res) -> str:
    """How the checkpointed gradient runs its steps (README): one function per pass, or per kernel."""
    modes = res["gradients"]["modes"]
    if PER_KERNEL_GRADIENT not in modes:  # a bench.json of before 2026-12-22, or the per-kernel preset
        return f"checkpointed, the recomputed forward step and its transpose, {_backward_ops_sentence(res)}"
    ops = modes["reverse, checkpointed"].get("longest_loop_body_ops", {}).get("total", float("nan"))
    return ("checkpointed: the default for a single gradient (`jb.simulate` traced in `jax.grad`, no "
            "`jax.vmap` in sight; `jaxbrace._one_kernel.one_kernel_checkpoint`) runs each step of the "
            "forward pass as one XLA CPU function, the step's linearisation (of the differentiated "
            "inputs only), whose residuals it keeps (~32 kB per step, up to 256 MiB; a longer rollout "
            "recomputes them in the backward pass), and each step of the backward pass as one, their "
            f"transpose (of the non-zero cotangents only): {ops:.1f} XLA operations per backward step. "
            "A batch of gradients (a "
            "`jax.vmap` in sight), `one_kernel=False` or `JAXBRACE_ROLLOUT_PRESET=fast_compile` get the "
            "per-kernel program, the recomputed forward step and its transpose, "
            f"{_backward_ops_sentence(res, PER_KERNEL_GRADIENT)}")


def _backward_ops_sentence(res, name="reverse, checkpointed") -> str:
    """The per-kernel checkpointed gradient's steps in XLA operations beside the rollout's, and
    the bound that puts on its multiple."""
    mode = res["gradients"]["modes"].get(name, {})
    ops = mode.get("longest_loop_body_ops")  # absent in a bench.json of before 2026-12-17
    if ops is None:
        return "several times the forward step's XLA operations"
    single = _per_kernel_entry(res["single"])["scan_body_ops"]["total"]
    text = (f"{ops['total']:.0f} XLA operations per step ({ops['total'] / single:.1f}x "
            "the per-kernel forward step's; the small products' derivatives are contractions there and the "
            "solves' derivatives reuse their factors, `jaxbrace._linalg.contraction_tangents`)")
    forward = mode.get("second_loop_body_ops")  # absent before 2026-12-18
    if forward is None:
        return text
    total = (ops["total"] + forward["total"]) / single
    return (text + f"; with the gradient's forward pass ({forward['total']:.0f} operations, the "
            f"step and the values it keeps) that is {total:.1f}x the rollout's operations. "
            "A checkpointed gradient runs each step twice (the forward pass and its "
            "recomputation) and then the step's transpose, which needs about one operation "
            "per operand of each product: that puts its floor near 3x the rollout's "
            "operations, so the 3x target would need a nearly free transpose or no "
            "recomputation (keeping every intermediate instead: the 'reverse, no checkpoint' "
            "row below, whose stores cost more than the recomputation)")


def _paired_sentence(p) -> str:
    r = p["ratio"]
    return (f"Run alternately with MuJoCo C's open-loop Euler loop ({r['pairs']} pairs): our step "
            f"{min(p['us_per_step']):.3g}-{max(p['us_per_step']):.3g} us, MuJoCo's "
            f"{min(p['mujoco_us_per_step']):.3g}-{max(p['mujoco_us_per_step']):.3g} us; per-pair ratio "
            f"**{r['median']:.2f}x** (median; {r['min']:.2f}-{r['max']:.2f}x), the number the target reads. ")


def _emitters_sentence(entry, what) -> str:
    """What XLA's older CPU loop emitter (`jb.use_fast_compile`) changes for one program (README)."""
    e = entry.get("emitters")
    if not e:
        return ""
    r = e["run_time_older_over_default"]
    return (f"With XLA's older CPU loop emitter (`jb.use_fast_compile`, `JAXBRACE_FAST_COMPILE=on`; "
            f"the test suite uses it, the command line does not: its round-off differs, which "
            f"the ill-conditioned results amplify, CHANGELOG 2026-12-18) XLA compiles {what} in "
            f"{_seconds_each(e['older'])} against {_seconds_each(e['default'])} with the default "
            "(XLA's compile alone of a fresh lowering, in the order older, default, default, older); "
            + _against_default(r, "its"))


def _seconds_each(entry) -> str:
    """'a and b s' of an emitter's compile times (README)."""
    return " and ".join(f"{t:.2f}" for t in entry["xla_compile_s_each"]) + " s"


def _against_default(r, whose) -> str:
    """'run alternately (N pairs), <whose> run time is R x the default's (min-max x). '"""
    return (f"run alternately ({r['pairs']} pairs), {whose} run time is {r['median']:.3f}x the "
            f"default's ({r['min']:.3f}-{r['max']:.3f}x). ")


def _preset_text(s, bounds=False) -> str:
    """What the rollout's own XLA preset (`jb.rollout_compiler_options`) changes (README): a
    sentence for the rollout's section, or (bounds) a clause for the bounds paragraph."""
    e = s.get("opt_preset")
    if not e:
        return ""
    r = e["run_time_over_default"]
    if bounds:
        return (f"; compiled with XLA's FAST_COMPILE preset, as `jb.simulate` compiles it; XLA's default "
                f"pipeline fuses more, {e['ops_per_step_default']} operations, and recomputes cheap "
                f"producers inside each consumer, so it runs {1 / r['median']:.2f}x as long")
    return (f"The rollout is compiled as `jb.simulate` compiles it, with XLA CPU's "
            f"{e['preset'].replace('CPU_OPT_PRESET_', '')} preset (`jb.rollout_compiler_options`; for the "
            f"per-kernel program the same values as XLA's default pipeline, bit for bit, "
            f"`tests/test_rollout_preset.py`). The per-kernel program with the default "
            f"pipeline instead ({e['ops_per_step_default']} XLA operations per step, compile "
            f"{e['default_compile_s']:.2f} s against {e['preset_compile_s']:.2f} s), "
            + _against_default(r, "the preset's"))


def _per_kernel_entry(s) -> dict:
    """The per-kernel program's entry of a run's "single" section: the section itself, or its
    other program (a bench.json of before 2026-12-21 has only the first)."""
    if s.get("program", "per-kernel") == "per-kernel" or not s.get("other_program"):
        return s
    return s["other_program"]


def _one_kernel_entry(s) -> dict:
    """The one-kernel program's entry of a run's "single" section ({} when it has none)."""
    if s.get("program") == "one-kernel":
        return s
    return s.get("other_program") or s.get("one_kernel") or {}


def _other_program_text(s, bounds=False) -> str:
    """The program that `jb.simulate` on arrays does not use, beside the one it does (README):
    a sentence for the rollout's section, or (bounds) a clause for the bounds paragraph."""
    e, one = s.get("other_program"), _one_kernel_entry(s)
    if not e or not one:
        return ""
    if bounds:
        return (f"; compiled into one function per step, the one-kernel program, the same operations take "
                f"{one['us_per_step']:.1f} us per step")
    r = e["paired_with_mujoco_euler"]["ratio"]
    per = _per_kernel_entry(s)
    return (f"`jb.simulate` on arrays (and so the command line) compiles each step of the rollout's scan as "
            f"one XLA CPU function instead of a kernel per operation (`jaxbrace/_one_kernel.py`; the loop "
            f"around the step stays XLA's: compiling the whole loop as one function ran ~10 % faster but "
            f"compiled 1.6x as long, CHANGELOG 2026-12-21) unless `JAXBRACE_ROLLOUT_PRESET` says otherwise. "
            f"The {e['program']} program (`JAXBRACE_ROLLOUT_PRESET={_PRESET_OF[e['program']]}`), run the "
            f"same way, takes {e['us_per_step']:.2f} us per step, {r['median']:.2f}x MuJoCo C's step (median "
            f"of {r['pairs']} alternating pairs, {r['min']:.2f}-{r['max']:.2f}x), and {e['compile_s']:.2f} s to "
            f"compile; its scan body executes {per['scan_body_ops']['total']} XLA operations per step, "
            "each a kernel launch, which set the per-kernel program's time. XLA emits the one function "
            "with its older IR emitter, which rounds differently: the two programs' records differ by up to "
            f"{e['records_max_rel_diff']:.1e} of their largest magnitude and their position MPEs by "
            f"{e['position_mpe_max_rel_diff']:.1e} relative (CHANGELOG, 2026-12-21: what `results/` moved by "
            "when the one-kernel program became the default). ")


def _one_kernel_gradient_text(e, checkpointed) -> str:
    """The checkpointed gradient through the one-kernel rollout (README, gradients section)."""
    r = e["multiple_of_one_kernel_forward"]
    # both multiples divide by runs of the same forward program, paired, so their ratio holds
    # where the host's load moved between the two modes' runs (their absolute times do not)
    share = (f" ({e['multiple_of_forward'] / checkpointed['multiple_of_forward']:.2f}x the per-kernel "
             "gradient, each as a multiple of the forward rollout that it alternated with)"
             if checkpointed.get("multiple_of_forward") else "")
    return (f"The checkpointed gradient through the one-kernel rollout (`jb.simulate(..., one_kernel=True)` "
            f"inside `jax.grad`, opt-in for gradients) takes {e['s']:.3g} s{share}, {e['multiple_of_forward']:.2f}x the "
            f"forward rollout above and {r['median']:.2f}x the one-kernel forward loss ({r['pairs']} pairs, "
            f"{r['min']:.2f}-{r['max']:.2f}x; that forward compiles in {e['one_kernel_forward_compile_s']:.1f} s): "
            "each step of its forward pass and of its backward pass runs as one XLA CPU function. It compiles in "
            f"{e['compile_s']:.1f} s, and its gradient differs from the per-kernel one by "
            f"{e['gradient_max_rel_diff']:.1e} of its largest entry (the older IR emitter's round-off). "
            "It is `jax.checkpoint` of the marked step (the nominal tuning objective's, "
            "`tuning.objective.make_objective`): a `jax.jacrev` of it, or a `jax.vmap` of your own jit "
            "of it, compiles only with `jb.rollout_compiler_options(one_kernel=True)` on the outermost "
            "jit. The default checkpointed gradient (the first row) needs no options: its marked calls "
            "are `jax.custom_batching.custom_vmap`s that run per kernel once batched.")


def _own_forward_clause(g) -> str:
    """The forward loss compiled with the rollout's own preset against the default (README)."""
    r = g.get("forward_own_preset_over_forward")
    if not r:
        return ""
    return (f"; the same loss compiled with it runs in {r['median']:.3f}x the time ({r['pairs']} pairs, "
            f"{r['min']:.3f}-{r['max']:.3f}x), so against that forward pass each multiple below is "
            f"{1 / r['median']:.2f}x larger")


def _minor_sentence(res) -> str:
    """How jb.vmap_minor's batches compare with jax.vmap's in this run (README)."""
    walls = {(b["patients"], b["n_steps"], b.get("batching", "vmap")): b["wall_s"] for b in res["batched"]}
    pairs = [(p, walls[(p, n, "vmap_minor")] / walls[(p, n, "vmap")])
             for (p, n, how) in walls if how == "vmap" and (p, n, "vmap_minor") in walls]
    if not pairs:
        return "not run here (`python benchmarks/minor_vmap_probe.py` compares them)"
    each = ", ".join(f"{r:.2f}x ({p} patients)" for p, r in pairs)
    return f"its batches below take {each} of `jax.vmap`'s wall time"


def _batched_target_sentence(res) -> str:
    """Whether this run's best batch of 1000 patients meets its target (README)."""
    met = [t["met"] for t in res["targets"] if t["target"].startswith("batched")]
    if not met or met[0] is None:
        return "the batched target was not measured in this run"
    return ("with it the batch of 1000 meets its target in this run" if met[0]
            else "the batch of 1000 still misses its target in this run")


def _readme(res):
    s, lim, g = res["single"], res["limit"], res["gradients"]
    checkpointed = g["modes"].get("reverse, checkpointed", {})
    lines = [
        "# Benchmark: the closed-loop step and its peers",
        "",
        f"Written by `python -m jaxbrace.experiments.bench{' --quick' if res['quick'] else ''}` on "
        f"{res['date_utc']} ({res['bench_wall_s']:.0f} s). Every number below is from that run; "
        "times are medians after a warm-up, compile times the first lower + compile.",
        "",
        f"Machine: {res['machine']['cpu']}, {res['machine']['cores']} cores, "
        f"{res['xla_cpu_devices']} XLA CPU devices; load average at start "
        f"{res['machine']['load_avg_1min_at_start']:.2f} (other jobs on the machine slow every "
        "number here; the ratio targets are medians of ratios of runs made side by side, "
        "ours alternating with MuJoCo's). Versions: "
        + ", ".join(f"{k} {v}" for k, v in res["versions"].items() if v) + ".",
        "",
        f"Scenario: {res['scenario']}.",
        "",
        "## Targets (issue 11)",
        "",
        "| target | this run | limit | met |",
        "| --- | --- | --- | --- |",
    ]
    for t in res["targets"]:
        if t["met"] is None:
            met = "not measured"
        elif t["met"]:
            met = "yes"
            if not t.get("every_pair", True):  # the load moved some pairs across the limit
                lo, hi = t["pairs_range"]
                met = f"yes in the median; not in every pair ({_fmt(lo)}-{_fmt(hi)} {t['unit']})"
        else:
            factor = t["value"] / t["limit"] if t["sense"].startswith("<") else t["limit"] / t["value"]
            met = f"**no**, by {factor:.2f}x"
        unit = f" {t['unit']}" if t["value"] is not None else ""
        lines.append(f"| {t['target']} | {_fmt(t['value'])}{unit} | {t['sense']} "
                     f"{_fmt(t['limit'])} {t['unit']} | {met} |")
    per = _per_kernel_entry(s)
    per_op = per["us_per_step"] / max(per["scan_body_ops"]["total"], 1)
    lines += [
        "",
        "What bounds the misses: the per-kernel step is "
        f"{per['scan_body_ops']['total']} XLA operations at ~{per_op:.2f} us each (its step "
        f"time / its op count{_preset_text(s, bounds=True)}): the cost of launching each small operation, "
        f"not arithmetic{_other_program_text(s, bounds=True)}, at {100 * lim['single_fraction_of_core_peak']:.1f} % of one core's "
        f"dgemm rate (the default program's step). MuJoCo C runs "
        "its whole step as one compiled C function. XLA runs the step's operations on its "
        "dataflow executor, concurrently, because some of its buffers exceed the 512 bytes under "
        "which it would run them one after the other at a lower cost per operation (the 18 x 18 "
        "M and J, the block of records, and already every (3, 6, 6) array of per-platform "
        "blocks, 864 bytes; `python benchmarks/sequential_executor_probe.py` times the step with "
        "that threshold patched out of a copy of jaxlib, and its concurrent executor is what "
        "other jobs on the machine slow most, MuJoCo's single thread less). Batching amortises the dispatch, but the batch is the leading "
        "(major) axis of every array, so the per-patient work runs as loops over axes of 3 or 6 "
        "that do not vectorise, and a fused kernel recomputes its inputs for each of its output "
        "elements (`python benchmarks/profile_step.py 50 100`: the model's terms take about 60 % "
        "of a batched step, the two block eliminations about 25 %; "
        "`python benchmarks/batch_minor_probe.py` times the hottest kernel written with the "
        "batch as the last axis; `jb.vmap_minor` runs the whole step that way, by evaluating its "
        f"jaxpr with a trailing batch axis: {_minor_sentence(res)}; since 2026-12-20 it sums "
        "the legs' mass-matrix moments and point forces without writing their per-leg arrays and "
        "computes the values that a kernel reads several times per element (sin and cos, the "
        "pivoting's picked row, the arms and rotations: `_layout_hints.reread`) in kernels of "
        f"their own; {_batched_target_sentence(res)}). Reverse mode adds a backward step, "
        f"{_backward_sentence(res)}. "
        "Compile times are XLA compiling the model and the 6 x 6 eliminations (and, for the "
        "gradient, their transpose; the eliminations' column steps are a loop since 2026-12-25, "
        "compiled once instead of six times: the rollout's LLVM IR 45,400 -> 39,528 lines "
        "before LLVM's passes, the checkpointed gradient's 113,799 -> 104,433, "
        "`XLA_FLAGS=--xla_dump_to`): "
        f"JAX's tracing and lowering of the rollout's {_count(s.get('traced_equations'))} traced "
        "equations is a part of it (a trace and lowering with JAX's caches cleared: "
        f"{s.get('trace_and_lower_s', float('nan')):.2f} s; of the checkpointed gradient's "
        f"{_count(checkpointed.get('traced_equations'))}: "
        f"{checkpointed.get('trace_and_lower_s', float('nan')):.2f} s), "
        "the rest is XLA's, and most of that is LLVM compiling the one-kernel functions. "
        "`perf record` of XLA's compile, per thread (2026-12-22, 2 cores; "
        "`python benchmarks/compile_profile.py roll|grad`): the 10,000-step rollout's "
        "one-kernel step is one LLVM function, whose thread spent 4.1 s (LLVM's IR passes 2.4 s, "
        "machine code 1.2 s) of a 4.9 s XLA compile, the other thread 1.9 s, XLA's HLO passes "
        "0.5 s; the 2,000-step checkpointed gradient's two functions (the linearisation and "
        "its transpose) took 5.6 and 5.5 s on the two threads of an 8.3 s XLA compile, its HLO "
        "passes 1.4 s. So on 2 cores the compile is bound by the CPU that LLVM spends on the "
        "marked functions' code: with the rollout's step split into two marked functions (the "
        "controller, the plant; tried 2026-12-22) the threads were balanced and the compile "
        "took as long (4.8-5.1 s against 4.3-5.6 s, two fresh processes each). XLA's older loop "
        "emitter changes only how the per-kernel rest is emitted (below), and the command "
        "line's persistent compilation cache removes the compile from every run after the "
        "first (see below).",
    ]
    lines += [
        "",
        "## One rollout",
        "",
        f"{s['n_steps']} steps: **{s['us_per_step']:.2f} us per step**, compile {s['compile_s']:.2f} s. "
        + _paired_sentence(s["paired_with_mujoco_euler"])
        + (f"With the persistent compilation cache of the command line (`--compile-cache`, "
           f"`jb.use_compile_cache`), a fresh process compiles it in "
           f"{s['persistent_cache_compile_s']['first_process']:.2f} s and the next one loads it in "
           f"{s['persistent_cache_compile_s']['second_process']:.2f} s. "
           if "persistent_cache_compile_s" in s else "")
        + _emitters_sentence(s, "the rollout")
        + _preset_text(s)
        + _other_program_text(s)
        + f"The compiled scan body of the {s.get('program', 'per-kernel')} program executes "
        f"{s['scan_body_ops']['total']} XLA operations per step ("
        + ", ".join(f"{k} {v}" for k, v in s["scan_body_ops"].items() if k != "total") + ").",
        "",
        f"Flops of one period (controller + plant, XLA cost analysis): {lim['flops_per_step']:.3g}; "
        f"a single core's float64 dgemm rate here: {lim['dgemm_flops_per_s_one_core'] / 1e9:.2f} GFlop/s. "
        f"So the single rollout runs at {100 * lim['single_fraction_of_core_peak']:.2f} % of one core's "
        f"peak and the best batch at {100 * lim['batched_fraction_of_core_peak']:.2f} % of all cores': "
        "a step is a few hundred tiny operations (6 x 6 blocks), so the per-operation dispatch of "
        "XLA's CPU runtime, not arithmetic, sets the per-kernel rollout's time; the one-kernel program "
        "removes the dispatch, and its one function, emitted by XLA's older IR emitter from straight-line "
        "code over 6 x 6 blocks, runs at the fraction above; batching amortises the dispatch.",
        "",
        "## Batches of patients (all cores)",
        "",
        "Each timed batch run sits between two runs of MuJoCo's open loop; the ratio divides "
        "its wall time per patient-step by their mean (median over the timed runs; range in brackets). "
        "Each batch runs twice: `jax.vmap` (the batch the leading axis of every array) and "
        "`jb.vmap_minor` (the same values to round-off, the batch the last axis inside, and each step "
        "of the rollout one XLA CPU function, as `jb.simulate` compiles it on arrays: "
        "`jaxbrace/_one_kernel.py`); the targets read the faster.",
        "",
        "| patients | steps | batching | patient-steps/s | us per patient-step | x MuJoCo C Euler step | wall (s) | compile (s) | XLA buffers per call (MiB) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for b in res["batched"]:
        mib = None if b["xla_bytes_per_call"] is None else b["xla_bytes_per_call"] / 2**20
        r = b["ratio_to_adjacent_mujoco_euler"]
        lines.append(f"| {b['patients']} | {b['n_steps']} | {b.get('batching', 'vmap')} | {b['patient_steps_per_s']:.0f} | "
                     f"{b['us_per_patient_step']:.3g} | {r['median']:.3g} [{r['min']:.3g}-{r['max']:.3g}] | "
                     f"{b['wall_s']:.2f} | {b['compile_s']:.1f} | {_fmt(mib)} |")
    lines += [
        "",
        f"## Gradients wrt the 9 NPIC gains ({g['n_steps']} steps; forward rollout {g['forward_s']:.3g} s)",
        "",
        "Each gradient runs alternately with the forward rollout; x forward is the median of the",
        "per-pair ratios (range in brackets). The forward rollout is compiled as the gradients are,",
        "with XLA's default pipeline (a rollout inside another jit takes that jit's options; with the",
        "rollout's own FAST_COMPILE preset a gradient rounds differently, so none uses it)"
        + _own_forward_clause(g) + ".",
        "",
        "| mode | time (s) | x forward | compile (s) | XLA buffers (MiB) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, m in g["modes"].items():
        mib = None if m["xla_bytes"] is None else m["xla_bytes"] / 2**20
        r = m.get("paired_with_forward")  # absent in a bench.json of before 2026-12-17
        spread = f" [{r['min']:.2f}-{r['max']:.2f}]" if r else ""
        lines.append(f"| {name} | {m['s']:.3g} | {m['multiple_of_forward']:.2f}{spread} | {m['compile_s']:.1f} | {_fmt(mib)} |")
    checkpointed = g["modes"].get("reverse, checkpointed", {})
    if checkpointed.get("emitters"):
        lines += ["", _emitters_sentence(checkpointed, "the checkpointed gradient").strip()]
    if g["modes"].get(ONE_KERNEL_GRADIENT):
        lines += ["", _one_kernel_gradient_text(g["modes"][ONE_KERNEL_GRADIENT], checkpointed)]
    if "memory" in g:
        mm = g["memory"]
        lines += ["", f"Checkpointed reverse mode over {mm['patients']} patients x {mm['n_steps']} steps: "
                  f"XLA buffers {_fmt(None if mm['xla_bytes'] is None else mm['xla_bytes'] / 2**20)} MiB "
                  f"(compile {mm['compile_s']:.1f} s)."]
    lines += ["", "## Peers (same model and scenario, same run)", "",
              "| peer | us per step | steps | notes |", "| --- | --- | --- | --- |"]
    for name, p in res["peers"].items():
        if "skipped" in p:
            lines.append(f"| {name} | — | — | skipped: {p['skipped']} |")
            continue
        v = p.get("us_per_step", p.get("us_per_patient_step"))
        note = p.get("note", "")
        if "compile_s" in p:
            note = (note + "; " if note else "") + f"compile {p['compile_s']:.1f} s"
        if "patients" in p:
            note = (note + "; " if note else "") + f"{p['patients']} patients, per patient-step"
        lines.append(f"| {name} | {v:.3g} | {p['n_steps']} | {note} |")
    lines += [
        "",
        "The NumPy and Numba peers live in `jaxbrace/experiments/peers/` (not `benchmarks/`) so "
        "that `jaxbrace bench` runs after a plain `pip install .`; `tests/test_bench_peers.py` "
        "checks the NumPy peer against `jb.simulate` to 1e-9. The Numba peer is the same source "
        "compiled with `numba.njit` (optional dependency: `pip install .[bench]`). The MuJoCo "
        "peers step the twin with massless legs (`twin.massless_limbs`), so they do less work "
        "than our model with limb masses; the open-loop loop holds the home-pose static forces.",
        "",
        "![bar chart](bench.png)",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    """`python -m jaxbrace.experiments.bench`: the same as `jaxbrace bench` (flags and checks)."""
    from .cli import command_main

    return command_main("bench")(argv)


if __name__ == "__main__":
    raise SystemExit(main())
