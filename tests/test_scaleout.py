"""Scale-out of the streamed Monte Carlo (`jaxbrace mc`) and of the robust objective, in
subprocesses: several XLA host devices, two processes on loopback with jax.distributed,
and a run killed with SIGKILL and resumed. Each subprocess compiles the rollout once
(~10-20 s on 2 cores), hence `slow`."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]
N, CHUNK, STEPS = 10, 3, 1000  # 4 chunks, the last of 1 row; 3 rows do not divide over 2 or 4 devices
DEVICE_BATCH = "8"  # rows per device per call, not the config's 100: these chunks are tiny


def _env(devices: int) -> dict:
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _mc_cmd(out, *flags, n=N, chunk=CHUNK, devices=1):
    return [sys.executable, "-m", "jaxbrace", "mc", "--out", str(out), "--patients", str(n), "--chunk",
            str(chunk), "--steps", str(STEPS), "--devices", str(devices), "--device-batch", DEVICE_BATCH, *flags]


def _mc(out, *flags, devices=1, **kw):
    r = subprocess.run(_mc_cmd(out, *flags, devices=devices, **kw), cwd=ROOT, env=_env(devices),
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return r


def _table(out) -> dict:
    sys.path.insert(0, str(ROOT))
    from jaxbrace.experiments.streaming import ChunkStore

    folder = Path(out) / "mc" / "npic_set_1"
    m = json.loads((folder / "manifest.json").read_text())
    return ChunkStore(folder, m["fingerprint"], m["n"], m["chunk"]).table()


def _assert_same_rows(a: dict, b: dict, rows=None):
    assert set(a) == set(b)
    for c in a:
        x, y = a[c], b[c]
        if rows is not None:
            x, y = x[rows], y[rows]
        np.testing.assert_array_equal(x, y, err_msg=c)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """One process, one device: the run every other layout must reproduce row for row."""
    out = tmp_path_factory.mktemp("ref")
    _mc(out)
    return _table(out)


def test_four_host_devices_give_the_same_patients_as_one(reference, tmp_path):
    _mc(tmp_path, devices=4)  # 3-row chunks padded to 4 (one row per device)
    got = _table(tmp_path)
    assert len(got["row"]) == N and np.array_equal(got["row"], np.arange(N))
    _assert_same_rows(got, reference)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_on_loopback_equal_one_process(reference, tmp_path):
    port = _free_port()
    procs = [subprocess.Popen(_mc_cmd(tmp_path, "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                                      "--process-id", str(i), devices=1),
                              cwd=ROOT, env=_env(1), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for i in range(2)]
    outs = [p.communicate(timeout=600)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], "\n".join(o[-2000:] for o in outs)
    assert "2 device(s) in 2 process(es)" in outs[0]
    events = [json.loads(s) for s in (tmp_path / "mc" / "npic_set_1" / "events.jsonl").read_text().splitlines()]
    assert {e["writer"] for e in events} == {"p0"}  # written once, by process 0
    _assert_same_rows(_table(tmp_path), reference)


def _port_is_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def _slurm_step_env(task: int, ntasks: int) -> dict:
    """The variables `srun` sets for task `task` of a one-node step (what jax.distributed's
    SLURM cluster detection reads); the job id is chosen so that its coordinator port
    (job id mod 4096 + 61440) is free on loopback."""
    port = next(p for p in range(61440 + os.getpid() % 4000, 65536) if _port_is_free(p))
    env = _env(1)
    env.update(SLURM_JOB_ID=str(port - 61440 + 4096 * 7), SLURM_STEP_ID="0", SLURM_NTASKS=str(ntasks),
               SLURM_PROCID=str(task), SLURM_LOCALID=str(task), SLURM_STEP_NODELIST="localhost",
               SLURM_STEP_NUM_NODES="1", SLURM_NODELIST="localhost")
    return env


def test_srun_step_is_detected_without_flags_and_equals_one_process(reference, tmp_path):
    """`srun -n 2 jaxbrace mc ...` emulated: no --coordinator flags, only SLURM's variables."""
    envs = [_slurm_step_env(0, 2)]
    envs.append(dict(envs[0], SLURM_PROCID="1", SLURM_LOCALID="1"))
    procs = [subprocess.Popen(_mc_cmd(tmp_path), cwd=ROOT, env=e, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True) for e in envs]
    outs = [p.communicate(timeout=600)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], "\n".join(o[-2000:] for o in outs)
    assert "2 device(s) in 2 process(es)" in outs[0]
    _assert_same_rows(_table(tmp_path), reference)


