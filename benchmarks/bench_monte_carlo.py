"""Benchmark: N-patient Monte Carlo of the paper's scenario (NPIC, gain set 1).

    PYTHONPATH=. python benchmarks/bench_monte_carlo.py [--patients 1000] [--chunk 125]
        [--steps 4000] [--integrator semi_implicit_euler]

Compiles once (timed separately, warm-up), then times the whole batch with
block_until_ready semantics (results are fetched to numpy) and reports patient-steps/s.
Writes results/tuning/benchmark.json. Not a test: the timing depends on the machine.
"""

import argparse
import json
import os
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
    ap.add_argument("--chunk", type=int, default=125)
    ap.add_argument("--steps", type=int, default=None, help="default: configs/scenario.toml (4000)")
    ap.add_argument("--integrator", default="semi_implicit_euler")
    ap.add_argument("--out", default="results/tuning/benchmark.json")
    args = ap.parse_args()
    cfg = C.load()
    base = jb.load_params()
    _, sets, _ = jb.load_controller()
    sc = jb.load_scenario(controller="npic")
    sc = sc._replace(integrator=args.integrator, n_steps=args.steps or sc.n_steps)
    ctrl = P.with_gain_set(base.controller, sets["set1"])
    ev = O.BatchEvaluator(sc, cfg, chunk=args.chunk)
    torsos = monte_carlo.sample_torsos(base.torso, args.patients, cfg)
    params = monte_carlo.patient_params(base, torsos, ctrl)
    t = time.perf_counter()
    ev(jax.tree.map(lambda a: a[:1], params))  # compile + one chunk
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    loss, terms, m = ev(params)
    run_s = time.perf_counter() - t
    s = monte_carlo.summarise(loss, terms, m)
    out = dict(patients=args.patients, n_steps=sc.n_steps, dt=sc.dt, integrator=sc.integrator,
               chunk=args.chunk, compile_plus_first_chunk_s=round(compile_s, 2),
               monte_carlo_s=round(run_s, 2),
               patient_steps_per_s=round(args.patients * sc.n_steps / run_s, 1),
               under_2_min=bool(run_s < 120), cpu_count=os.cpu_count(),
               load_avg_1min=os.getloadavg()[0], status_counts=s["status_counts"],
               position_mpe_mean=s["metrics"]["position_mpe"].get("mean"),
               jax_backend=jax.default_backend())
    print(json.dumps(out, indent=1))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
