"""Status flags, the safety monitor and injected faults (one vmapped batch of fault cases,
one compile): each fault is detected, the monitor stops the move and releases, and the
patient's pad pressure stays under the limit; with no monitor the results do not move."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxbrace as jb

N_STEPS, MOVE, ONSET = 1000, 0.6, 0.4  # a faster move than the paper's 2 s, so short runs load the torso
X = np.asarray(jb.X_INDICES)


@pytest.fixture(scope="module")
def setup():
    s = jb.load_setup(controller="npic")
    p = s.params._replace(controller=jb.with_npic_gains(s.params.controller, s.controller.gain_sets["set1"]),
                          reference=jb.make_reference(s.params.reference.displacement, MOVE))
    return p, s.scenario._replace(n_steps=N_STEPS)


def _cases(p):
    """name -> (SafetyParams, Faults): the fault table of the issue, plus limits."""
    saf = jb.default_safety(p.brace, p.reference)
    nf, on = jb.no_faults(), jnp.asarray(ONSET)
    one = jnp.zeros(18).at[0].set(1.0)
    return {
        "none": (saf, nf),
        "report only, 20 kPa": (jb.default_safety(p.brace, p.reference, max_pressure_kpa=20.0, monitor=False), nf),
        "pressure 20 kPa": (jb.default_safety(p.brace, p.reference, max_pressure_kpa=20.0), nf),
        "force 30 N": (saf._replace(max_force=jnp.full(18, 30.0)), nf),
        "dropout": (saf, nf._replace(wrench_dropout_onset=on)),
        "stuck": (saf, nf._replace(wrench_stuck_onset=on)),
        "bias 80 N": (saf, nf._replace(wrench_bias_onset=on, wrench_bias=jnp.zeros(18).at[X].set(80.0))),
        "actuator zero": (saf, nf._replace(actuator_onset=on, actuator_mask=one)),
        "actuator stuck": (saf, nf._replace(actuator_onset=on, actuator_mask=one, actuator_stuck=jnp.asarray(1.0))),
        "latency spike": (saf, nf._replace(latency_onset=on, latency_duration=jnp.asarray(0.05))),
    }


@pytest.fixture(scope="module")
def runs(setup):
    p, sc = setup
    cases = _cases(p)
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)
    saf = stack([c[0] for c in cases.values()])
    flt = stack([c[1] for c in cases.values()])
    fn = jax.jit(jax.vmap(lambda s, f: jb.simulate(p._replace(safety=s, faults=f), sc), (0, 0)))
    traj, m = jax.device_get(fn(saf, flt))
    return {name: (jax.tree.map(lambda a: a[i], traj), jax.tree.map(lambda a: a[i], m))
            for i, name in enumerate(cases)}, None


@pytest.mark.slow
def test_monitor_without_trigger_changes_nothing(setup, runs):
    p, sc = setup
    bare, bare_m = jax.device_get(jb.simulate(p, sc))
    cases = runs[0]
    for name in ("none", "report only, 20 kPa"):  # vmapped vs not: equal to round-off
        traj, m = cases[name]
        np.testing.assert_allclose(traj.x, bare.x, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(traj.force, bare.force, rtol=1e-9, atol=1e-12)
        assert int(m.status) == int(bare_m.status) == jb.STATUS_OK


def _first(traj, flag):
    hit = np.flatnonzero(np.asarray(traj.flags) & flag)
    return hit[0] * 1e-3 if hit.size else None


def test_monitor_without_trigger_stops_nothing(runs):
    cases = runs[0]
    none, report = cases["none"][0], cases["report only, 20 kPa"][0]
    np.testing.assert_array_equal(none.x, report.x)  # reporting changes no force
    assert int(cases["none"][1].status) == jb.STATUS_OK
    assert not cases["none"][1].status_flags & jb.FLAG_SAFETY_STOP
    # a lower limit with the monitor off: flagged, not acted on, status unchanged
    assert cases["report only, 20 kPa"][1].status_flags & jb.FLAG_PRESSURE_LIMIT
    assert not cases["report only, 20 kPa"][1].status_flags & jb.FLAG_SAFETY_STOP


def test_pressure_limit_stops_and_releases(runs):
    traj, m = runs[0]["pressure 20 kPa"]
    t_stop = _first(traj, jb.FLAG_SAFETY_STOP)
    assert t_stop is not None and m.status_flags & jb.FLAG_PRESSURE_LIMIT
    k = int(round(t_stop * 1e3))
    p = np.asarray(traj.pressure_kpa)
    assert p[k] == pytest.approx(20.0, rel=0.05)  # stopped at the limit ...
    assert p[-1] < 0.5 * p[k]  # ... and released (the brace stops pushing)
    assert np.max(p) < 22.0


def test_force_saturation_reported(runs):
    traj, m = runs[0]["force 30 N"]
    assert m.status_flags & jb.FLAG_SATURATED
    assert float(np.max(traj.tau_abs_max)) <= 30.0 + 1e-12


@pytest.mark.parametrize("name, cause", [("dropout", jb.FLAG_SENSOR_FAULT), ("stuck", jb.FLAG_SENSOR_FAULT),
                                         ("bias 80 N", jb.FLAG_PRESSURE_LIMIT | jb.FLAG_SENSOR_FAULT),
                                         ("actuator zero", jb.FLAG_STROKE_LIMIT | jb.FLAG_TRACKING_FAULT),
                                         ("latency spike", jb.FLAG_SENSOR_FAULT)])
def test_fault_detected_stopped_pressure_under_limit(runs, name, cause):
    traj, m = runs[0][name]
    t_stop = _first(traj, jb.FLAG_SAFETY_STOP)
    assert t_stop is not None and ONSET <= t_stop < ONSET + 0.2, (name, t_stop)
    k = int(round(t_stop * 1e3))
    assert np.asarray(traj.flags)[k] & cause, (name, jb.flag_names(np.asarray(traj.flags)[k]))
    assert float(np.max(traj.pressure_kpa)) < jb.DEFAULT_MAX_PRESSURE_KPA
    assert int(m.status) != jb.STATUS_DIVERGED


def test_stuck_actuator_not_caught_early_but_pressure_under_limit(runs):
    """A leg stuck at its last force is close to what the move needs: within 0.6 s of the
    onset neither the stroke nor the tracking check fires (a 3 s run catches it, by the
    stroke, 0.8 s after the onset; results/reliability.md), and the pressure stays low."""
    traj, m = runs[0]["actuator stuck"]
    assert _first(traj, jb.FLAG_SAFETY_STOP) is None
    assert float(np.max(traj.pressure_kpa)) < jb.DEFAULT_MAX_PRESSURE_KPA
    assert int(m.status) == jb.STATUS_OK


def test_run_flags_estimator_and_nonfinite():
    """compute_metrics' own checks on a hand-made trajectory: estimates <= 0 after the
    warm-up, trace(P) pinned, a non-finite metric (a zero move)."""
    n = 1000
    t = np.arange(n) * 1e-3
    theta = np.tile([50.0, 500.0, 3500.0], (n, 3, 1))
    theta[700:, 1, 1] = -5.0  # C^ of ring C leaves the physical region
    flags = np.where(t > 0.2, jb.FLAG_ESTIMATOR_PINNED, 0)
    z3 = np.zeros((n, 3))
    traj = jb.Trajectory(t=t, x=z3, x_desired=z3 - 0.012, x_virtual=z3, force=z3 + 10.0, theta_hat=theta,
                         tau_abs_max=np.zeros(n), stroke_abs_max=np.zeros(n), status=np.zeros(n, int),
                         flags=flags, pressure_kpa=np.zeros(n))
    ctrl = jb.load_setup().params.controller
    compute_metrics = jax.jit(jb.compute_metrics)  # eagerly, ~60 operations one by one
    m = compute_metrics(jax.tree.map(jnp.asarray, traj), ctrl, jnp.full(3, -0.012))
    assert jb.flag_names(m.status_flags) == ("estimator unphysical", "estimator covariance pinned")
    assert bool(jb.is_valid(m)) and int(m.status) == jb.STATUS_OK
    m0 = compute_metrics(jax.tree.map(jnp.asarray, traj), ctrl, jnp.zeros(3))  # zero move: inf error
    assert m0.status_flags & jb.FLAG_NONFINITE_METRIC and not bool(jb.is_valid(m0))


def test_safety_config_validated(tmp_path):
    bad = tmp_path / "safety.toml"
    bad.write_text("[limits]\nmax_presure_kpa = 90\n")
    with pytest.raises(jb.ConfigError, match="did you mean 'max_pressure_kpa'"):
        jb.load_safety(bad)
    bad.write_text("[limits]\nmax_pressure_kpa = -1\n")
    with pytest.raises(jb.ConfigError, match=r"\[limits\].max_pressure_kpa"):
        jb.load_safety(bad)
    bad.write_text("[monitor]\nenabled = 1\n")
    with pytest.raises(jb.ConfigError, match="true or false"):
        jb.load_safety(bad)
    assert jb.load_safety(None) is None  # the packaged file: monitor off, 112 kPa
    on = tmp_path / "on.toml"
    on.write_text("[monitor]\nenabled = true\nmax_tracking_error_mm = 5\n")
    s = jb.load_safety(on)
    assert float(s.monitor) == 1.0 and float(s.max_tracking_error) == pytest.approx(0.005)


@pytest.mark.slow
def test_run_closed_loop_runs_the_same_monitor_and_faults(setup):
    """The monitor and faults of `simulate` around an external plant (the JAX plant, period
    by period): the same stop, the same records to round-off."""
    p, sc = setup
    n = 500
    saf = jb.default_safety(p.brace, p.reference)
    flt = jb.no_faults()._replace(wrench_dropout_onset=jnp.asarray(0.3))
    q = p._replace(safety=saf, faults=flt)
    traj, _ = jb.simulate(q, sc._replace(n_steps=n))
    plant = jb.JaxPlant(p.brace, p.torso, sc.dt, sc.integrator, q0=p.reference.initial_offset)
    run = jb.run_closed_loop(plant, jb.make_controller(q, sc), n, p.sensors, sc.sensors, p.seed,
                             safety=saf, faults=flt)
    np.testing.assert_array_equal(np.asarray(run.trajectory.flags), np.asarray(traj.flags))
    np.testing.assert_allclose(np.asarray(run.trajectory.x), np.asarray(traj.x), rtol=1e-9, atol=1e-12)
    assert _first(run.trajectory, jb.FLAG_SAFETY_STOP) is not None


def test_combine_flags_is_the_bitwise_or_even_on_a_sharded_batch():
    """The OR of the flags over a patient batch split across the devices (robust tuning)
    compiles and equals numpy's (a reduce with a custom OR cannot be partitioned)."""
    rng = np.random.default_rng(3)
    flags = rng.integers(0, 2 * max(jb.FLAG_NAMES), size=(4, 30))
    sharded = jb.shard_batch(jnp.asarray(flags, dtype=jnp.int64))
    got = jax.jit(lambda f: jb.combine_flags(jax.vmap(jb.combine_flags)(f)))(sharded)
    assert int(got) == int(np.bitwise_or.reduce(flags, axis=None))
