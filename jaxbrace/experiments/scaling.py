"""`jaxbrace scaling`: strong and weak scaling of the streamed Monte Carlo (`jaxbrace mc`)
over XLA host devices (1, 2, 4 in one process) and processes (1 vs 2 on loopback, with
jax.distributed), and one big streamed job (default 100,000 patients x 1,000 steps, a 1 s
move), each in its own subprocess. Writes OUT/bench/scaling.json and scaling.png.

Throughput is steady state: patient-steps of the chunks after the first (which carries the
compile) over the time between the first and the last chunk written (events.jsonl).
Peak memory is each subprocess's own maximum resident set (os.wait4's rusage; the largest
process of a multi-process run). The machine's load (os.getloadavg) before and after each
run is recorded: on a shared machine the numbers move with it.
"""

import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jaxbrace as jb

from .files import write_json

STEPS, MOVE_S = 1000, 1.0
# rows per device per call: the value the committed scaling.json was measured with (the
# streamed jobs' default before it became tuning.toml's monte_carlo.device_batch, 100);
# small, so that the scaling runs' small chunks are not mostly padding
DEVICE_BATCH = 8
FULL = dict(strong_patients=96, weak_per_device=32, chunk_per_device=8, big_patients=100_000, big_chunk=200)
QUICK = dict(strong_patients=24, weak_per_device=8, chunk_per_device=4, big_patients=400, big_chunk=40)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(proc) -> tuple[int, float]:
    """(return code, peak RSS in MiB) of a child."""
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return proc.returncode, usage.ru_maxrss / 1024.0


