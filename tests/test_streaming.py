"""The chunk store and runner of streamed jobs (jaxbrace/experiments/streaming.py), on a
cheap function instead of the rollout (the rollout runs in tests/test_scaleout.py), and
the patient draw by index."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxbrace as jb
from jaxbrace.experiments.files import CheckpointMismatch, JobError
from jaxbrace.experiments.streaming import ChunkStore, column_statistics, run_chunks, summarise


def _make(idx):  # a row from its index alone
    i = jnp.asarray(idx, jnp.float64)
    return dict(x=i, y=jnp.stack([i, -i, 2 * i], -1))


@jax.jit
def _compute(b):
    v = jnp.sin(b["x"]) * 100.0
    return {"v": v, "w": b["y"] ** 2, "metrics.status": jnp.where(b["x"] % 7 == 6, jb.STATUS_DIVERGED, 0)}


def _store(tmp_path, fp="fp", n=11, chunk=3):
    return ChunkStore(tmp_path / "job", fp, n, chunk)


def test_streamed_batching_defaults_to_the_config_and_says_what_padding_costs():
    from tuning import config as C
    from tuning.stream import _batching

    cfg = C.load()
    notes = []
    assert _batching(cfg, 1000, None, None, notes.append) == (cfg["monte_carlo"]["chunk"],
                                                                cfg["monte_carlo"]["device_batch"])
    assert notes == []  # 200-row chunks, 2 x 100 rows per call: no padding
    assert _batching(cfg, 40, None, None, notes.append) == (cfg["monte_carlo"]["chunk"], 100)
    assert len(notes) == 1 and "40 row(s) in chunks of 200 cost 200 rollouts" in notes[0]
    assert _batching(cfg, 40, 40, 20, notes.append) == (40, 20) and len(notes) == 1


def test_uneven_chunks_over_two_devices_write_every_row_once(tmp_path):
    assert len(jax.devices()) == 2  # conftest: 3-row chunks padded to 2 x 2
    s = _store(tmp_path)
    res = run_chunks(s, _make, _compute, device_batch=2)
    assert res["chunks_computed"] == 4 and res["rows_computed"] == 11 and res["batch"] == 4
    t = s.table()
    np.testing.assert_array_equal(t["row"], np.arange(11))
    np.testing.assert_array_equal(t["v"], np.sin(np.arange(11.0)) * 100.0)
    assert t["w"].shape == (11, 3)
    assert [e["chunk"] for e in s.events() if e["event"] == "written"] == [0, 1, 2, 3]


def test_resume_skips_finished_chunks_and_a_rerun_needs_resume(tmp_path):
    s = _store(tmp_path)
    s.open(resume=False)
    for k in (0, 2):  # as if a killed run had finished chunks 0 and 2
        a, b = s.rows(k)
        s.write(k, dict(row=np.arange(a, b), **{c: np.asarray(v)[: b - a]
                                                 for c, v in _compute(_make(np.arange(a, b))).items()}), 0.0)
    (tmp_path / "job" / ".chunk_000001.npz.x.tmp").write_bytes(b"half a file")  # a write cut short
    with pytest.raises(JobError, match="--resume"):
        run_chunks(s, _make, _compute)
    res = run_chunks(s, _make, _compute, resume=True)
    assert res["chunks_before"] == 2 and res["chunks_computed"] == 2
    assert sorted(e["chunk"] for e in s.events() if e["event"] == "written") == [0, 1, 2, 3]
    np.testing.assert_array_equal(s.column("row"), np.arange(11))


def test_a_folder_of_another_job_is_refused(tmp_path):
    run_chunks(_store(tmp_path, "fp"), _make, _compute)
    with pytest.raises(CheckpointMismatch, match="another job"):
        run_chunks(_store(tmp_path, "other"), _make, _compute, resume=True)


def test_independent_workers_share_the_chunks(tmp_path):
    s = _store(tmp_path)
    for part in (1, 0):
        run_chunks(s, _make, _compute, part=part, parts=2, resume=True)
    writers = {e["chunk"]: e["writer"] for e in s.events() if e["event"] == "written"}
    assert writers == {0: "part0", 1: "part1", 2: "part0", 3: "part1"}


def test_streamed_statistics_equal_those_of_the_whole_table(tmp_path):
    s = _store(tmp_path, n=50, chunk=7)
    run_chunks(s, _make, _compute)
    st = summarise(s, alpha=0.9)
    t = s.table()
    ok = t["metrics.status"] != jb.STATUS_DIVERGED
    assert st["status_counts"]["diverged"] == int((~ok).sum()) == 7
    v = t["v"][ok]
    got = st["columns"]["v"]
    np.testing.assert_allclose(got["mean"], v.mean(), rtol=1e-14)
    np.testing.assert_allclose(got["p95"], np.percentile(v, 95), rtol=1e-14)
    k = round(0.1 * v.size)
    np.testing.assert_allclose(got["cvar90"], np.sort(v)[-k:].mean(), rtol=1e-14)
    assert np.shape(st["columns"]["w"]["p50"]) == (3,)
    assert column_statistics(v, np.zeros(v.size, bool)) == dict(n=0)


def test_a_patient_is_drawn_the_same_in_any_batch():
    from tuning import config as C
    from tuning.monte_carlo import sample_torsos_at

    cfg = C.load(jb.config_paths(None)["tuning"])
    torso = jb.load_torso()
    whole = sample_torsos_at(torso, np.arange(6), cfg)
    picked = [5, 3, 5, 0, 4, 1]  # same batch size: one compile
    some = sample_torsos_at(torso, np.array(picked), cfg)
    for leaf in ("stiffness", "damping", "mass"):
        a, b = np.asarray(getattr(whole, leaf)), np.asarray(getattr(some, leaf))
        np.testing.assert_array_equal(b, a[picked])
    assert np.all(np.asarray(whole.stiffness)[:, :, 0] > 0)
    other = sample_torsos_at(torso, np.arange(6), cfg, seed=5)
    assert not np.allclose(np.asarray(other.stiffness), np.asarray(whole.stiffness))


def test_a_sweep_design_from_toml_and_command_line(tmp_path):
    from tuning.stream import design_points, load_design

    f = tmp_path / "design.toml"
    f.write_text('design = "grid"\nslices = [["torso.stiffness[:,0]", "controller.k1"]]\n'
                 '[parameters]\n"torso.stiffness[:,0]" = [1000.0, 3000.0, 3]\n"controller.k1" = [-1.0, 1.0, 2]\n')
    d = load_design(f, params=["reference.move_duration=1:2:2"])
    pts = design_points(d)
    assert pts.shape == (12, 3) and list(pts[:3, 0]) == [1000.0] * 3  # first parameter slowest
    assert list(pts[:4, 2]) == [1.0, 2.0, 1.0, 2.0]
    s1 = design_points(load_design(params=["controller.k1=0:1", "controller.k2=0:1"], design="sobol", points=16))
    s2 = design_points(load_design(params=["controller.k1=0:1", "controller.k2=0:1"], design="sobol", points=16))
    assert s1.shape == (16, 2) and np.array_equal(s1, s2) and (s1 >= 0).all() and (s1 <= 1).all()
    with pytest.raises(jb.ConfigError, match="needs points"):
        load_design(params=["controller.k1=0:1"], design="lhs")
    with pytest.raises(jb.ConfigError, match="NAME=LO:HI"):
        load_design(params=["controller.k1=0"])
    with pytest.raises(jb.ConfigError, match="slice"):
        load_design(params=["controller.k1=0:1:2"], slices=["controller.k1,controller.k9"])


def test_a_named_leaf_sets_only_the_entries_of_its_index():
    from typing import NamedTuple

    from tuning.stream import _leaf_setter

    class Params(NamedTuple):  # a SimParams-like tree (SimParams itself takes ~5 s to load)
        torso: jb.Torso

    params = Params(jb.load_torso())
    p = _leaf_setter("torso.stiffness[:,0]", "test")(params, 1234.0)
    k0, k1 = np.asarray(params.torso.stiffness), np.asarray(p.torso.stiffness)
    assert np.all(k1[:, 0] == 1234.0) and np.array_equal(k1[:, 1:], k0[:, 1:])
    with pytest.raises(jb.ConfigError, match="not a field"):
        _leaf_setter("torso.stifness", "test").check(params)
