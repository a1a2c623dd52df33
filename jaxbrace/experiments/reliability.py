"""`jaxbrace reliability`: probes of the input boundary, the status, the safety monitor,
injected faults, the tuning layer and kill-and-resume; writes OUT/reliability.md and
OUT/reliability/probes.json.

Every probe ends in one outcome:

    clean error           a ConfigError / JobError / usage error / ValueError of a check, one line
    flagged by status     it ran, and a status, status flag or ConfigWarning says what is wrong
    behaved               it ran and gave the right answer (or, for a mutation, finite numbers)
    silent-wrong          it ran and gave a wrong, NaN or infinite answer that nothing flags
    incidental traceback  any other exception
    hang                  it ran past PROBE_TIMEOUT_S

Classes: the issue's examples one by one (configs, CLI, public API, status, tuner,
files), hypothesis mutations of every config file and of command lines, the fault
table (each fault with the monitor on and off) and a SIGKILL-and-resume of `tune`.
"""

import contextlib
import io
import json
import math
import os
import pickle
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import tomllib
import warnings
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import jaxbrace as jb

from .files import JobError, write_json, write_text_atomic

OUTCOMES = ("clean error", "flagged by status", "behaved", "silent-wrong", "incidental traceback", "hang")
PROBE_TIMEOUT_S = 120
SIM_STEPS = 300  # horizon of the runs of loaded configs
NAMES = ("brace", "torso", "controller", "scenario", "sensors", "safety", "tuning")


class Probe(NamedTuple):
    cls: str
    name: str
    outcome: str
    detail: str


class _Hang(Exception):
    pass


def _alarm(signum, frame):
    raise _Hang()


def _one_line(err) -> bool:
    return "\n" not in str(err).strip() and len(str(err)) > 0


def _default_text(name: str) -> str:
    if name == "tuning":
        import tuning.config as C

        return Path(C.CONFIG_PATH).read_text()
    return (jb.CONFIG_DIR / f"{name}.toml").read_text()


class Prober:
    def __init__(self, work: Path):
        self.work = work
        self.probes: list[Probe] = []
        self._sim_cache = {}
        self._n = 0

    def record(self, cls, name, outcome, detail=""):
        assert outcome in OUTCOMES, outcome
        self.probes.append(Probe(cls, name, outcome, " ".join(str(detail).split())[:300]))

    def run(self, cls, name, fn):
        """fn() -> (outcome, detail); exceptions are classified here."""
        old = signal.signal(signal.SIGALRM, _alarm)
        signal.alarm(PROBE_TIMEOUT_S)
        try:
            outcome, detail = fn()
        except _Hang:
            outcome, detail = "hang", f"over {PROBE_TIMEOUT_S} s"
        except (jb.ConfigError, JobError) as err:
            outcome = "clean error" if _one_line(err) else "incidental traceback"
            detail = f"{type(err).__name__}: {err}"
        except SystemExit as ex:
            outcome = "clean error" if ex.code == 2 else "incidental traceback"
            detail = f"exit {ex.code}"
        except ValueError as err:  # our own checks (shapes, names) raise ValueError with the field
            mine = _one_line(err) and not type(err).__module__.startswith("jax")
            outcome, detail = ("clean error" if mine else "incidental traceback"), f"{type(err).__name__}: {err}"
        except Exception as err:  # noqa: BLE001 (that is the point: anything else is a finding)
            outcome, detail = "incidental traceback", f"{type(err).__name__}: {err}"
        finally:
            signal.alarm(0)
            signal.signal(signal.SIGALRM, old)
        self.record(cls, name, outcome, detail)
        return outcome

    # --- a folder of configs with some files replaced -------------------------------------
    def folder(self, files: dict) -> Path:
        self._n += 1
        d = self.work / f"cfg{self._n}"
        d.mkdir()
        for name, text in files.items():
            (d / (name if name.endswith(".toml") else f"{name}.toml")).write_text(text)
        return d

    def simulate(self, params, scenario):
        """Metrics of a short run (SIM_STEPS), compiled once per structure."""
        sc = scenario._replace(n_steps=min(scenario.n_steps, SIM_STEPS))
        key = (sc, params.safety is None, params.faults is None)
        if key not in self._sim_cache:
            self._sim_cache[key] = jax.jit(lambda p: jb.simulate(p, sc)[1])
        return jax.device_get(self._sim_cache[key](params))

    def load_and_run(self, folder: Path, *, wrong_if_silent=False):
        """Load a config folder (every file, tuning.toml too) and run it briefly; classify."""
        import tuning.config as C

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", jb.ConfigWarning)
            setup = jb.load_setup(folder)
            C.load(jb.config_paths(folder)["tuning"])
        warned = [str(w.message) for w in caught if issubclass(w.category, jb.ConfigWarning)]
        leaves = [np.asarray(x, float) for x in jax.tree.leaves(setup.params)]
        if not all(np.all(np.isfinite(x) | np.isinf(x) & (x > 0)) for x in leaves):  # +inf = "off"
            return "silent-wrong", "loaded a NaN or -inf parameter"
        m = self.simulate(setup.params, setup.scenario)
        flags = int(m.status_flags)
        finite = all(np.all(np.isfinite(np.asarray(v, float))) for v in m[:-2])
        if int(m.status) != jb.STATUS_OK or flags & ~jb.FLAG_ESTIMATOR_PINNED:
            return "flagged by status", f"status {jb.STATUS_NAMES[int(m.status)]}, flags {jb.flag_names(flags)}" + (
                f"; warning: {warned[0]}" if warned else "")
        if not finite:
            return "silent-wrong", "non-finite metric with status ok and no flag"
        if warned:
            return "flagged by status", f"ConfigWarning: {warned[0]}"
        if wrong_if_silent:
            return "silent-wrong", "loaded and ran with status ok, no warning"
        return "behaved", f"loaded, {SIM_STEPS}-step run ok, position MPE {np.round(np.asarray(m.position_mpe), 2).tolist()}"


