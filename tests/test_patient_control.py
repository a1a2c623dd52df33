"""Per-patient control: PIC with a force feedforward of the identified torso, and its
adaptive version (torso-side RLS during the move)."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxbrace as jb

TOL_MM = 0.48  # 4 % of the 12 mm move


@pytest.fixture(scope="module")
def setup():
    params, scenario, _ = jb.load_setup()
    true = jnp.stack([params.torso.mass[:, 0], params.torso.damping[:, 0], params.torso.stiffness[:, 0]], -1)
    return params, scenario, true


def _adaptive(params, start, p0=(1e-3, 1e-1, 1e4)):
    rls = jb.RLSParams(jnp.asarray(1.0), start, jnp.tile(jnp.asarray(p0), (3, 1)), jnp.full(3, 1e300))
    return params.controller._replace(feedforward_rls=rls)


def test_feedforward_reaches_the_corrective_position_on_the_nominal_patient(setup):
    params, scenario, true = setup
    c = params.controller._replace(feedforward=true)
    traj, m = jb.simulate(params._replace(controller=c), scenario._replace(controller="pic_feedforward",
                                                                             n_steps=2500))
    err_mm = 1e3 * np.abs(np.asarray(traj.x_desired[-1] - traj.x[-1]))
    assert np.all(err_mm < TOL_MM), err_mm
    assert int(m.status) == jb.STATUS_OK
    # the steady state is e = (K_T - K^) x_d / (K_T + K_d): here K^ = K_T


@pytest.mark.slow
def test_feedforward_rest_point_follows_the_stiffness_error(setup):
    """e = (K_T - K^) x_d / (K_T + K_d) at rest, the law the feedforward's docstring states."""
    params, scenario, true = setup
    k_hat = true.at[:, 2].multiply(0.8)
    c = params.controller._replace(feedforward=k_hat)
    traj, _ = jb.simulate(params._replace(controller=c), scenario._replace(controller="pic_feedforward",
                                                                             n_steps=4000))
    kt, kd = true[:, 2], params.controller.desired_stiffness
    expect = (kt - k_hat[:, 2]) * (-0.012) / (kt + kd)
    np.testing.assert_allclose(traj.x_desired[-1] - traj.x[-1], expect, rtol=2e-3)


@pytest.mark.slow
def test_adaptive_feedforward_converges_from_a_wrong_start(setup):
    params, scenario, true = setup
    c = _adaptive(params, true * jnp.array([2.0, 0.5, 1.3]))
    traj, m = jb.simulate(params._replace(controller=c), scenario._replace(controller="pic_adaptive",
                                                                             n_steps=2500))
    err_mm = 1e3 * np.abs(np.asarray(traj.x_desired[-1] - traj.x[-1]))
    assert np.all(err_mm < TOL_MM), err_mm


@pytest.mark.slow
def test_adaptive_stability_condition_is_k_d_plus_k_t_positive(setup):
    """Stable while K_d + K_T > 0 (here K_d = -2000, K_T = 2758), unstable once K_d + K_T < 0."""
    params, scenario, true = setup
    c = _adaptive(params, true * jnp.array([1.0, 1.0, 1.3]))
    sc = scenario._replace(controller="pic_adaptive", n_steps=2500)
    for kd, stable in ((-2000.0, True), (-4000.0, False)):
        ck = c._replace(desired_stiffness=jnp.full(3, kd))
        traj, m = jb.simulate(params._replace(controller=ck), sc)
        err = np.abs(np.asarray(traj.x_desired[-1] - traj.x[-1]))
        if stable:
            assert int(m.status) != jb.STATUS_DIVERGED and np.all(err < 1e-3), err
        else:
            assert int(m.status) == jb.STATUS_DIVERGED or np.any(err > 0.01), err


@pytest.mark.slow
def test_pic_feedforward_with_zero_feedforward_is_pic_bit_for_bit(setup):
    params, scenario, _ = setup
    sc = scenario._replace(n_steps=300)
    a, _ = jb.simulate(params, sc._replace(controller="pic"))
    c = params.controller._replace(feedforward=jnp.zeros((3, 3)))
    b, _ = jb.simulate(params._replace(controller=c), sc._replace(controller="pic_feedforward"))
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.force, b.force)


def test_feedforward_kinds_need_their_parameters(setup):
    params, scenario, _ = setup
    with pytest.raises(ValueError, match="feedforward"):
        jb.simulate(params, scenario._replace(controller="pic_feedforward", n_steps=5))
    with pytest.raises(ValueError, match="feedforward_rls"):
        jb.simulate(params, scenario._replace(controller="pic_adaptive", n_steps=5))


@pytest.mark.slow  # ~4 min on 2 cores (compiles dominate)
def test_patient_quick_command_runs(tmp_path):
    import json

    from jaxbrace.experiments.cli import main

    assert main(["patient", "--quick", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "patient" / "summary.json").read_text())
    for method in ("least_squares", "eq40", "output_error", "rls"):
        assert summary["identification"][method]["k_rel_err_median"] >= 0
        assert summary["identification"][method]["k_rel_err_p95"] >= 0
    assert 0 <= summary["control"]["ff_identified"]["fraction_meeting"] <= 1
    assert (tmp_path / "patient" / "REPORT.md").exists()


def test_patient_report_without_a_summary_is_one_line(tmp_path, capsys):
    from jaxbrace.experiments.cli import main

    assert main(["patient", "report", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "patient all" in err[0]
