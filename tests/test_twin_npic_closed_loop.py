"""PIC / NPIC in JAX with the MuJoCo twin as the plant, against our own plant."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxbrace as jb

twin = pytest.importorskip("jaxbrace.twin")


@pytest.mark.parametrize("gains", ["set1"])
def test_npic_closed_loop_on_mujoco_matches_our_plant(gains):
    # Massless legs and no torso mass: the two plants are then the same equations.
    brace = twin.massless_limbs(jb.load_config())
    torso = jb.load_torso()._replace(mass=jnp.zeros((3, 6)))
    cc = jb.load_controller()
    k = cc.gain_sets[gains]
    params = jb.SimParams(brace, torso, jb.with_npic_gains(cc.params, k),
                          jb.make_reference(move_duration=0.5), jnp.asarray(0, dtype=jnp.uint32))
    scenario = jb.Scenario(controller="npic", n_steps=1000, dt=1e-3, integrator="rk4", record_full=True)
    traj, metrics = jb.simulate(params, scenario)
    assert int(metrics.status) == jb.STATUS_OK
    init, policy = jb.make_policy(params, scenario)
    states, taus, final = twin.mujoco_closed_loop(
        brace, torso, policy, jb.State(jnp.zeros(18), jnp.zeros(18)), scenario.n_steps, scenario.dt,
        torso_mass=False, policy_state=init)
    q_ours, tau_ours = np.asarray(traj.full[0]), np.asarray(traj.full[3])
    # the ring x positions moved by ~6 mm; both plants agree to well below a micrometre
    assert np.abs(q_ours[:, 0]).max() > 5e-3
    np.testing.assert_allclose(np.asarray(states.q[:-1]), q_ours, atol=1e-9)
    np.testing.assert_allclose(np.asarray(taus), tau_ours, atol=1e-6)
    np.testing.assert_allclose(np.asarray(final.rls.theta), np.asarray(traj.theta_hat[-1]), rtol=1e-6)