# --- 1. the examples ----------------------------------------------------------------
def _replace(name, a, b):
    text = _default_text(name)
    assert a in text, (name, a)
    return text.replace(a, b, 1)


def config_cases():
    """(class, name, {file: text}, wrong_if_silent): each a config the issue names or its kin."""
    brace, torso, scen = _default_text("brace"), _default_text("torso"), _default_text("scenario")
    si_brace = _si_brace(brace)
    div = lambda text, key, f: _scale_array(text, key, f)
    return [
        ("brace", "units = 'm' with mm coordinates (168-338 m legs)", {"brace": _replace("brace", 'units = "mm"', 'units = "m"')}, True),
        ("brace", "a correct all-SI file (units = 'm')", {"brace": si_brace}, False),
        ("brace", "stroke_mm = 0", {"brace": _replace("brace", "stroke_mm = 50.0", "stroke_mm = 0.0")}, True),
        ("brace", "max_force_n = true", {"brace": _replace("brace", "max_force_n = 500.0", "max_force_n = true")}, True),
        ("brace", "misspelt key strok_mm", {"brace": _replace("brace", "stroke_mm = 50.0", "strok_mm = 50.0")}, True),
        ("brace", "gravity NaN", {"brace": _sub_line(brace, "gravity_m_s2", "gravity_m_s2 = [0.0, nan, 0.0]")}, True),
        ("brace", "truncated file", {"brace": brace[: len(brace) // 2]}, True),
        ("brace", "not TOML", {"brace": "this is = = not toml"}, True),
        ("torso", "stiffness in N/mm (1000x too small)", {"torso": div(torso, "stiffness", 1e-3)}, True),
        ("torso", "mass = true", {"torso": _sub_array(torso, "mass", "true")}, True),
        ("torso", "(6, 3) stiffness (transposed)", {"torso": _transpose(torso, "stiffness")}, True),
        ("torso", "negative damping", {"torso": div(torso, "damping", -1.0)}, True),
        ("scenario", "zero move", {"scenario": _sub_array(scen, "displacement_mm", "[[0.0,0,0,0,0,0],[0.0,0,0,0,0,0],[0.0,0,0,0,0,0]]")}, True),
        ("scenario", "a move in metres in a mm field (12 um)", {"scenario": _sub_array(scen, "displacement_mm", "[[-0.012,0,0,0,0,0],[-0.012,0,0,0,0,0],[-0.012,0,0,0,0,0]]")}, True),
        ("scenario", "duration not a whole number of steps (n_steps 2.5)", {"scenario": _replace("scenario", "duration_s = 4.0", "duration_s = 0.0025")}, True),
        ("scenario", "dt = 1e-9", {"scenario": _replace("scenario", "dt_s = 0.001", "dt_s = 1e-9")}, True),
        ("scenario", "duration = 1e6 s (800 GB of records)", {"scenario": _replace("scenario", "duration_s = 4.0", "duration_s = 1e6")}, True),
        ("scenario", "move longer than the run", {"scenario": _replace("scenario", "move_duration_s = 2.0", "move_duration_s = 9.0")}, True),
        ("scenario", "unknown integrator", {"scenario": _replace("scenario", '"semi_implicit_euler"', '"euler"')}, True),
        ("controller", "desired stiffness 0", {"controller": _zero_first(_default_text("controller"), "stiffness_n_per_m")}, True),
        ("controller", "forgetting 1.5", {"controller": _sub_line(_default_text("controller"), "forgetting", "forgetting = 1.5")}, True),
        ("controller", "covariance_max_factor 0.5", {"controller": _sub_line(_default_text("controller"), "covariance_max_factor", "covariance_max_factor = 0.5")}, True),
        ("sensors", "dropout probability 1", {"sensors": _replace("sensors", "dropout_probability = 0.0", "dropout_probability = 1.0")}, True),
        ("sensors", "latency 2.5 periods", {"sensors": _replace("sensors", "latency_periods = 0", "latency_periods = 2.5")}, True),
        ("sensors", "negative noise", {"sensors": _replace("sensors", "noise_std = [0.0,", "noise_std = [-1.0,")}, True),
        ("sensors", "pose noise with exact_state", {"sensors": _replace("sensors", "[velocity]", "noise_std = [0.001, 0, 0, 0, 0, 0]\n[velocity]")}, True),
        ("safety", "max_pressure_kpa = 0", {"safety": _replace("safety", "max_pressure_kpa = 112.0", "max_pressure_kpa = 0.0")}, True),
        ("safety", "misspelt max_presure_kpa", {"safety": _replace("safety", "max_pressure_kpa = 112.0", "max_presure_kpa = 112.0")}, True),
        ("safety", "enabled = 'yes'", {"safety": _replace("safety", "enabled = false", 'enabled = "yes"')}, True),
        ("safety", "stale_periods = 1.5", {"safety": _replace("safety", "stale_periods = 25", "stale_periods = 1.5")}, True),
        ("safety", "monitor on (nominal run: no stop)", {"safety": _replace("safety", "enabled = false", "enabled = true")}, False),
        ("tuning", "typo positon_mpe", {"tuning": _replace("tuning", "position_mpe = 1.0", "positon_mpe = 1.0")}, True),
        ("tuning", "[limits] pressure_kpa = 0", {"tuning": _replace("tuning", "pressure_kpa = 70.0", "pressure_kpa = 0.0")}, True),
        ("tuning", "negative stiffness_std", {"tuning": _sub_line(_default_text("tuning"), "stiffness_std", "stiffness_std = -1.0")}, True),
        ("tuning", "negative damping_cv", {"tuning": _sub_line(_default_text("tuning"), "damping_cv", "damping_cv = -0.1")}, True),
        ("tuning", "cvar_alpha = 1.5", {"tuning": _sub_line(_default_text("tuning"), "cvar_alpha", "cvar_alpha = 1.5")}, True),
        ("tuning", "divergence = nan", {"tuning": _sub_line(_default_text("tuning"), "divergence", "divergence = nan")}, True),
        ("tuning", "max_iters = 0", {"tuning": _sub_line(_default_text("tuning"), "max_iters", "max_iters = 0")}, True),
        ("tuning", "the old wall-clock key time_factor", {"tuning": _replace("tuning", "max_rollouts = 200", "time_factor = 3.0")}, True),
        ("tuning", "n_steps = 2.5", {"tuning": _replace("tuning", "n_steps = 3000", "n_steps = 2.5")}, True),
        ("folder", "a misspelt file name brase.toml", {"brase.toml": brace}, True),
    ]


def _lines(text):
    return text.splitlines(keepends=True)


def _sub_line(text, key, new):
    out = []
    done = False
    for line in _lines(text):
        if not done and line.split("=")[0].strip() == key:
            out.append(new + "\n")
            done = True
        else:
            out.append(line)
    assert done, key
    return "".join(out)


def _array_span(text, key):
    """(start, end) of the value of `key = [...]` (possibly over several lines)."""
    i = text.index(f"\n{key} =") + 1
    j = text.index("[", i)
    depth, k = 0, j
    while True:
        depth += {"[": 1, "]": -1}.get(text[k], 0)
        if depth == 0:
            return j, k + 1
        k += 1


def _get_array(text, key):
    j, k = _array_span(text, key)
    return tomllib.loads("v = " + text[j:k])["v"]


def _sub_array(text, key, new):
    j, k = _array_span(text, key)
    return text[:j] + new + text[k:]


def _scale_array(text, key, factor):
    arr = (np.asarray(_get_array(text, key), float) * factor).tolist()
    return _sub_array(text, key, json.dumps(arr))


def _transpose(text, key):
    return _sub_array(text, key, json.dumps(np.asarray(_get_array(text, key), float).T.tolist()))


def _zero_first(text, key):
    arr = np.asarray(_get_array(text, key), float)
    arr[0] = 0.0
    return _sub_array(text, key, json.dumps(arr.tolist()))


def _si_brace(text):
    text = text.replace('units = "mm"', 'units = "m"', 1)
    for k in ("a1", "b1", "a2", "b2", "a3", "b3"):
        text = _scale_array(text, k, 1e-3)
    return text


# --- the public API, status, tuner, files ---------------------------------------------------
def api_cases(pr: Prober):
    setup = jb.load_setup(controller="npic")
    p0, sc0 = setup.params, setup.scenario._replace(n_steps=SIM_STEPS)
    sets = setup.controller.gain_sets
    set1 = p0._replace(controller=jb.with_npic_gains(p0.controller, sets["set1"]))

    def metrics(p, sc=sc0):
        return pr.simulate(p, sc)

    def expect_flag(p, sc=sc0, need=None):
        def f():
            m = metrics(p, sc)
            flags = int(m.status_flags)
            finite = all(np.all(np.isfinite(np.asarray(v, float))) for v in m[:-2])
            if int(m.status) != jb.STATUS_OK or flags & ~jb.FLAG_ESTIMATOR_PINNED:
                if need is not None and not flags & need:
                    return "silent-wrong", f"flags {jb.flag_names(flags)} lack {jb.flag_names(need)}"
                return "flagged by status", f"status {jb.STATUS_NAMES[int(m.status)]}, flags {jb.flag_names(flags)}"
            return ("silent-wrong", "status ok, no flag" + ("" if finite else ", non-finite metric"))
        return f

    def expect_ok(p, sc=sc0):
        def f():
            m = metrics(p, sc)
            if int(m.status) == jb.STATUS_OK and bool(jb.is_valid(m)):
                return "behaved", f"position MPE {np.round(np.asarray(m.position_mpe), 2).tolist()}"
            return "flagged by status", jb.flag_names(m.status_flags)
        return f

    ctrl = p0.controller
    cases = [
        ("API", "nominal NPIC set 1", expect_ok(set1)),
        ("API", "NPIC set 2 (diverges)", expect_flag(p0._replace(controller=jb.with_npic_gains(ctrl, sets["set2"])), need=jb.FLAG_DIVERGED)),
        ("API", "zero move (infinite % error)", expect_flag(set1._replace(reference=jb.make_reference(jnp.zeros(18), 2.0)), need=jb.FLAG_NONFINITE_METRIC)),
        ("API", "desired stiffness 0 (NaN impedance error)", expect_flag(set1._replace(controller=set1.controller._replace(desired_stiffness=jnp.zeros(3))), need=jb.FLAG_NONFINITE_METRIC)),
        ("API", "NaN gain k1", expect_flag(set1._replace(controller=set1.controller._replace(k1=jnp.full(3, jnp.nan))))),
        ("API", "torso 50x stiffer, 0.2 s move (pressure over 112 kPa)", expect_flag(set1._replace(
            torso=set1.torso._replace(stiffness=set1.torso.stiffness * 50),
            reference=jb.make_reference(set1.reference.displacement, 0.2)), need=jb.FLAG_PRESSURE_LIMIT)),
        ("API", "dt = 0.05 s (unstable step)", expect_flag(set1, setup.scenario._replace(n_steps=100, dt=0.05), need=jb.FLAG_DIVERGED)),
        ("API", "reference displacement of shape (6, 3)", lambda: metrics(set1._replace(reference=set1.reference._replace(displacement=jnp.zeros((6, 3)))))),
        ("API", "n_steps = 0", lambda: metrics(set1, sc0._replace(n_steps=0))),
        ("API", "controller kind 'foo'", lambda: metrics(set1, sc0._replace(controller="foo"))),
        ("API", "latency of 2 channels", lambda: metrics(set1, sc0._replace(sensors=jb.SensorLayout(latency=(1, 2))))),
        ("API", "negative latency", lambda: metrics(set1, sc0._replace(sensors=jb.SensorLayout(latency=(0, 0, -1))))),
    ]
    for cls, name, fn in cases:
        pr.run(cls, name, fn)

    # RLS over 30 s with 0.5 N force noise (the drifting estimator)
    def rls_drift():
        s = jb.load_setup(controller="pic")
        noisy = s.params.sensors._replace(wrench=s.params.sensors.wrench._replace(noise_std=jnp.full(18, 0.5)))
        p = s.params._replace(sensors=noisy)
        m = jax.device_get(jax.jit(lambda q: jb.simulate(q, s.scenario._replace(n_steps=30000))[1])(p))
        fl = int(m.status_flags)
        est = np.asarray([m.mass_final, m.damping_final, m.stiffness_final]).round(1).tolist()
        if fl & (jb.FLAG_ESTIMATOR_UNPHYSICAL | jb.FLAG_ESTIMATOR_PINNED):
            return "flagged by status", f"flags {jb.flag_names(fl)}; final [M^, C^, K^] {est}"
        if np.min(est) <= 0:
            return "silent-wrong", f"estimate <= 0 unflagged: {est}"
        return "behaved", f"estimates stay physical: {est}"
    pr.run("status", "RLS 30 s with 0.5 N force noise", rls_drift)


def tuner_cases(pr: Prober):
    from tuning import params as P
    from tuning.monte_carlo import summarise
    from tuning.tuner import tune

    from .files import CheckpointMismatch

    spec = P.Spec(("desired_stiffness",), (1,), np.array([500.0]), np.array([10000.0]))
    cfg = dict(optimizer="adam", learning_rate=0.05, clip_norm=1.0, max_iters=20, patience=30,
               rel_tol=1e-6, backoff=0.5)

    def vg_batch(n_bad, nan=False):
        def vg(u):
            u = jnp.asarray(u)
            per = (u[0] - 0.7) ** 2 + jnp.arange(4.0) * 0.01
            loss = jnp.mean(per) + 1000.0 * n_bad / 4
            if nan:
                loss = loss * jnp.nan
            g = jnp.array([2 * (u[0] - 0.7)]) * (jnp.nan if nan else 1.0)
            return (loss, dict(n_diverged=jnp.asarray(float(n_bad)), n_invalid=jnp.asarray(float(n_bad)),
                               loss_per_patient=per)), g
        return vg

    def one_bad():
        res = tune(vg_batch(1), spec, np.array([0.2]), cfg, progress=False)
        if abs(res.best_u[0] - 0.2) < 1e-9:
            return "silent-wrong", "returned the start point"
        return "behaved", f"stepped past 1 of 4 invalid patients: u 0.2 -> {res.best_u[0]:.3f}"

    def all_bad():
        res = tune(vg_batch(4), spec, np.array([0.2]), cfg, progress=False)
        return "silent-wrong", f"returned u = {res.best_u[0]} with exit 0"

    def all_nan():
        res = tune(vg_batch(0, nan=True), spec, np.array([0.2]), cfg, progress=False)
        return "silent-wrong", f"returned u = {res.best_u[0]}"

    pr.run("tuner", "robust batch with one diverged patient", one_bad)
    pr.run("tuner", "every patient diverged", all_bad)
    pr.run("tuner", "NaN loss and gradient at every point", all_nan)

    ck = pr.work / "ck.pkl"

    def fingerprint_refusal():
        tune(vg_batch(0), spec, np.array([0.2]), dict(cfg, max_iters=2), checkpoint=str(ck), progress=False,
             fingerprint="a" * 64)
        try:
            tune(vg_batch(0), spec, np.array([0.2]), dict(cfg, max_iters=4), checkpoint=str(ck), progress=False,
                 fingerprint="b" * 64)
        except CheckpointMismatch as err:
            raise JobError(str(err)) from None
        return "silent-wrong", "resumed under another fingerprint"

    def corrupt_checkpoint(data):
        def f():
            ck.write_bytes(data)
            res = tune(vg_batch(0), spec, np.array([0.2]), dict(cfg, max_iters=3), checkpoint=str(ck),
                       progress=False, fingerprint="c" * 64)
            aside = ck.with_name(ck.name + ".corrupt")
            ok = aside.exists() and len(res.history) == 3
            aside.unlink(missing_ok=True)
            return ("behaved", "set aside as .corrupt, started over") if ok else ("silent-wrong", "not set aside")
        return f

    pr.run("files", "resume under another config (fingerprint)", fingerprint_refusal)
    pr.run("files", "truncated checkpoint", corrupt_checkpoint(pickle.dumps({"state": 1, "history": []})[:9]))
    pr.run("files", "checkpoint of random bytes", corrupt_checkpoint(os.urandom(64)))
    pr.run("files", "checkpoint that is an empty file", corrupt_checkpoint(b""))

    def corrupt_summary():
        from tuning.cli import _read_summary

        path = pr.work / "summary.json"
        path.write_text('{"tune": {"gradient": {"gains"')
        with contextlib.redirect_stderr(io.StringIO()):
            out = _read_summary(path)
        ok = out == {} and path.with_name("summary.json.corrupt").exists()
        return ("behaved", "set aside as summary.json.corrupt, fresh summary") if ok else ("silent-wrong", str(out))
    pr.run("files", "truncated summary.json", corrupt_summary)

    def mc_nan_patient():
        n = 5
        m = jb.Metrics(*[np.ones((n, 3)) for _ in range(13)], np.ones(n), np.ones(n), np.zeros(n, int), np.zeros(n, int))
        m = m._replace(position_mpe=m.position_mpe.copy())
        m.position_mpe[2] = np.inf
        m = m._replace(status_flags=np.array([0, 0, jb.FLAG_NONFINITE_METRIC, 0, jb.FLAG_DIVERGED]),
                       status=np.array([0, 0, 0, 0, jb.STATUS_DIVERGED]))
        s = summarise(np.array([1.0, 1.0, np.inf, 1.0, 2.0]), {"position_mpe": np.ones(n)}, m)
        good = s["n_valid"] == 3 and s["invalid_patients"] == [2, 4] and np.isfinite(s["metrics"]["position_mpe"]["mean"]).all()
        return ("behaved", f"statistics over {s['n_valid']} valid of 5, invalid {s['invalid_patients']}") if good else (
            "silent-wrong", json.dumps(s)[:200])
    pr.run("status", "Monte Carlo batch with an inf and a diverged patient", mc_nan_patient)

    def cma_repro():
        from tuning import baselines, objective
        from tuning import config as C

        cfg_t = C.with_overrides(C.load(None), cma=dict(popsize=4, max_rollouts=8), scenario=dict(n_steps=200))
        s = jb.load_setup()
        spec2 = P.make_spec(s.params.controller, P.DEFAULT_SPEC, cfg_t["ranges"])
        ev = objective.BatchEvaluator(C.scenario(cfg_t, "npic", base=s.scenario), cfg_t, chunk=4)
        u0 = np.asarray(P.to_unit(spec2, P.get(spec2, P.with_gain_set(s.params.controller, s.controller.gain_sets["set1"]))))
        runs = [baselines.cma_es(ev, s.params, spec2, u0, cfg_t, max_rollouts=8) for _ in range(2)]
        strip = lambda h: [{k: v for k, v in r.items() if k != "time_s"} for r in h]
        same = strip(runs[0]["history"]) == strip(runs[1]["history"]) and runs[0]["best_u"].tobytes() == runs[1]["best_u"].tobytes()
        n = runs[0]["history"][-1]["rollouts"]
        return ("behaved", f"two runs, {n} rollouts each, identical") if same else ("silent-wrong", "CMA-ES runs differ")
    pr.run("tuner", "CMA-ES budget in rollouts: same config + seed twice", cma_repro)


def cli_cases(pr: Prober):
    from .cli import main

    out = pr.work / "cli_out"
    out.mkdir()
    afile = pr.work / "afile.txt"
    afile.write_text("x")
    cases = [
        ["tune", "mc", "--patients", "0", "--out", str(out)],
        ["tune", "mc", "--patients", "-5", "--out", str(out)],
        ["tune", "mc", "--patients", "abc", "--out", str(out)],
        ["tune", "mc", "--devices", "0", "--out", str(out)],
        ["reproduce", "--seed", "-1", "--out", str(out)],
        ["hold", "--out", str(afile)],
        ["hold", "--config", str(pr.work / "missing")],
        ["tune", "report", "--out", str(pr.work / "empty")],
        ["tune", "mc", "--out", str(pr.work / "empty2")],
        ["tune", "pareto", "--out", str(pr.work / "empty3")],
        ["tune", "nojob"],
        ["nocommand"],
        ["tune", "tune", "--resume", "--config", str(afile)],
    ]
    for argv in cases:
        def f(argv=argv):
            with contextlib.redirect_stderr(io.StringIO()) as err, contextlib.redirect_stdout(io.StringIO()):
                rc = main(argv)
            lines = [x for x in err.getvalue().splitlines() if x.strip()]
            if rc == 2 and lines and "Traceback" not in err.getvalue():
                return "clean error", lines[-1]
            return "silent-wrong", f"exit {rc}"
        pr.run("CLI", " ".join(a.replace(str(pr.work), "TMP") for a in argv), f)


# --- 2. hypothesis mutations ----------------------------------------------------------------
def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f'"{k}" = {_toml_value(x)}' for k, x in v.items()) + "}"
    raise TypeError(type(v))


def dump_toml(data: dict) -> str:
    lines = []
    for section, table in data.items():
        if not isinstance(table, dict):
            lines.append(f'"{section}" = {_toml_value(table)}')
            continue
        lines.append(f'["{section}"]')
        lines += [f'"{k}" = {_toml_value(v)}' for k, v in table.items()]
    return "\n".join(lines) + "\n"


def mutation_cases(pr: Prober, per_file: int, n_cli: int):
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    from .cli import build_parser

    s = settings(max_examples=per_file, deadline=None, derandomize=True, database=None,
                 suppress_health_check=list(HealthCheck))
    scalars = st.one_of(
        st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**12, 10**12), st.booleans(),
        st.sampled_from(["", "mm", "m", "rk4", "model", "adam", "true", "1e3"]),
        st.sampled_from([0, 0.0, -1.0, 1e-12, 1e12, 2.5, -0.0, 1e-3, 1e3]))
    values = st.one_of(scalars, st.lists(scalars, max_size=7),
                       st.lists(st.lists(st.floats(-1e4, 1e4), min_size=6, max_size=6), min_size=3, max_size=3))

    for name in NAMES:
        base = tomllib.loads(_default_text(name))

        @st.composite
        def mutated(draw, base=base):
            data = json.loads(json.dumps(base))
            edits = []
            for _ in range(draw(st.integers(1, 2))):
                section = draw(st.sampled_from(sorted(data)))
                table = data[section]
                kind = draw(st.sampled_from(["scale", "replace", "replace", "drop", "add", "section"]))
                if kind == "section":
                    new = draw(st.sampled_from(["extra", section + "s"]))
                    data[new] = {"k": draw(scalars)}
                    edits.append(f"add section [{new}]")
                elif kind == "add" or not table:
                    key = draw(st.sampled_from(["colour", "mass", "k1 ", "seed2"]))
                    table[key] = draw(values)
                    edits.append(f"add [{section}].{key} = {_toml_value(table[key])[:40]}")
                elif kind == "drop":
                    key = draw(st.sampled_from(sorted(table)))
                    del table[key]
                    edits.append(f"drop [{section}].{key}")
                elif kind == "scale":  # a units slip: x 1e-3, 1e3, -1, 0
                    key = draw(st.sampled_from(sorted(table)))
                    f = draw(st.sampled_from([1e-3, 1e3, -1.0, 0.0, 10.0]))
                    try:
                        table[key] = (np.asarray(table[key], float) * f).tolist()
                        edits.append(f"[{section}].{key} x {f:g}")
                    except (TypeError, ValueError):
                        table[key] = draw(values)
                        edits.append(f"[{section}].{key} = {_toml_value(table[key])[:40]}")
                else:
                    key = draw(st.sampled_from(sorted(table)))
                    table[key] = draw(values)
                    edits.append(f"[{section}].{key} = {_toml_value(table[key])[:40]}")
            return data, "; ".join(edits)

        def make_check(name):
            @s
            @given(mutated())
            def check(mutation):
                data, what = mutation
                text = dump_toml(data)
                k = sum(p.cls == "mutation" and p.name.startswith(name + ".toml") for p in pr.probes) + 1
                pr.run("mutation", f"{name}.toml #{k}: {what}", lambda: pr.load_and_run(pr.folder({name: text})))
            return check

        make_check(name)()

    options = st.sampled_from(["--out", "--config", "--devices", "--seed", "--patients", "--quick", "--resume", "--nope", "-x"])
    words = st.sampled_from(["0", "-5", "2.5", "1", "1000", "nan", "", "results", "/", "README.md", "tune", "mc", "all", "bogus"])

    @settings(max_examples=n_cli, deadline=None, derandomize=True, database=None, suppress_health_check=list(HealthCheck))
    @given(st.sampled_from(["reproduce", "hold", "twin", "closed-loop", "tune", "bench", "reliability", "nope"]),
           st.lists(st.one_of(options, words), max_size=5))
    def cli(command, argv):
        def f():
            with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
                try:
                    args = build_parser().parse_args([command, *argv])
                except SystemExit as ex:
                    return ("clean error", "usage error") if ex.code == 2 else ("incidental traceback", f"exit {ex.code}")
            bad = [k for k in ("devices", "patients") if getattr(args, k, None) is not None and getattr(args, k) < 1]
            if getattr(args, "seed", None) is not None and args.seed < 0:
                bad.append("seed")
            return ("silent-wrong", f"accepted {bad}") if bad else ("behaved", "parsed, every number in range")
        pr.run("mutation", f"CLI: {command} {' '.join(argv)}", f)

    cli()


# --- 3. faults ------------------------------------------------------------------------------
FAULT_STEPS, FAULT_ONSET = 3000, 1.0


def fault_table():
    """Each fault with the monitor on and off (3 s, the paper's move, onset 1 s): one vmapped run."""
    s = jb.load_setup(controller="npic")
    p = s.params._replace(controller=jb.with_npic_gains(s.params.controller, s.controller.gain_sets["set1"]))
    sc = s.scenario._replace(n_steps=FAULT_STEPS)
    on = jb.default_safety(p.brace, p.reference)
    off = on._replace(monitor=jnp.asarray(0.0))
    nf, t0 = jb.no_faults(), jnp.asarray(FAULT_ONSET)
    x = np.asarray(jb.X_INDICES)
    one = jnp.zeros(18).at[0].set(1.0)
    faults = {
        "none": nf,
        "force-sensor dropout (reads 0)": nf._replace(wrench_dropout_onset=t0),
        "force sensor stuck": nf._replace(wrench_stuck_onset=t0),
        "force sensor biased +80 N (x)": nf._replace(wrench_bias_onset=t0, wrench_bias=jnp.zeros(18).at[x].set(80.0)),
        "force sensor biased -30 N (x)": nf._replace(wrench_bias_onset=t0, wrench_bias=jnp.zeros(18).at[x].set(-30.0)),
        "force sensor biased +15 N (x, under the jump check)": nf._replace(wrench_bias_onset=t0, wrench_bias=jnp.zeros(18).at[x].set(15.0)),
        "actuator 1 failed (zero force)": nf._replace(actuator_onset=t0, actuator_mask=one),
        "actuator 1 stuck": nf._replace(actuator_onset=t0, actuator_mask=one, actuator_stuck=jnp.asarray(1.0)),
        "latency spike 50 ms": nf._replace(latency_onset=t0, latency_duration=jnp.asarray(0.05)),
    }
    names, saf, flt = [], [], []
    for name, f in faults.items():
        for mon, sp in (("on", on), ("off", off)):
            names.append((name, mon))
            saf.append(sp)
            flt.append(f)
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)
    fn = jax.jit(jax.vmap(lambda a, b: jb.simulate(p._replace(safety=a, faults=b), sc)))
    traj, m = jax.device_get(fn(stack(saf), stack(flt)))
    rows = []
    for i, (name, mon) in enumerate(names):
        fl = np.asarray(traj.flags[i])
        stop = np.flatnonzero(fl & jb.FLAG_SAFETY_STOP)
        k = stop[0] if stop.size else None
        seen = jb.flag_names(int(fl[k]) & ~jb.FLAG_SAFETY_STOP & ~jb.FLAG_ESTIMATOR_PINNED) if k is not None else ()
        rows.append(dict(
            fault=name, monitor=mon, stop_s=None if k is None else round(k * 1e-3, 3),
            after_onset_ms=None if k is None or name == "none" else round((k * 1e-3 - FAULT_ONSET) * 1e3),
            cause=", ".join(seen), peak_true_pressure_kpa=round(float(np.max(traj.pressure_kpa[i])), 1),
            final_true_pressure_kpa=round(float(traj.pressure_kpa[i][-1]), 1),
            status=jb.STATUS_NAMES[int(m.status[i])], flags=", ".join(jb.flag_names(int(m.status_flags[i]))),
            position_mpe=round(float(np.mean(m.position_mpe[i])), 1)))
    return rows


