"""Whole-step batch-minor layout, without rewriting the model: a probe of `vmap_minor`.

    python benchmarks/minor_vmap_probe.py [DEVICES] [STEPS] [B ...]   (default 2 1000 200 1000)

`jax.vmap` puts the batch on the leading (major) axis of every array, so the brace's
kernels loop over axes of 3, 6 and 18 for each patient and do not vectorise
(`batch_minor_probe.py` timed one kernel written by hand the other way). `jb.vmap_minor`
(jaxbrace/_minor_batch.py, its rules in the module docstring) computes what `jax.vmap`
computes but evaluates the single-patient jaxpr with the batch as the LAST axis of every
batched value: the whole closed-loop step, model code untouched.
The script checks the NPIC rollout's position errors against `jax.vmap` (agreement to
round-off) and times both, alternately, per patient-step (all DEVICES, `jb.shard_batch`).

What it measured, 2026-12-18 (AMD EPYC, 2 cores, a noisy host: read the per-pair ratios;
7 alternating pairs, 1000 steps, minimum us per patient-step):
  with concatenate and stack as XLA concatenates (the first version): brace_terms alone,
  100 patients, one device, 1.12x faster; the rollout 0.93-0.96x vmap's wall time at 200
  patients on 2 devices (100 per device: the benchmark's best chunk for both), 0.87x at
  500, 0.76x at 1000;
  with them written into a buffer (this version): 0.73x at 200 patients in two runs
  (5.71 and 5.73 against vmap's 8.20 and 8.08 us; pairs 0.65-0.84), 0.70x at 100, 0.71x
  at 400, 0.75x at 1000 (7.86 against 11.24 us). The best chunk stays ~100 per device:
  ~5.7 us per patient-step against vmap's best ~7.5-8, i.e. ~0.75x MuJoCo C's Euler step
  where the benchmark has 1.01x: a third of the way to issue 11's 0.5x. Position errors
  agree with vmap's to 7e-16 relative (not bit-identical: sums fuse in another order).
  In the library as `jb.vmap_minor` since; `jaxbrace bench` runs each batch with both,
  and the tuning BatchEvaluator and the patient control batches use it.
Tried on 2026-12-18 (evening; scratch A/B of two vmap_minor variants compiled in one process,
7 alternating pairs, 200 patients on 2 devices, 1000 steps; A is this version at
5.17-5.41 us per patient-step), none taken:
  concatenate along the leading axis as XLA's concatenate (the flat carry's 20 leaves):
  1.53x slower;
  joins left unwritten until read, and a reduction over another axis applied to each
  operand (the legs' (3, 6, 4, 3, 3, B) moments never materialised): 1.49x slower: XLA
  then fuses the cross products into every one of the sums' slices and recomputes them
  (75 ns per output element in the profile). Since 2026-12-20 in the library restricted to
  joins whose operands have no other consumer (`_minor_batch._deferred_joins`: the moments):
  0.84x at 1000 patients, 0.86x at 200; later that day also joins whose operands read
  elsewhere are `_layout_hints.reread` values, computed once (the point forces' [f, arm x f]);
  the freeze select pushed into the flat carry's 20 parts: 0.98-1.01x (no gain).
Also measured (same day, scratch): XLA's YNNPACK fusions off
(`--xla_cpu_experimental_ynn_fusion_type=`, an empty list) for the plain vmapped
rollout: 0.88-0.90x at 500-1000 patients per call, 1.03-1.11x at 200 (the best chunk);
the checkpointed gradient bit for bit the same, 0.95x its multiple of the forward run;
compile times within this host's noise.
"""

import sys
import time

import jax
import numpy as np

import jaxbrace as jb
from jaxbrace import vmap_minor


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    n_devices = int(argv[0]) if argv else 2
    n_steps = int(argv[1]) if len(argv) > 1 else 1000
    sizes = [int(a) for a in argv[2:]] or [200, 1000]
    jb.use_cpu_devices(n_devices)
    from jaxbrace.experiments.bench import _patients, benchmark_case

    base, params, scenario = benchmark_case()
    scenario = scenario._replace(n_steps=n_steps)

    def rollout(torso):
        return jb.simulate(params._replace(torso=torso), scenario)[1].position_mpe

    for size in sizes:
        torsos = _patients(base.torso, size)
        torsos = jb.shard_batch(torsos) if n_devices > 1 else torsos
        runs = {name: jax.jit(batching(rollout)).lower(torsos).compile()
                for name, batching in (("vmap", jax.vmap), ("vmap_minor", vmap_minor))}
        values = {name: np.asarray(run(torsos)) for name, run in runs.items()}
        rel = np.max(np.abs(values["vmap"] - values["vmap_minor"]) / np.abs(values["vmap"]))
        times = {name: [] for name in runs}
        for _ in range(7):
            for name, run in runs.items():
                t = time.perf_counter()
                np.asarray(run(torsos))
                times[name].append(time.perf_counter() - t)
        major, minor = np.array(times["vmap"]), np.array(times["vmap_minor"])
        ratio = minor / major
        print(f"{n_devices} devices, {size} patients x {n_steps} steps: vmap {major.min() / size / n_steps * 1e6:.2f}, "
              f"vmap_minor {minor.min() / size / n_steps * 1e6:.2f} us per patient-step (min); "
              f"per-pair ratio {np.median(ratio):.3f} [{ratio.min():.3f}-{ratio.max():.3f}]; "
              f"position errors agree to {rel:.1e} relative", flush=True)


if __name__ == "__main__":
    main()