def measure(out: Path, patients: int, chunk: int, devices: int = 1, processes: int = 1,
            steps: int = STEPS, device_batch: int = DEVICE_BATCH, log=print) -> dict:
    """One `jaxbrace mc` run (fresh folder): wall time, steady throughput, peak memory, load."""
    env = dict(os.environ, PYTHONPATH=str(Path(jb.__file__).resolve().parents[1]) + os.pathsep
               + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, "-m", "jaxbrace", "mc", "--out", str(out), "--patients", str(patients),
           "--chunk", str(chunk), "--steps", str(steps), "--move-s", str(MOVE_S), "--devices", str(devices),
           "--device-batch", str(device_batch)]
    port = _free_port()
    dist = lambda i: ([] if processes == 1 else
                      ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(processes), "--process-id", str(i)])
    load0 = os.getloadavg()
    t = time.perf_counter()
    procs = [subprocess.Popen(cmd + dist(i), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
             for i in range(processes)]
    waited = [_wait(p) for p in procs]
    wall = time.perf_counter() - t
    if any(rc for rc, _ in waited):
        raise RuntimeError(f"{' '.join(cmd)}: exit {[rc for rc, _ in waited]}: "
                           f"{procs[0].stderr.read().decode()[-1500:]}")
    folder = Path(out) / "mc" / "npic_set_1"
    ev = [json.loads(s) for s in (folder / "events.jsonl").read_text().splitlines()]
    written = [e for e in ev if e["event"] == "written"]
    rows_after_first = sum(e["rows"] for e in written[1:])
    span = written[-1]["time"] - written[0]["time"] if len(written) > 1 else float("nan")
    res = dict(patients=patients, steps=steps, chunk=chunk, devices_per_process=devices, processes=processes,
               devices=devices * processes, wall_s_incl_startup_and_compile=round(wall, 2),
               first_chunk_s_incl_compile=written[0]["seconds"],
               steady_s=round(span, 3), patient_steps_per_s=round(rows_after_first * steps / span, 1),
               peak_rss_mib=round(max(m for _, m in waited), 1), loadavg_before=[round(x, 2) for x in load0],
               loadavg_after=[round(x, 2) for x in os.getloadavg()])
    log(f"  {processes} process(es) x {devices} device(s), {patients} patients: "
        f"{res['patient_steps_per_s']:.0f} patient-steps/s, {wall:.1f} s wall, {res['peak_rss_mib']:.0f} MiB, "
        f"load {load0[0]:.1f}")
    return res


def run_scaling(out_root, quick: bool = False, big_patients: int | None = None, log=print) -> dict:
    sz = dict(QUICK if quick else FULL)
    if big_patients:
        sz["big_patients"] = int(big_patients)
    out = Path(out_root) / "bench"
    runs = dict(strong=[], weak=[], processes=[])
    with tempfile.TemporaryDirectory(prefix="jaxbrace-scaling-") as tmp:
        tmp = Path(tmp)
        log(f"strong scaling: {sz['strong_patients']} patients x {STEPS} steps")
        for d in (1, 2, 4):
            runs["strong"].append(measure(tmp / f"s{d}", sz["strong_patients"], sz["chunk_per_device"] * 4,
                                          devices=d, log=log))
        log(f"weak scaling: {sz['weak_per_device']} patients per device")
        for d in (1, 2, 4):
            runs["weak"].append(measure(tmp / f"w{d}", sz["weak_per_device"] * d, sz["chunk_per_device"] * d,
                                        devices=d, log=log))
        log("1 vs 2 processes (1 device each, jax.distributed on loopback), the strong-scaling job")
        for p in (1, 2):
            runs["processes"].append(measure(tmp / f"p{p}", sz["strong_patients"], sz["chunk_per_device"] * 4,
                                             devices=1, processes=p, log=log))
        log(f"one streamed job: {sz['big_patients']} patients x {STEPS} steps on {os.cpu_count()} device(s)")
        big = measure(tmp / "big", sz["big_patients"], sz["big_chunk"], devices=os.cpu_count() or 1, log=log)
    big["patients_per_s"] = round(big["patient_steps_per_s"] / STEPS, 2)
    summary = dict(
        what="`jaxbrace mc` (NPIC set 1, semi-implicit Euler, dt 1 ms, a 1 s move) in fresh subprocesses",
        command="jaxbrace scaling" + (" --quick" if quick else "")
        + (f" --patients {big_patients}" if big_patients else ""),
        machine=dict(cpu_count=os.cpu_count(), platform=sys.platform,
                     note="shared machine: see loadavg_before/after of each run"),
        sizes=sz, steps=STEPS, move_s=MOVE_S, **runs, big_job=big,
        full_size_command="jaxbrace scaling (100,000 patients x 1,000 steps as the big job)",
        measured_at=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))
    write_json(out / "scaling.json", summary)
    plot(out / "scaling.png", summary)
    return summary


def plot(path: Path, s: dict):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(7.5, 3.0))
    for key, label in (("strong", "strong (fixed batch)"), ("weak", "weak (fixed per device)")):
        d = [r["devices"] for r in s[key]]
        a.plot(d, [r["patient_steps_per_s"] / 1e3 for r in s[key]], "o-", label=label)
    p = s["processes"]
    a.plot([r["processes"] for r in p], [r["patient_steps_per_s"] / 1e3 for r in p], "s--",
           label="1 vs 2 processes x 1 device")
    a.set_xlabel("devices (or processes)")
    a.set_ylabel("k patient-steps / s")
    a.set_xticks([1, 2, 4])
    a.legend(fontsize=6)
    a.set_title(f"{s['machine']['cpu_count']} cores, shared", fontsize=8)
    w = s["weak"]
    b.plot([r["devices"] for r in w], [r["wall_s_incl_startup_and_compile"] for r in w], "o-", label="wall incl. compile")
    b.plot([r["devices"] for r in w], [r["steady_s"] for r in w], "o-", label="steady")
    b.set_xlabel("devices (weak scaling)")
    b.set_ylabel("s")
    b.set_xticks([1, 2, 4])
    b.legend(fontsize=6)
    big = s["big_job"]
    b.set_title(f"big job {big['patients']} patients: {big['patient_steps_per_s'] / 1e3:.0f} k p-steps/s, "
                f"{big['peak_rss_mib']:.0f} MiB", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