def fault_probes(pr: Prober, rows):
    """A fault run is silent-wrong if the true pressure passed the limit unflagged (or, with no
    fault, if the monitor stopped); flagged if the monitor stopped or a flag says what is wrong;
    behaved if nothing was needed (the pressure stayed under the limit, nothing flagged)."""
    limit = jb.DEFAULT_MAX_PRESSURE_KPA
    for r in rows:
        over = r["peak_true_pressure_kpa"] > limit
        if over and "pressure limit" not in r["flags"]:
            outcome = "silent-wrong"
        elif r["fault"] == "none":
            outcome = "behaved" if r["stop_s"] is None else "silent-wrong"
        elif r["stop_s"] is not None or r["flags"]:
            outcome = "flagged by status"
        else:
            outcome = "behaved"
        pr.record("fault", f"{r['fault']}, monitor {r['monitor']}", outcome,
                  f"stop {r['stop_s']} s ({r['cause'] or '-'}), peak true pressure {r['peak_true_pressure_kpa']} kPa, "
                  f"status {r['status']}, flags {r['flags'] or '-'}")


# --- 4. kill and resume ---------------------------------------------------------------------
def kill_and_resume(pr: Prober, root: Path):
    """`tune tune` on a tiny config: uninterrupted; killed with SIGKILL after 2 iterations and
    resumed; rerun. Returns a dict of what happened."""
    cfg_dir = pr.work / "tiny_cfg"
    cfg_dir.mkdir()
    text = _default_text("tuning")
    for a, b in [("n_steps = 3000", "n_steps = 300"), ("max_iters = 30", "max_iters = 6"),
                 ("patience = 8 ", "patience = 50 "), ("max_rollouts = 200", "max_rollouts = 8"), ("popsize = 10", "popsize = 4")]:
        text = text.replace(a, b, 1)
    (cfg_dir / "tuning.toml").write_text(text)
    env = dict(os.environ, PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""), JAX_PLATFORMS="cpu")
    cmd = lambda out, *x: [sys.executable, "-m", "jaxbrace", "tune", "tune", "--out", str(out), "--config", str(cfg_dir), "--devices", "1", *x]
    run = lambda out, *x: subprocess.run(cmd(out, *x), env=env, capture_output=True, text=True, timeout=600)
    t = time.perf_counter()
    a = run(pr.work / "a")
    ck = pr.work / "b" / "tuning" / "checkpoints" / "tune_nominal.pkl"
    proc = subprocess.Popen(cmd(pr.work / "b"), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    killed = None
    while proc.poll() is None:
        try:
            it = pickle.loads(ck.read_bytes())["state"].iteration
        except Exception:  # noqa: BLE001 (not there yet, or being replaced)
            it = 0
        if it >= 2:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            killed = it
        time.sleep(0.05)
    b = run(pr.work / "b", "--resume")
    c = run(pr.work / "c")
    refuse_cfg = pr.work / "other_cfg"
    refuse_cfg.mkdir()
    (refuse_cfg / "tuning.toml").write_text(text.replace("learning_rate = 0.05", "learning_rate = 0.04", 1))
    d = subprocess.run([*cmd(pr.work / "b", "--resume")[:-5], "--out", str(pr.work / "b"), "--config", str(refuse_cfg), "--devices", "1", "--resume"],
                       env=env, capture_output=True, text=True, timeout=600)
    summ = lambda x: json.loads((pr.work / x / "tuning" / "summary.json").read_text())["tune"]
    drop = {"seconds", "compile_s", "seconds_to_1pct", "best_loss_at_gradient_wall_time", "machine", "time_s"}

    def strip(o):
        if isinstance(o, dict):
            return {k: strip(v) for k, v in o.items() if k not in drop}
        return [strip(v) for v in o] if isinstance(o, list) else o
    ok_rc = a.returncode == b.returncode == c.returncode == 0
    res = dict(killed_at_iteration=killed, exit_codes=[a.returncode, b.returncode, c.returncode, d.returncode],
               seconds=round(time.perf_counter() - t, 1))
    if ok_rc:
        A, B, C = summ("a"), summ("b"), summ("c")
        res.update(resumed_equals_uninterrupted=strip(A) == strip(B), rerun_bit_for_bit=strip(A) == strip(C),
                   gains=A["gradient"]["gains"], loss=A["gradient"]["loss"])
    last = lambda r: (r.stderr.strip().splitlines() or [f"exit {r.returncode}"])[-1]
    failed = [r for r in (a, b, c) if r.returncode != 0]
    why = f"; a run failed (exit {failed[0].returncode}): {last(failed[0])}" if failed else ""
    bad = lambda r: "incidental traceback" if "Traceback" in r.stderr else "clean error"
    pr.record("kill", "SIGKILL of `tune tune` after 2 iterations, then --resume",
              "behaved" if ok_rc and killed and res.get("resumed_equals_uninterrupted") else
              "silent-wrong" if ok_rc else bad(failed[0]),
              f"killed at iteration {killed}; resumed result {'==' if res.get('resumed_equals_uninterrupted') else '!='} "
              f"uninterrupted{why}")
    pr.record("kill", "rerun of a finished `tune tune` (same config and seed)",
              "behaved" if res.get("rerun_bit_for_bit") else "silent-wrong" if ok_rc else bad(failed[0]),
              ("summary identical except run times" if res.get("rerun_bit_for_bit") else "differs") + why)
    pr.record("kill", "--resume under another tuning.toml", "clean error" if d.returncode == 2 and "Traceback" not in d.stderr
              else "incidental traceback", d.stderr.strip().splitlines()[-1] if d.stderr.strip() else f"exit {d.returncode}")
    return res


# --- report -------------------------------------------------------------------------------
def _table(header, rows):
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c).replace("|", "/") for c in r) + " |" for r in rows]
    return out


