"""The measurement boundary: sensor models, plants, and the controller seeing only measurements."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxbrace as jb

BASE = jb.Scenario(n_steps=2000, dt=1e-3, integrator="semi_implicit_euler")
REFERENCE = Path(__file__).with_name("data") / "pre_boundary_rollouts.npz"


@pytest.fixture(scope="module")
def params():
    p = jb.load_params()
    return p._replace(reference=p.reference._replace(move_duration=jnp.asarray(0.5)))


CASES = [("pic", "pic", None, "semi_implicit_euler"), ("npic_set1", "npic", "set1", "semi_implicit_euler"),
         ("npic_set2", "npic", "set2", "semi_implicit_euler"), ("idc", "idc", None, "semi_implicit_euler"),
         ("pic_force", "pic_force", None, "semi_implicit_euler"),
         pytest.param("npic_set1_rk4", "npic", "set1", "rk4", marks=pytest.mark.slow)]


@pytest.mark.parametrize("name,kind,gains,integrator", CASES)
def test_default_sensors_reproduce_the_pre_boundary_rollouts(params, name, kind, gains, integrator):
    """tests/data/pre_boundary_rollouts.npz: the rollouts of commit 4ff1866, where the
    controller evaluated the true torso itself (every 10th step; theta every 50th)."""
    ref = np.load(REFERENCE)
    gain_sets = jb.load_controller().gain_sets
    p = params if gains is None else params._replace(
        controller=jb.with_npic_gains(params.controller, gain_sets[gains]))
    sc = BASE._replace(controller=kind, integrator=integrator, n_steps=2000 if integrator != "rk4" else 500)
    traj = jb.simulate_trajectory(p, sc)
    np.testing.assert_array_equal(np.asarray(traj.status), ref[f"{name}/status"])
    for field, every in [("x", 10), ("force", 10), ("x_virtual", 10), ("theta_hat", 50)]:
        want = ref[f"{name}/{field}"]
        got = np.asarray(getattr(traj, field))[::every]
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * np.abs(want).max(), err_msg=field)


def _truths(n, seed=0):
    """n random Signals samples (the 'truth' a plant would report)."""
    rng = np.random.default_rng(seed)
    return [jb.Signals(*(jnp.asarray(rng.normal(size=18)) for _ in range(3))) for _ in range(n)]


_SENSE = jax.jit(jb.sense, static_argnums=(1,))  # compiled once per layout for the module


def _run_sensor(channel: jb.ChannelParams, layout: jb.SensorLayout, truths, seed=0):
    sensors = jb.ideal_sensors()._replace(wrench=channel)
    state = jb.sensor_init(layout, truths[0])
    out = []
    for k, truth in enumerate(truths):
        m, state = _SENSE(sensors, layout, state, truth, jb.sensor_noise(layout, seed, k))
        out.append(np.asarray(m.wrench))
    return np.stack(out)


def test_latency_delays_the_wrench_by_whole_periods():
    truths = _truths(12)
    got = _run_sensor(jb.ideal_channel(), jb.SensorLayout(latency=(0, 0, 3)), truths)
    w = np.stack([np.asarray(t.wrench) for t in truths])
    # (the low-pass at alpha = 1, out + 1 (x - out), is the identity to rounding)
    np.testing.assert_allclose(got[3:], w[:-3], rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(got[:3], np.broadcast_to(w[0], (3, 18)), rtol=1e-14, atol=1e-15)


def test_dropout_holds_the_last_value():
    truths = _truths(400)
    got = _run_sensor(jb.ideal_channel()._replace(dropout=jnp.asarray(0.3)), jb.SensorLayout(), truths)
    w = np.stack([np.asarray(t.wrench) for t in truths])
    fresh = np.all(np.isclose(got, w, rtol=1e-14, atol=1e-15), axis=1)
    held = np.all(np.isclose(got[1:], got[:-1], rtol=1e-14, atol=1e-15), axis=1)
    assert np.all(fresh[1:] | held)  # every sample is either new or the previous one held
    assert 0.2 < 1 - fresh.mean() < 0.4  # about 30 % lost


def test_bias_saturation_quantisation_and_filter():
    truths = _truths(50)
    w = np.stack([np.asarray(t.wrench) for t in truths])
    ch = jb.ideal_channel()
    np.testing.assert_allclose(_run_sensor(ch._replace(bias=jnp.full(18, 0.5)), jb.SensorLayout(), truths), w + 0.5)
    np.testing.assert_allclose(_run_sensor(ch._replace(saturation=jnp.full(18, 0.7)), jb.SensorLayout(), truths),
                               np.clip(w, -0.7, 0.7), rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(_run_sensor(ch._replace(quantum=jnp.full(18, 0.25)), jb.SensorLayout(), truths),
                               np.round(w / 0.25) * 0.25, rtol=1e-14, atol=1e-15)
    alpha = 0.2
    got = _run_sensor(ch._replace(filter_alpha=jnp.asarray(alpha)), jb.SensorLayout(), truths)
    want, f = [], w[0]
    for x in w:
        f = f + alpha * (x - f)
        want.append(f)
    np.testing.assert_allclose(got, np.stack(want), rtol=1e-12)
    # noise: zero mean, the configured std, reproducible from the seed
    noisy = _run_sensor(ch._replace(noise_std=jnp.full(18, 2.0)), jb.SensorLayout(), truths)
    assert abs(np.std(noisy - w) - 2.0) < 0.15
    np.testing.assert_array_equal(noisy, _run_sensor(ch._replace(noise_std=jnp.full(18, 2.0)), jb.SensorLayout(), truths))
    # the quantiser passes gradients straight through
    g = jax.grad(lambda x: jb.sense(jb.ideal_sensors()._replace(wrench=ch._replace(quantum=jnp.full(18, 0.25))),
                                    jb.SensorLayout(), jb.sensor_init(jb.SensorLayout(), truths[0]),
                                    truths[0]._replace(wrench=x), jb.sensor_noise(jb.SensorLayout(), 0, 0))[0].wrench.sum())(truths[1].wrench)
    np.testing.assert_allclose(g, np.ones(18))


def test_measured_force_and_rls_follow_the_plant_not_the_controller(params):
    """Same controller, same controller model (with a wrong torso mass, twice the plant's); two plants
    whose torsos differ. The measured force is the plant's torso wrench at the plant's state,
    and the final position and the RLS estimates differ between the plants."""
    sc = BASE._replace(controller="npic", n_steps=2000, record_full=True)
    model = jb.perfect_model(params.brace)._replace(torso_mass=2.0 * params.torso.mass)
    p = params._replace(model=model, controller=jb.with_npic_gains(params.controller,
                                                                   jb.load_controller().gain_sets["set1"]))
    runs = []
    for k_t in (2000.0, 3500.0):
        torso = params.torso._replace(stiffness=params.torso.stiffness.at[:, 0].set(k_t))
        traj, m = jb.simulate(p._replace(torso=torso), sc)
        assert int(m.status) == jb.STATUS_OK
        q, qd = np.asarray(traj.full[0]), np.asarray(traj.full[1])
        qdd_prev = np.diff(qd, axis=0, prepend=0 * qd[:1]) / sc.dt
        truth = jax.vmap(jb.torso_wrench, in_axes=(None, 0, 0, 0))(torso, q, qd, qdd_prev)
        np.testing.assert_allclose(np.asarray(traj.force), np.asarray(truth)[:, list(jb.X_INDICES)],
                                   rtol=1e-9, atol=1e-9)
        runs.append((traj, m))
    (t1, m1), (t2, m2) = runs
    # a stiffer torso: a larger final force, a smaller move
    assert np.all(np.abs(np.asarray(m2.final_force)) > np.abs(np.asarray(m1.final_force)) + 1.0)
    assert np.all(np.abs(np.asarray(t2.x[-1])) < np.abs(np.asarray(t1.x[-1])) - 5e-4)
    # the RLS runs on the plant's force: its estimates' history differs between the plants
    # (their final K^ both approach K_d, the impedance the admittance filter imposes)
    assert np.all(np.abs(np.asarray(m2.mass_mpe) - np.asarray(m1.mass_mpe)) > 1.0)


def test_fe_torso_closed_loop_runs_and_measures_the_pads():
    """A short PIC run (NPIC with zero gains, the compiled step of the MuJoCo test) around
    the FE torso (coarse mesh, 0.15 s): stable, every ring moves, and the measured x force
    of each ring is minus the sum of its pads' x contact forces."""
    twin = pytest.importorskip("jaxbrace.twin")
    from jaxbrace.twin import fe_torso

    base = jb.load_params()
    brace = twin.massless_limbs(base.brace)
    dt, n = 1e-3, 150
    plant = jb.FEPlant(brace, dt, shape=fe_torso.TorsoShape(n_cross=2, n_height=4))
    params = base._replace(brace=brace, controller=jb.with_npic_gains(base.controller, 0.0),
                           reference=jb.make_reference(move_duration=0.15))
    sc = jb.Scenario(controller="npic", n_steps=n, dt=dt)
    run = jb.run_closed_loop(plant, jb.make_controller(params, sc), n, params.sensors, sc.sensors, params.seed)
    tr = run.trajectory
    assert int(tr.status[-1]) == jb.STATUS_OK
    assert np.all(np.asarray(tr.x[-1]) < -1e-3)  # every ring moved towards -x
    pads_x = run.extras["pad_force"].reshape(n, 3, 6, 3).sum(axis=2)[..., 0]
    np.testing.assert_allclose(np.asarray(tr.force), -pads_x, rtol=1e-12, atol=1e-12)


def test_the_rollout_does_not_depend_on_its_noise_block(params, rollout_at_noise_block):
    """simulate draws the sensors' noise in blocks of periods (`_simulate.NOISE_BLOCK_MAX`, a
    speed setting): with every channel noisy and dropping out, a rollout drawn one period
    at a time and one drawn in a single block give the same trajectory. To round-off: under
    XLA's default compiler settings (the command line's) bit for bit (every results/ number
    unchanged from blocks of 100 to 500, 2026-12-21), under the test suite's (older emitter,
    -O0) the block may move the last bits (NPIC, 300 steps, blocks of 300 against 100: 4931
    of its numbers, by up to 7e-10 absolute). Draws that depended on the block would move
    the trajectory by the noise itself (2e-4 on the pose)."""
    from jaxbrace import _simulate

    noisy = jb.ideal_channel()._replace(noise_std=jnp.full(18, 2e-4), dropout=jnp.asarray(0.1))
    p = params._replace(sensors=jb.SensorParams(noisy, noisy, noisy._replace(noise_std=jnp.full(18, 0.5))))
    sc = BASE._replace(controller="pic", n_steps=24, sensors=jb.SensorLayout(exact_state=False))
    trajectories = []
    for most in (1, 24):  # 24 blocks of one period; one block of 24
        trajectories.append(rollout_at_noise_block(p, sc, most))
        assert _simulate._noise_block(sc.n_steps) == most
    assert np.any(np.asarray(trajectories[0].force) != 0.0)
    for a, b in zip(*(jax.tree.leaves(t) for t in trajectories)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-12)
    # a checkpointed rollout keeps blocks of at most NOISE_BLOCK_MAX_REMAT (its gradients sum per block)
    assert _simulate._noise_block(4000, remat=True) == _simulate.NOISE_BLOCK_MAX_REMAT == 100


def test_block_drawn_sensor_noise_equals_per_period_draws():
    """simulate draws a block of periods' noise at once (vmap); it must be the numbers
    that one call per period gives (run_closed_loop), bit for bit."""
    layout = jb.SensorLayout(exact_state=False)
    ks = jnp.arange(37, 37 + 50)
    block = jax.jit(jax.vmap(lambda k: jb.sensor_noise(layout, 5, k)))(ks)
    for i in (0, 17, 49):
        one = jb.sensor_noise(layout, 5, ks[i])
        np.testing.assert_array_equal(block.normal[i], one.normal)
        np.testing.assert_array_equal(block.uniform[i], one.uniform)
    exact = jb.sensor_noise(jb.SensorLayout(), 5, 3)  # pose and velocity pass through: no draws
    assert not np.any(exact.normal[:2]) and np.any(exact.normal[2])
