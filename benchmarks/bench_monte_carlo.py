"""Benchmark: N-patient Monte Carlo of the paper's scenario (NPIC, gain set 1).

    python benchmarks/bench_monte_carlo.py [--patients 1000] [--chunk 200] [--devices N]
        [--steps 4000] [--integrator semi_implicit_euler] [--one-device-reference 0]

Splits the host into N XLA CPU devices (default: one per core; jb.use_cpu_devices) and
each chunk of patients across them. Compiles once (timed separately, warm-up), then
times the whole batch (results fetched to numpy, so the work is done) and reports
patient-steps/s. With --one-device-reference P it also runs P patients in a child
process on a single device, the same code without the split, for the speed-up.
Writes results/tuning/benchmark.json. Not a test: the timing depends on the machine.
"""

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import jax

import jaxbrace as jb
from tuning import config as C
from tuning import monte_carlo
from tuning import objective as O
from tuning import params as P


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--patients", type=int, default=1000)
    ap.add_argument("--chunk", type=int, default=None,
                    help="patients per call (default: tuning/config.toml's monte_carlo.device_batch x devices)")
    ap.add_argument("--devices", type=int, default=None, help="XLA CPU devices (default: cores)")
    ap.add_argument("--one-device-reference", type=int, default=0, metavar="P",
                    help="also time P patients on one device, in a child process, with the same patients "
                         "per device per call (P rounded up to a multiple of it: no padded rows)")
    ap.add_argument("--steps", type=int, default=None, help="default: configs/scenario.toml (4000)")
    ap.add_argument("--integrator", default="semi_implicit_euler")
    ap.add_argument("--out", default="results/tuning/benchmark.json")
    args = ap.parse_args()
    n_devices = jb.use_cpu_devices(args.devices)
    cfg = C.load()
    base = jb.load_params()
    sets = jb.load_controller().gain_sets
    sc = jb.load_scenario(controller="npic")
    sc = sc._replace(integrator=args.integrator, n_steps=args.steps or sc.n_steps)
    ctrl = P.with_gain_set(base.controller, sets["set1"])
    ev = O.BatchEvaluator(sc, cfg, chunk=args.chunk or monte_carlo.call_size(cfg))
    torsos = monte_carlo.sample_torsos(base.torso, args.patients, cfg)
    params = monte_carlo.patient_params(base, torsos, ctrl)
    t = time.perf_counter()
    ev(jax.tree.map(lambda a: a[:1], params))  # compile + one chunk
    compile_s = time.perf_counter() - t
    print(f"compiled in {compile_s:.1f} s on {n_devices} device(s); running {args.patients} "
          f"patients x {sc.n_steps} steps in chunks of {ev.chunk} ...", file=sys.stderr, flush=True)
    t = time.perf_counter()
    loss, terms, m = ev(params, progress=True)
    run_s = time.perf_counter() - t
    s = monte_carlo.summarise(loss, terms, m)
    out = dict(patients=args.patients, n_steps=sc.n_steps, dt=sc.dt, integrator=sc.integrator,
               chunk=ev.chunk, xla_devices=n_devices, compile_plus_first_chunk_s=round(compile_s, 2),
               monte_carlo_s=round(run_s, 2),
               # a cold start: compile + one warm-up chunk + the timed batch (an upper bound)
               total_with_compile_s=round(compile_s + run_s, 2),
               patient_steps_per_s=round(args.patients * sc.n_steps / run_s, 1),
               under_2_min=bool(run_s < 120), cpu_count=os.cpu_count(),
               load_avg_1min=os.getloadavg()[0], status_counts=s["status_counts"],
               position_mpe_mean=s["metrics"]["position_mpe"].get("mean"),
               jax_backend=jax.default_backend(), jax_version=jax.__version__)
    if args.one_device_reference:
        ref = Path(args.out).with_name("benchmark_one_device.json")
        per_device = ev.chunk // n_devices  # what each device computes per call here
        ref_patients = -(-args.one_device_reference // per_device) * per_device
        cmd = [sys.executable, __file__, "--devices", "1", "--patients", str(ref_patients),
               "--chunk", str(per_device), "--steps", str(sc.n_steps),
               "--integrator", sc.integrator, "--out", str(ref)]
        subprocess.run(cmd, check=True)
        one = json.loads(ref.read_text())
        ref.unlink()
        out["one_device_reference"] = {k: one[k] for k in ("patients", "monte_carlo_s", "patient_steps_per_s")}
        out["speedup_vs_one_device"] = round(out["patient_steps_per_s"] / one["patient_steps_per_s"], 2)
    print(json.dumps(out, indent=1))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