def render(probes, faults, kill, seconds, argv) -> str:
    counts = {o: sum(p.outcome == o for p in probes) for o in OUTCOMES}
    classes = sorted({p.cls for p in probes}, key=lambda c: [p.cls for p in probes].index(c))
    L = ["# Reliability probes", "",
         f"`{' '.join(argv)}` ({len(probes)} probes, {seconds:.0f} s). Generated by "
         "`jaxbrace/experiments/reliability.py`; outcomes as defined there: a *clean error* is one line "
         "naming file, field and rule (or the argparse usage error); *flagged by status* means it ran and "
         "the status, a status flag (`jb.flag_names`) or a ConfigWarning says what is wrong; *silent-wrong* a "
         "wrong, NaN or infinite answer that nothing flags. For a hypothesis mutation *behaved* means it loaded "
         "and a short run gave finite numbers with status ok and no flag: a mutated value inside the plausible "
         "ranges (e.g. a ring mass x 10) cannot be judged wrong by a probe.", "",
         "## Counts", ""]
    L += _table(["outcome", "probes"], [[o, counts[o]] for o in OUTCOMES])
    L += ["", "Per class:", ""]
    L += _table(["class"] + list(OUTCOMES), [[c] + [sum(p.cls == c and p.outcome == o for p in probes) for o in OUTCOMES]
                                              for c in classes])
    bad = [p for p in probes if p.outcome in ("silent-wrong", "incidental traceback", "hang")]
    L += ["", "## Findings (silent-wrong, tracebacks, hangs)", ""]
    L += ([f"- [{p.cls}] {p.name}: **{p.outcome}** — {p.detail}" for p in bad] or ["None."])
    L += ["", "## Faults injected (3 s, the paper's move, NPIC set 1, onset at 1.0 s; one vmapped run)", "",
          "The monitor (`jaxbrace/_safety.py`, defaults of `jb.default_safety`) sees only the measurement and the "
          "command. On a limit or fault it stops the move and releases to the start pose (PD with gravity "
          "compensation, no wrench feed-forward). *Monitor off* = the same faults with the monitor only reporting. "
          f"Pressure is the plant's (true) pad pressure; the limit is {jb.DEFAULT_MAX_PRESSURE_KPA:g} kPa.", ""]
    L += _table(["fault", "monitor", "stop at (s)", "after onset (ms)", "detected as", "peak pressure (kPa)",
                 "final pressure (kPa)", "status", "run flags", "position MPE (%)"],
                [[r["fault"], r["monitor"], r["stop_s"] if r["stop_s"] is not None else "-", r["after_onset_ms"] if r["after_onset_ms"] is not None else "-",
                  r["cause"] or "-", r["peak_true_pressure_kpa"], r["final_true_pressure_kpa"], r["status"], r["flags"] or "-",
                  r["position_mpe"]] for r in faults])
    L += ["", "## Kills and resumes", ""]
    if kill:
        L.append(f"`tune tune` on a tiny config (300 steps, 6 iterations, 8 CMA-ES rollouts), as subprocesses: killed "
                 f"with SIGKILL at iteration {kill.get('killed_at_iteration')} and resumed with `--resume`: resumed "
                 f"result {'identical to' if kill.get('resumed_equals_uninterrupted') else 'DIFFERENT from'} the "
                 f"uninterrupted run's (summary.json without run times); a rerun of the finished job: "
                 f"{'identical' if kill.get('rerun_bit_for_bit') else 'DIFFERENT'}; `--resume` under another "
                 f"tuning.toml: exit {kill['exit_codes'][3]} (refused). Exit codes {kill['exit_codes']}, {kill['seconds']} s.")
    else:
        L.append("Not run (`--quick`); `tests/test_tune_resume.py` (slow suite) does the same.")
    L += ["", "## Every probe", ""]
    L += _table(["class", "probe", "outcome", "detail"], [[p.cls, p.name, p.outcome, p.detail] for p in probes])
    return "\n".join(L) + "\n"


