"""Lossless, reproducible `tune`: a run killed with SIGKILL mid-way and resumed ends with
the result of an uninterrupted run, and a rerun of a finished job with the same config and
seed reproduces its output files bit for bit (recorded run times excluded). Subprocesses
of `python -m jaxbrace tune tune` on a tiny config (300 steps, 6 iterations, 8 CMA-ES
rollouts): slow (three compiles of the gradient)."""

import csv
import io
import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.slow

TIME_KEYS = {"time_s", "seconds", "compile_s", "seconds_to_1pct", "runtimes_s", "seconds_incl_compile",
             "best_loss_at_gradient_wall_time", "machine"}


def tiny_config(folder: Path) -> Path:
    text = (ROOT / "tuning" / "config.toml").read_text()
    for a, b in [("n_steps = 3000", "n_steps = 300"), ("max_iters = 30", "max_iters = 6"),
                 ("patience = 8 ", "patience = 50 "), ("max_rollouts = 200", "max_rollouts = 8"),
                 ("popsize = 10", "popsize = 4")]:
        assert a in text, a
        text = text.replace(a, b, 1)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "tuning.toml").write_text(text)
    return folder


def _cmd(out, cfg, *extra):
    return [sys.executable, "-m", "jaxbrace", "tune", "tune", "--out", str(out), "--config", str(cfg),
            "--devices", "1", *extra]


def _env():
    return dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")


def _run(out, cfg, *extra):
    r = subprocess.run(_cmd(out, cfg, *extra), cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    return r


def _strip(obj):
    """summary.json without the recorded run times."""
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k not in TIME_KEYS}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def _csv_rows(path):
    rows = list(csv.DictReader(io.StringIO(path.read_text())))
    return [{k: v for k, v in r.items() if k not in TIME_KEYS} for r in rows]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("tune")
    cfg = tiny_config(base / "cfg")
    _run(base / "a", cfg)  # uninterrupted
    _run(base / "c", cfg)  # the same again: must match bit for bit
    # killed with SIGKILL once the checkpoint holds 2 iterations, then resumed
    ck = base / "b" / "tuning" / "checkpoints" / "tune_nominal.pkl"
    proc = subprocess.Popen(_cmd(base / "b", cfg), cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    killed_at = None
    deadline = time.time() + 900
    while time.time() < deadline and proc.poll() is None:
        try:
            it = pickle.loads(ck.read_bytes())["state"].iteration
        except (OSError, EOFError, pickle.UnpicklingError, KeyError):
            it = 0
        if it >= 2:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            killed_at = it
            break
        time.sleep(0.05)
    assert killed_at is not None and proc.returncode == -signal.SIGKILL, "the run ended before it was killed"
    _run(base / "b", cfg, "--resume")
    return base, killed_at


def test_killed_and_resumed_tune_matches_uninterrupted(runs):
    base, killed_at = runs
    a = json.loads((base / "a" / "tuning" / "summary.json").read_text())["tune"]
    b = json.loads((base / "b" / "tuning" / "summary.json").read_text())["tune"]
    assert 2 <= killed_at < 6
    assert b["gradient"]["gains"] == a["gradient"]["gains"]
    assert b["gradient"]["loss"] == a["gradient"]["loss"]
    assert _strip(b) == _strip(a)
    assert _csv_rows(base / "b" / "tuning" / "tune_gradient.csv") == _csv_rows(base / "a" / "tuning" / "tune_gradient.csv")


def test_rerun_of_a_finished_job_is_bit_for_bit(runs):
    base, _ = runs
    a, c = base / "a" / "tuning", base / "c" / "tuning"
    assert _strip(json.loads((a / "summary.json").read_text())) == _strip(json.loads((c / "summary.json").read_text()))
    for name in ("tune_gradient.csv", "tune_cma.csv"):
        assert _csv_rows(a / name) == _csv_rows(c / name), name
    # the checkpoint's state is the same too (its wall time aside)
    sa = pickle.loads((a / "checkpoints" / "tune_nominal.pkl").read_bytes())
    sc = pickle.loads((c / "checkpoints" / "tune_nominal.pkl").read_bytes())
    assert sa["fingerprint"] == sc["fingerprint"]
    assert sa["state"].best_u.tobytes() == sc["state"].best_u.tobytes()
    assert sa["state"].best_loss == sc["state"].best_loss


def test_resume_under_another_config_is_refused(runs, tmp_path):
    base, _ = runs
    cfg = tiny_config(tmp_path / "cfg2")
    text = (cfg / "tuning.toml").read_text().replace("learning_rate = 0.05", "learning_rate = 0.04", 1)
    (cfg / "tuning.toml").write_text(text)
    r = subprocess.run(_cmd(base / "b", cfg, "--resume"), cwd=ROOT, env=_env(), capture_output=True,
                       text=True, timeout=900)
    assert r.returncode == 2
    assert "another config" in r.stderr and "Traceback" not in r.stderr
