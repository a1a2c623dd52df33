"""PIC / NPIC in JAX with the MuJoCo twin as the plant, against our own plant: the same
controller code path (`jb.run_closed_loop` around `jb.MujocoPlant`, `jb.simulate`)."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxbrace as jb

twin = pytest.importorskip("jaxbrace.twin")


@pytest.fixture(scope="module")
def setup():
    # Massless legs and no torso mass: the two plants are then the same equations.
    brace = twin.massless_limbs(jb.load_config())
    base = jb.load_params()
    torso = base.torso._replace(mass=jnp.zeros((3, 6)))
    k = jb.load_controller().gain_sets["set1"]
    params = base._replace(brace=brace, torso=torso, controller=jb.with_npic_gains(base.controller, k),
                           reference=jb.make_reference(move_duration=0.25))
    scenario = jb.Scenario(controller="npic", n_steps=400, dt=1e-3, integrator="rk4", record_full=True)
    return params, scenario


def _mujoco_run(params, scenario, n_steps, wrap=lambda plant: plant):
    plant = jb.MujocoPlant(params.brace, params.torso, scenario.dt, torso_mass=False)
    return jb.run_closed_loop(wrap(plant), jb.make_controller(params, scenario), n_steps, params.sensors,
                              scenario.sensors, params.seed)


def test_npic_closed_loop_on_mujoco_matches_our_plant(setup):
    params, scenario = setup
    traj, metrics = jb.simulate(params, scenario)
    assert int(metrics.status) == jb.STATUS_OK
    run = _mujoco_run(params, scenario, scenario.n_steps)
    q_ours, tau_ours = np.asarray(traj.full[0]), np.asarray(traj.full[3])
    q_mj, tau_mj = run.trajectory.full[0], run.trajectory.full[3]
    # the ring x positions moved by ~6 mm; both plants agree to well below a micrometre
    assert np.abs(q_ours[:, 0]).max() > 5e-3
    np.testing.assert_allclose(q_mj, q_ours, atol=1e-9)
    np.testing.assert_allclose(tau_mj, tau_ours, atol=1e-6)
    np.testing.assert_allclose(run.trajectory.theta_hat[-1], np.asarray(traj.theta_hat[-1]), rtol=1e-6)
    # the records that the status bookkeeping writes, step by step
    np.testing.assert_array_equal(run.trajectory.status, np.asarray(traj.status))
    np.testing.assert_array_equal(run.trajectory.flags, np.asarray(traj.flags))
    for name in ("tau_abs_max", "stroke_abs_max", "pressure_kpa", "x", "x_desired", "force"):
        np.testing.assert_allclose(getattr(run.trajectory, name), np.asarray(getattr(traj, name)),
                                   rtol=1e-6, atol=1e-9, err_msg=name)
    np.testing.assert_array_equal(run.trajectory.t, np.arange(scenario.n_steps) * scenario.dt)
    assert int(run.trajectory.status[-1]) == jb.STATUS_OK


class _FailingPlant:
    """A plant that fails from its `at`-th step on: raises FloatingPointError, or returns an
    absurd pose (10 m off)."""

    def __init__(self, plant, at, how):
        self.plant, self.at, self.how, self.steps = plant, at, how, 0
        self.brace, self.dt = plant.brace, plant.dt

    def init(self):
        return self.plant.init()

    def step(self, state, tau):
        self.steps += 1
        if self.steps >= self.at and self.how == "raise":
            raise FloatingPointError("the plant diverged")
        state, truth = self.plant.step(state, tau)
        return state, (truth._replace(q=truth.q + 10.0) if self.steps >= self.at else truth)


@pytest.mark.parametrize("how", ["raise", "absurd"])
def test_a_failing_plant_ends_the_run_as_diverged(setup, how):
    """The step that fails is the last one run: its row (the state before it) reads
    STATUS_DIVERGED and FLAG_DIVERGED, the rows after it repeat it (their times run on)."""
    params, scenario = setup
    n, fail = 60, 25  # the 25th plant step, row 24
    good = _mujoco_run(params, scenario, n).trajectory
    run = _mujoco_run(params, scenario, n, lambda plant: _FailingPlant(plant, fail, how))
    tr = run.trajectory
    row = fail - 1
    assert np.all(tr.status[:row] == jb.STATUS_OK) and np.all(tr.status[row:] == jb.STATUS_DIVERGED)
    assert np.all(tr.flags[row:] & jb.FLAG_DIVERGED) and not np.any(tr.flags[:row] & jb.FLAG_DIVERGED)
    for a, b in zip(tr.full, good.full):  # the records up to the failing step are the good run's
        np.testing.assert_array_equal(a[:row + 1], b[:row + 1])
        np.testing.assert_array_equal(a[row:], np.broadcast_to(a[row], a[row:].shape))
    np.testing.assert_array_equal(tr.t, np.arange(n) * scenario.dt)


@pytest.mark.parametrize("n_steps", [0, -3, 2.5, True])
def test_run_closed_loop_rejects_a_non_positive_or_non_integer_horizon(setup, n_steps):
    params, scenario = setup
    with pytest.raises(ValueError, match="n_steps must be a positive integer"):
        _mujoco_run(params, scenario, n_steps)