def run_reliability(out_root="results", quick=False, log=print, argv=()):
    t0 = time.perf_counter()
    out_root = Path(out_root)
    work = Path(tempfile.mkdtemp(prefix="jaxbrace_probes_"))
    pr = Prober(work)
    try:
        log("config cases ...")
        for cls, name, files, wrong in config_cases():
            pr.run(f"config: {cls}", name, lambda files=files, wrong=wrong: pr.load_and_run(pr.folder(files), wrong_if_silent=wrong))
        log("API, status ...")
        api_cases(pr)
        log("tuner, files ...")
        tuner_cases(pr)
        log("CLI ...")
        cli_cases(pr)
        log("mutations ...")
        mutation_cases(pr, per_file=8 if quick else 16, n_cli=20 if quick else 40)
        log("faults ...")
        faults = fault_table()
        fault_probes(pr, faults)
        kill = None
        if not quick:
            log("kill and resume ...")
            kill = kill_and_resume(pr, Path(jb.__file__).resolve().parent.parent)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    seconds = time.perf_counter() - t0
    text = render(pr.probes, faults, kill, seconds, ["jaxbrace", "reliability", *argv])
    write_text_atomic(out_root / "reliability.md", text)
    write_json(out_root / "reliability" / "probes.json",
               dict(probes=[p._asdict() for p in pr.probes], faults=faults, kill=kill, seconds=round(seconds, 1)))
    counts = {o: sum(p.outcome == o for p in pr.probes) for o in OUTCOMES}
    log(f"{len(pr.probes)} probes in {seconds:.0f} s: {counts}")
    return counts


if __name__ == "__main__":
    from .cli import command_main

    sys.exit(command_main("reliability")())
