"""Where XLA's compile of the rollout (or of its checkpointed gradient) spends its time, per thread.

    python benchmarks/compile_profile.py [roll|grad] [N_STEPS]     (default: roll 10000; grad 2000)

Lowers the bench's NPIC program (`jb.simulate` on arrays as the command line compiles it, or
the checkpointed gradient of the tuning loss wrt K1-K3 inside `jax.jit(jax.grad(...))`),
then compiles it under Linux `perf record -g` (999 Hz) and reads the samples back with
`perf script`: per thread, its samples (ms of CPU) and how many of them lie under XLA's
HLO passes, its thunk emission, the MLIR fusion emitters, LLVM's IR optimisation and
LLVM's machine-code generation (a sample counts for every category on its stack). Needs
`perf` with permission to profile this process (`perf_event_paranoid` <= 2); not a test.

What it showed on 2026-12-22 (2 cores, jaxlib 0.10.2; the host shared, so the times move
by ~1.3x from run to run). The 10,000-step rollout (XLA compile 4.9 s under perf): one
thread 4.1 s, of it LLVM's IR passes 2.4 s and machine code 1.2 s (the one-kernel step's
function, with some per-kernel kernels); a second thread 1.9 s (MLIR emitters 0.3 s, LLVM
1.4 s); the compiling thread 1.3 s (HLO passes 0.5 s, thunk emission 0.2 s). The 2,000-step
gradient (8.3 s under perf): two LLVM threads of 5.6 and 5.5 s (IR passes 3.5 and 3.1 s:
the linearisation's and the transpose's functions), the compiling thread 3.1 s (HLO passes
1.4 s). So on 2 cores XLA's compile is bound by the CPU time LLVM spends on the marked
functions' code, spread over both cores already for the gradient.
"""

import collections
import os
import shutil
import subprocess
import sys
import tempfile
import time

# the frames whose presence on a sample's stack puts it in a category (C++ symbol fragments)
CATEGORIES = {
    "HLO passes": "CpuCompiler::RunHloPasses",
    "thunk emission": "ThunkEmitter::EmitHloComputation",
    "MLIR fusion emitters": "FusionCompiler::Compile",
    "LLVM IR passes": "IrCompiler::RunIrPasses",
    "LLVM machine code": "IrCompiler::EmitMachineCode",
}
RATE_HZ = 999


def _compile_in_this_process(what: str, n_steps: int):
    """Lower the program, then compile it (the part perf records is this whole process; the
    lowering's samples fall on the Python thread, outside the categories)."""
    import jax
    import jax.numpy as jnp

    import jaxbrace as jb
    from jaxbrace.experiments.bench import benchmark_case, gain_loss

    _, params, scenario = benchmark_case()
    sc = scenario._replace(n_steps=n_steps)
    if what == "roll":
        lowered = jax.jit(lambda p: jb.simulate(p, sc, one_kernel=jb.rollout_one_kernel())[1].position_mpe,
                          compiler_options=jb.rollout_compiler_options()).lower(params)
    else:
        gains = jnp.stack([params.controller.k1, params.controller.k2, params.controller.k3])
        sc = sc._replace(remat=True)
        lowered = jax.jit(jax.grad(lambda g: gain_loss(params, g, sc))).lower(gains)
    t = time.perf_counter()
    lowered.compile()
    print(f"XLA compile {time.perf_counter() - t:.2f} s (under perf)", flush=True)


def _samples(script_text: str):
    """(thread id, [frame symbols]) per sample of `perf script -F tid,ip,sym` output."""
    samples, current = [], None
    for line in script_text.splitlines():
        if not line.strip():
            if current:
                samples.append(current)
            current = None
        elif current is None:
            current = (int(line.split()[0]), [])
        else:
            parts = line.strip().split(None, 1)
            if len(parts) > 1:
                current[1].append(parts[1])
    if current:
        samples.append(current)
    return samples


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        _compile_in_this_process(sys.argv[2], int(sys.argv[3]))
        return
    what = sys.argv[1] if len(sys.argv) > 1 else "roll"
    if what not in ("roll", "grad"):
        sys.exit(f"compile_profile: the program is 'roll' or 'grad', not {what!r}")
    n_steps = int(sys.argv[2]) if len(sys.argv) > 2 else (10000 if what == "roll" else 2000)
    if shutil.which("perf") is None:
        sys.exit("compile_profile: needs Linux `perf` on PATH")
    with tempfile.TemporaryDirectory() as folder:
        data = os.path.join(folder, "perf.data")
        subprocess.run(["perf", "record", "-F", str(RATE_HZ), "-g", "-o", data, sys.executable, __file__,
                        "--child", what, str(n_steps)], check=True)
        text = subprocess.run(["perf", "script", "-i", data, "-F", "tid,ip,sym"], check=True,
                              capture_output=True, text=True).stdout
    per_thread = collections.defaultdict(collections.Counter)
    for tid, frames in _samples(text):
        stack = " ".join(frames)
        per_thread[tid]["all"] += 1
        for name, frame in CATEGORIES.items():
            if frame in stack:
                per_thread[tid][name] += 1
    ms = 1000.0 / RATE_HZ
    print(f"{what}, {n_steps} steps: CPU ms per thread (threads with >= 100 ms)")
    for tid, counts in sorted(per_thread.items(), key=lambda item: -item[1]["all"]):
        if counts["all"] * ms < 100:
            continue
        parts = ", ".join(f"{name} {counts[name] * ms:.0f}" for name in CATEGORIES if counts[name])
        print(f"  thread {tid}: {counts['all'] * ms:.0f} ms" + (f" ({parts})" if parts else ""))


if __name__ == "__main__":
    main()
