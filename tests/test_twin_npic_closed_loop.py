"""PIC / NPIC in JAX with the MuJoCo twin as the plant, against our own plant: the same
controller code path (`jb.run_closed_loop` around `jb.MujocoPlant`, `jb.simulate`)."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxbrace as jb

twin = pytest.importorskip("jaxbrace.twin")


@pytest.mark.parametrize("gains", ["set1"])
def test_npic_closed_loop_on_mujoco_matches_our_plant(gains):
    # Massless legs and no torso mass: the two plants are then the same equations.
    brace = twin.massless_limbs(jb.load_config())
    base = jb.load_params()
    torso = base.torso._replace(mass=jnp.zeros((3, 6)))
    k = jb.load_controller().gain_sets[gains]
    params = base._replace(brace=brace, torso=torso, controller=jb.with_npic_gains(base.controller, k),
                           reference=jb.make_reference(move_duration=0.25))
    scenario = jb.Scenario(controller="npic", n_steps=400, dt=1e-3, integrator="rk4", record_full=True)
    traj, metrics = jb.simulate(params, scenario)
    assert int(metrics.status) == jb.STATUS_OK
    plant = jb.MujocoPlant(brace, torso, scenario.dt, torso_mass=False)
    run = jb.run_closed_loop(plant, jb.make_controller(params, scenario), scenario.n_steps,
                             params.sensors, scenario.sensors, params.seed)
    q_ours, tau_ours = np.asarray(traj.full[0]), np.asarray(traj.full[3])
    q_mj, tau_mj = run.trajectory.full[0], run.trajectory.full[3]
    # the ring x positions moved by ~6 mm; both plants agree to well below a micrometre
    assert np.abs(q_ours[:, 0]).max() > 5e-3
    np.testing.assert_allclose(q_mj, q_ours, atol=1e-9)
    np.testing.assert_allclose(tau_mj, tau_ours, atol=1e-6)
    np.testing.assert_allclose(run.trajectory.theta_hat[-1], np.asarray(traj.theta_hat[-1]), rtol=1e-6)
    assert int(run.trajectory.status[-1]) == jb.STATUS_OK