def test_slurm_job_array_tasks_share_the_chunks_and_the_last_writes_the_summary(reference, tmp_path):
    """`#SBATCH --array=3-4` emulated: two independent workers (task ids 3 and 4, so the
    array's minimum is subtracted) compute alternate chunks into one folder; the second,
    finding every chunk finished, writes the summary; the rows equal one uninterrupted run."""
    folder = tmp_path / "mc" / "npic_set_1"
    for task in (3, 4):
        env = dict(_env(1), SLURM_ARRAY_TASK_COUNT="2", SLURM_ARRAY_TASK_ID=str(task),
                   SLURM_ARRAY_TASK_MIN="3", SLURM_ARRAY_JOB_ID="99")
        r = subprocess.run(_mc_cmd(tmp_path, "--resume"), cwd=ROOT, env=env, capture_output=True,
                           text=True, timeout=600)
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
        if task == 3:
            assert not (folder / "summary.json").exists()  # chunks 1 and 3 are the other task's
    events = [json.loads(s) for s in (folder / "events.jsonl").read_text().splitlines()]
    written = sorted(e["chunk"] for e in events if e["event"] == "written")
    assert written == [0, 1, 2, 3]  # each chunk once
    _assert_same_rows(_table(tmp_path), reference)
    assert json.loads((folder / "summary.json").read_text())["statistics"]["n"] == N


