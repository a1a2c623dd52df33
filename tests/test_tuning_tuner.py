"""The gradient tuner on a one-DOF case with a known optimum, checkpoint/resume,
and the divergence back-off (cheap: no brace model)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbrace.experiments.files import CheckpointMismatch
from tuning import losses
from tuning import params as P
from tuning.tuner import tune

K_T, C_T = 2758.34, 100.0  # torso spring and damper (N/m, N s/m)
M_D, C_D, K_STAR = 50.0, 500.0, 3500.0
DT, N, MOVE = 1e-3, 3000, 2.0


def _pic_one_dof(kd):
    """One-DOF PIC, perfect inner loop: M_d e'' + C_d e' + K_d e = F, F = K_T x + C_T x',
    x = x_d - e, x_d a -12 mm cubic over MOVE s. Returns the final error in % of 12 mm."""
    def step(c, k):
        e, ed = c
        s = jnp.clip(k * DT / MOVE, 0, 1)
        xd = -0.012 * (3 * s**2 - 2 * s**3)
        xd_dot = jnp.where(k * DT < MOVE, -0.012 * (6 * s - 6 * s**2) / MOVE, 0.0)
        f = K_T * (xd - e) + C_T * (xd_dot - ed)
        edd = (f - C_D * ed - kd * e) / M_D
        ed = ed + DT * edd
        return (e + DT * ed, ed), None
    (e, _), _ = jax.lax.scan(step, (0.0, 0.0), jnp.arange(N, dtype=jnp.float64))
    return jnp.abs(e) / 0.012 * 100


SPEC = P.Spec(("desired_stiffness",), (1,), np.array([500.0]), np.array([10000.0]))
TARGET = 100 * K_T / (K_T + K_STAR)  # the steady-state error of K_d = 3500 (44.07 %)


def _vg():
    def f(u):
        kd = P.to_physical(SPEC, u)[0]
        err = _pic_one_dof(kd)
        loss = (err - TARGET) ** 2
        return loss, dict(n_diverged=jnp.asarray(0.0), loss_per_patient=loss[None], final_error=err)
    return jax.jit(jax.value_and_grad(f, has_aux=True))


CFG = dict(optimizer="adam", learning_rate=0.05, clip_norm=1.0, max_iters=150, patience=20,
           rel_tol=1e-6, backoff=0.5)


def test_steady_state_formula_one_dof():
    assert float(_pic_one_dof(K_STAR)) == pytest.approx(TARGET, rel=1e-4)


def test_mis_set_gain_recovers_known_optimum():
    vg = _vg()
    u0 = P.to_unit(SPEC, np.array([1000.0]))  # mis-set K_d
    res = tune(vg, SPEC, np.asarray(u0), CFG, progress=False)
    assert res.best_x[0] == pytest.approx(K_STAR, rel=5e-3)
    assert res.history[0]["loss"] > 100 * res.best_loss


def test_checkpoint_resume_gives_identical_gains(tmp_path):
    vg = _vg()
    u0 = np.asarray(P.to_unit(SPEC, np.array([1000.0])))
    cfg = dict(CFG, max_iters=12)
    full = tune(vg, SPEC, u0, cfg, progress=False)
    ck = str(tmp_path / "ck.pkl")
    part = tune(vg, SPEC, u0, cfg, checkpoint=ck, progress=False, stop_after=5)  # "killed"
    assert len(part.history) == 5
    resumed = tune(vg, SPEC, u0, cfg, checkpoint=ck, progress=False, log_path=tmp_path / "log.csv")
    assert len(resumed.history) == 12
    np.testing.assert_array_equal(resumed.best_u, full.best_u)
    np.testing.assert_array_equal(resumed.state.u, full.state.u)
    assert [r["loss"] for r in resumed.history] == [r["loss"] for r in full.history]
    assert (tmp_path / "log.csv").read_text().count("\n") == 13


def test_resume_under_another_fingerprint_is_refused(tmp_path):
    vg = _vg()
    u0 = np.asarray(P.to_unit(SPEC, np.array([1000.0])))
    cfg = dict(CFG, max_iters=12)
    ck = str(tmp_path / "ck.pkl")
    tune(vg, SPEC, u0, cfg, checkpoint=ck, progress=False, stop_after=2, fingerprint="config A")
    with pytest.raises(CheckpointMismatch, match="without --resume"):
        tune(vg, SPEC, u0, cfg, checkpoint=ck, progress=False, fingerprint="config B")
    again = tune(vg, SPEC, u0, cfg, checkpoint=ck, progress=False, fingerprint="config A")
    assert len(again.history) == 12


def test_corrupt_checkpoint_is_set_aside_and_the_run_starts_over(tmp_path, capsys):
    vg = _vg()
    u0 = np.asarray(P.to_unit(SPEC, np.array([1000.0])))
    cfg = dict(CFG, max_iters=4)
    ck = tmp_path / "ck.pkl"
    tune(vg, SPEC, u0, cfg, checkpoint=str(ck), progress=False, stop_after=2)
    ck.write_bytes(ck.read_bytes()[:40])  # truncated, as by a kill during a non-atomic write
    res = tune(vg, SPEC, u0, cfg, checkpoint=str(ck), progress=False)
    assert len(res.history) == 4 and (tmp_path / "ck.pkl.corrupt").exists()
    assert "unreadable checkpoint" in capsys.readouterr().err


def test_divergence_backs_off_instead_of_crashing():
    # a quadratic with its minimum at 0.9 that "diverges" (NaN, status) above 0.6
    def vg(u):
        u = jnp.asarray(u)
        bad = u[0] > 0.6
        loss = jnp.where(bad, jnp.nan, (u[0] - 0.9) ** 2)
        return (loss, dict(n_diverged=bad.astype(float), loss_per_patient=loss[None])), \
            jnp.where(bad, jnp.nan, 2 * (u - 0.9))
    spec = P.Spec(("x",), (1,), np.zeros(1), np.ones(1))
    res = tune(vg, spec, np.array([0.2]), dict(CFG, learning_rate=0.2, max_iters=40, patience=50),
               progress=False)
    assert res.state.n_backoffs >= 1
    assert np.isfinite(res.best_loss) and res.best_x[0] <= 0.6
    assert res.best_x[0] > 0.5  # got close to the edge of the admissible region


def test_risk_measures():
    x = jnp.arange(10.0)
    assert float(losses.cvar(x, 0.9)) == 9.0
    assert float(losses.cvar(x, 0.8)) == 8.5
    from tuning.objective import risk_weights
    assert float(jnp.sum(jnp.sort(x) * risk_weights(10, "cvar", 0.8))) == 8.5
    assert float(jnp.sum(jnp.sort(x) * risk_weights(10, "mean"))) == pytest.approx(4.5)


def test_pareto_front():
    from tuning.pareto import nondominated, weight_sweep
    x = np.array([1.0, 2.0, 3.0, 2.5, 0.5])
    y = np.array([3.0, 2.0, 1.0, 2.5, 5.0])
    assert nondominated(x, y).tolist() == [4, 0, 1, 2]
    assert weight_sweep(x, y, [0.0, 1.0]) == [2, 4]


def _batch_vg(n_bad, nan=False):
    """Four patients, n_bad of them invalid (their penalty in the loss, no gradient)."""
    def vg(u):
        u = jnp.asarray(u)
        per = (u[0] - 0.7) ** 2 + jnp.arange(4.0) * 0.01
        scale = jnp.nan if nan else 1.0
        loss = (jnp.mean(per) + 1000.0 * n_bad / 4) * scale
        return (loss, dict(n_diverged=jnp.asarray(float(n_bad)), n_invalid=jnp.asarray(float(n_bad)),
                           loss_per_patient=per)), jnp.array([2 * (u[0] - 0.7)]) * scale
    return vg


def test_a_diverged_patient_in_a_batch_does_not_stall_the_tuner():
    res = tune(_batch_vg(1), SPEC, np.array([0.2]), dict(CFG, max_iters=40), progress=False)
    assert res.best_u[0] > 0.5 and res.state.n_backoffs == 0


@pytest.mark.parametrize("n_bad, nan", [(4, False), (0, True)], ids=["all diverged", "NaN everywhere"])
def test_no_valid_iteration_is_an_error_not_the_start_point(n_bad, nan):
    from tuning.tuner import TunerFailed
    with pytest.raises(TunerFailed, match="start point is not a result"):
        tune(_batch_vg(n_bad, nan), SPEC, np.array([0.2]), dict(CFG, max_iters=40), progress=False)
