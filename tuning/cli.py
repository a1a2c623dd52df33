"""`jaxbrace tune JOB` (also `python -m tuning JOB`, `jaxbrace-tune JOB`): parse, run the
jobs of `tuning/jobs.py`, save what they return under OUT/tuning/.

`all` runs every job in order and writes REPORT.md. summary.json collects each job's
entries and is rewritten (atomically) after every job.
"""

import json
import sys
import time
from pathlib import Path

import numpy as np

import jaxbrace as jb
from jaxbrace.experiments.files import write_bytes_atomic, write_csv, write_json

from . import config as C
from . import jobs as J

JOBS = J.JOBS


def _read_summary(path: Path) -> dict:
    if not path.exists():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:  # set aside, never block later jobs
        aside = path.with_name(path.name + ".corrupt")
        path.replace(aside)
        print(f"[tuning] {path}: unreadable ({err.msg} at line {err.lineno}); moved to {aside.name}, "
              "starting a fresh summary", file=sys.stderr)
        return {}


def _save_arrays(path: Path, arrays: dict):
    import io

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    write_bytes_atomic(path, buf.getvalue())


def save(ctx: J.Context, output: J.JobOutput, summary_path: Path):
    """Write a job's tables, arrays and summary entries, then draw its figures."""
    for name, rows in output.tables.items():
        write_csv(ctx.out / name, rows, float_format=None)
    for name, arrays in output.arrays.items():
        _save_arrays(ctx.out / name, arrays)
    ctx.summary.update(output.summary)
    ctx.summary["config"] = ctx.cfg
    write_json(summary_path, ctx.summary)
    for draw, args in output.figures:
        draw(ctx.out, *args)


def run_jobs(job, out_root="results", config_dir=None, quick=False, seed=None, resume=False,
             patients=None) -> int:
    """Run one job (or `all`); returns the exit code."""
    paths = jb.config_paths(config_dir)
    cfg = C.load(paths["tuning"])
    if quick:
        cfg = C.with_overrides(cfg, **J.QUICK)
    if seed is not None:
        cfg = C.with_overrides(cfg, patients=dict(seed=int(seed)))
    out = Path(out_root) / "tuning"
    out.mkdir(parents=True, exist_ok=True)
    summary_path = out / "summary.json"
    ctx = J.Context(cfg, out, _read_summary(summary_path), config_dir)
    import faulthandler
    import signal
    if hasattr(signal, "SIGUSR1"):  # `kill -USR1 <pid>` prints every thread's stack (hangs)
        try:
            faulthandler.register(signal.SIGUSR1, all_threads=True)
        except (ValueError, OSError):  # stderr without a file descriptor (embedded, captured)
            pass
    jobs = JOBS if job == "all" else (job,)
    import jax

    J.log(f"{len(jax.devices())} XLA CPU device(s)")
    t_all = time.perf_counter()
    for name in jobs:
        t = time.perf_counter()
        J.log(f"job {name} ...")
        if name == "tune":
            output = J.job_tune(ctx, resume=resume)
        elif name == "mc":
            output = J.job_mc(ctx, patients)
        else:
            output = getattr(J, f"job_{name}")(ctx)
        ctx.summary.setdefault("runtimes_s", {})[name] = round(time.perf_counter() - t, 1)
        save(ctx, output, summary_path)
        J.log(f"job {name} done in {time.perf_counter() - t:.1f} s")
    if job == "all":
        ctx.summary["runtimes_s"]["all"] = round(time.perf_counter() - t_all, 1)
        save(ctx, J.job_report(ctx), summary_path)
    return 0


def main(argv=None) -> int:
    """`python -m tuning JOB [options]`: the same as `jaxbrace tune JOB [options]`."""
    from jaxbrace.experiments.cli import main as jaxbrace_main

    return jaxbrace_main(["tune", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