def test_sigkill_mid_run_then_resume_loses_and_repeats_no_chunk(tmp_path):
    n, chunk = 40, 2  # 20 chunks
    killed, whole = tmp_path / "killed", tmp_path / "whole"
    events = killed / "mc" / "npic_set_1" / "events.jsonl"
    p = subprocess.Popen(_mc_cmd(killed, n=n, chunk=chunk), cwd=ROOT, env=_env(1),
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 300
        while time.time() < deadline and p.poll() is None:
            if events.exists() and events.read_text().count('"written"') >= 4:
                break
            time.sleep(0.02)
        p.send_signal(signal.SIGKILL)
    finally:
        p.wait()
    assert p.returncode == -signal.SIGKILL
    before = [json.loads(s) for s in events.read_text().splitlines()]
    n_before = sum(e["event"] == "written" for e in before)
    assert 4 <= n_before < n // chunk, "the run was not killed mid-way"
    _mc(killed, "--resume", n=n, chunk=chunk)
    log = [json.loads(s) for s in events.read_text().splitlines()]
    written = [e["chunk"] for e in log if e["event"] == "written"]
    assert sorted(written) == list(range(n // chunk))  # every chunk written exactly once
    started_after = [e["chunk"] for e in log[len(before):] if e["event"] == "started"]
    done_before = {e["chunk"] for e in before if e["event"] == "written"}
    assert not done_before & set(started_after)  # no finished chunk computed again
    _mc(whole, n=n, chunk=chunk)
    _assert_same_rows(_table(killed), _table(whole))
    summary = json.loads((killed / "mc" / "npic_set_1" / "summary.json").read_text())
    assert summary["statistics"]["n"] == n


ROBUST = r"""
import sys, json
import numpy as np
import jaxbrace as jb
devices, nproc, pid, port = map(int, sys.argv[1:5])
jb.init_distributed(*((f"127.0.0.1:{port}", nproc, pid) if nproc > 1 else ()), cpu_devices=devices)
import jax
from tuning import config as C, jobs as J, monte_carlo, objective as O
cfg = C.load(jb.config_paths(None)["tuning"])
ctx = J.Context(cfg, sys.argv[5], {}, None)
sc = ctx.scenario("npic")._replace(n_steps=300)
torsos = monte_carlo.sample_torsos(ctx.base.torso, 8, cfg)
f = O.make_objective(ctx.base, sc, ctx.spec, cfg, torsos=torsos)
vg = O.value_and_grad(f, "rev")
u = np.asarray(O.P.to_unit(ctx.spec, O.P.get(ctx.spec, ctx.base.controller)))
out = {}
for risk in ("mean", "cvar"):
    (loss, aux), g = vg(u, O.risk_weights(8, risk, 0.9))
    out[risk] = dict(loss=float(loss), grad=np.asarray(g).tolist(),
                     per=np.asarray(aux["loss_per_patient"]).tolist())
out["sharding"] = str(jb.shard_batch(torsos).stiffness.sharding)
print("RESULT", json.dumps(out))
"""


def _robust(tmp_path, devices, processes=1):
    port = _free_port()
    procs = [subprocess.Popen([sys.executable, "-c", ROBUST, str(devices), str(processes), str(i), str(port),
                               str(tmp_path)], cwd=ROOT, env=_env(devices), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(processes)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0] * processes, "\n".join(e[-3000:] for _, e in outs)
    return [json.loads(o.split("RESULT", 1)[1]) for o, _ in outs]


@pytest.fixture(scope="module")
def robust_one_device(tmp_path_factory):
    return _robust(tmp_path_factory.mktemp("robust"), 1)[0]


def _assert_same_objective(a, b):
    for risk in ("mean", "cvar"):
        np.testing.assert_allclose(b[risk]["loss"], a[risk]["loss"], rtol=0, atol=1e-10)
        np.testing.assert_allclose(b[risk]["grad"], a[risk]["grad"], rtol=0, atol=1e-10)
        np.testing.assert_allclose(b[risk]["per"], a[risk]["per"], rtol=0, atol=1e-10)


def test_robust_objective_over_four_devices_equals_one_device(robust_one_device, tmp_path):
    four = _robust(tmp_path, 4)[0]
    assert "NamedSharding" in four["sharding"] and "batch" in four["sharding"]
    _assert_same_objective(robust_one_device, four)


def test_robust_objective_over_two_processes_equals_one_device(robust_one_device, tmp_path):
    for res in _robust(tmp_path, 1, processes=2):  # every process gets the whole loss and gradient
        _assert_same_objective(robust_one_device, res)


def test_a_sobol_sweep_streams_into_chunks_with_its_slice_figure(tmp_path):
    cmd = [sys.executable, "-m", "jaxbrace", "sweep", "--out", str(tmp_path), "--name", "s", "--devices", "2",
           "--steps", "300", "--chunk", "4", "--device-batch", DEVICE_BATCH, "--design", "sobol", "--points", "6",
           "--param", "torso.stiffness[:,0]=1000:6000", "--param", "controller.k1=-0.5:0.5",
           "--slice", "torso.stiffness[:,0],controller.k1"]
    r = subprocess.run(cmd, cwd=ROOT, env=_env(2), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    folder = tmp_path / "sweep" / "s"
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["n"] == 6 and summary["n_chunks"] == 2
    assert (folder / summary["figures"][0]).stat().st_size > 1000
    sys.path.insert(0, str(ROOT))
    from jaxbrace.experiments.streaming import ChunkStore

    t = ChunkStore(folder, summary["fingerprint"], 6, 4).table()
    assert np.all((t["design.torso.stiffness[:,0]"] >= 1000) & (t["design.torso.stiffness[:,0]"] <= 6000))
    assert t["metrics.position_mpe"].shape == (6, 3)
