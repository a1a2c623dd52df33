"""Tuning on the full brace model (short horizons): gradients in both modes against
finite differences, the re-wrapped rollout against the core's, and a patient batch with
one diverging patient."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxbrace as jb
from tuning import config as C
from tuning import losses, monte_carlo
from tuning import objective as O
from tuning import params as P

N_STEPS = 200


@pytest.fixture(scope="module")
def setup():
    cfg = C.load()
    base = jb.load_params()
    spec = P.make_spec(base.controller, P.DEFAULT_SPEC, cfg["ranges"])
    return cfg, base, spec


@pytest.fixture(scope="module")
def nominal_objective(setup):
    cfg, base, spec = setup
    sc = C.scenario(cfg, "npic", n_steps=N_STEPS)
    f = O.make_objective(base, sc, spec, cfg)
    u0 = P.to_unit(spec, P.get(spec, base.controller))
    return f, u0, sc


@pytest.mark.slow
def test_fwd_mode_gradient_equals_rev_mode(setup, nominal_objective):
    cfg, base, spec = setup
    f, u0, sc = nominal_objective
    (l_rev, _), g_rev = O.value_and_grad(f, "rev")(u0)
    with pytest.raises(ValueError, match="remat=False"):  # f is prepared for reverse mode only
        O.value_and_grad(f, "fwd")
    f_fwd = O.make_objective(base, sc, spec, cfg, remat=False)
    (l_fwd, _), g_fwd = O.value_and_grad(f_fwd, "fwd")(u0)
    np.testing.assert_allclose(float(l_rev), float(l_fwd), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(g_fwd), np.asarray(g_rev), rtol=1e-8, atol=1e-10)


@pytest.mark.slow  # 28-44 s on 2 cores, three closed-loop compiles (the reverse mode one ~15 s)
def test_rev_gradient_matches_finite_differences(setup, nominal_objective):
    cfg, base, spec = setup
    f, u0, sc = nominal_objective
    (l_rev, aux), g_rev = O.value_and_grad(f, "rev")(u0)
    assert float(aux["n_diverged"]) == 0
    loss = jax.jit(lambda u: f(u)[0])
    h = 1e-5
    for i in (0, 4, 8):  # K1, K2, K3 of rings B, C, D
        e = jnp.zeros(9).at[i].set(h)
        fd = (loss(u0 + e) - loss(u0 - e)) / (2 * h)
        np.testing.assert_allclose(float(g_rev[i]), float(fd), rtol=1e-5, atol=1e-7)
    # the checkpointed rollout gives the core's trajectory (same loss)
    traj = jb.simulate_trajectory(base, sc)
    ref = losses.total(losses.loss_terms(traj, base, sc, cfg["limits"]["pressure_kpa"]), cfg["loss"])
    np.testing.assert_allclose(float(l_rev), float(ref), rtol=1e-12)


@pytest.mark.slow  # 24 s on 2 cores (a batch compile); the default suite keeps a diverging run (test_closed_loop) and status counts (test_streaming)
def test_batch_with_a_diverging_patient_keeps_statistics_finite(setup):
    cfg, base, _ = setup
    sc = C.scenario(cfg, "npic", n_steps=300)
    ev = O.BatchEvaluator(sc, cfg, chunk=4)
    torsos = monte_carlo.sample_torsos(base.torso, 4, cfg)
    # patient 2: a (non-physical) negative x stiffness beyond K_d makes the loop unstable
    torsos = torsos._replace(stiffness=torsos.stiffness.at[2, :, 0].set(-1e5))
    (loss, terms, m), s = monte_carlo.run(ev, base, torsos)
    assert s["status_counts"]["diverged"] == 1 and s["diverged_patients"] == [2]
    assert s["loss"]["n"] == 3
    for group in ("terms", "metrics"):
        for name, st in s[group].items():
            assert np.all(np.isfinite(st["mean"])) and np.all(np.isfinite(st["p95"])), name
    assert np.all(np.isfinite(loss))  # the frozen state keeps even the diverged one finite
    # robust objective on the same batch: the divergence shows in the value, gradient finite
    assert terms["diverged"].tolist() == [0.0, 0.0, 1.0, 0.0]

    # the chunk ran split over the session's two CPU devices (conftest.py) and gives the
    # numbers of one unsharded rollout
    assert len(jax.devices()) == 2 and jb.batch_sharding(ev.chunk) is not None
    one = base._replace(torso=jax.tree.map(lambda a: a[0], torsos))
    traj = jb.simulate_trajectory(one, sc)
    ref = losses.total(losses.loss_terms(traj, one, sc, cfg["limits"]["pressure_kpa"]), cfg["loss"])
    np.testing.assert_allclose(loss[0], float(ref), rtol=1e-10)


@pytest.mark.slow
def test_robust_objective_marks_a_diverged_patient_and_drops_its_gradient(setup):
    """make_objective over 4 patients, one diverging: aux counts it (n_diverged, n_invalid,
    flags), the loss keeps its penalty, and the gradient is that of the other three."""
    cfg, base, spec = setup
    sc = C.scenario(cfg, "npic", n_steps=300)
    torsos = monte_carlo.sample_torsos(base.torso, 4, cfg)
    bad = torsos._replace(stiffness=torsos.stiffness.at[2, :, 0].set(-1e5))
    u0 = P.to_unit(spec, P.get(spec, base.controller))
    (loss, aux), g = O.value_and_grad(O.make_objective(base, sc, spec, cfg, torsos=bad))(u0)
    assert float(aux["n_diverged"]) == 1 and float(aux["n_invalid"]) == 1
    assert int(aux["flags"]) & jb.FLAG_DIVERGED
    assert np.all(np.isfinite(np.asarray(g)))
    good = jax.tree.map(lambda a: a[np.array([0, 1, 3])], bad)
    (_, _), g3 = O.value_and_grad(O.make_objective(base, sc, spec, cfg, torsos=good))(u0)
    np.testing.assert_allclose(np.asarray(g), np.asarray(g3) * 3 / 4, rtol=1e-9, atol=1e-12)
    assert float(loss) > cfg["loss"]["divergence"] / 4  # the penalty is in the value


def test_only_the_nominal_reverse_mode_objective_takes_the_one_kernel_rollout(setup, monkeypatch):
    """`make_objective`: the nominal objective prepared for reverse mode compiles its steps as
    one function (its `value_and_grad` owns the outermost jit and sets the one-kernel options);
    a batch of patients, a forward-mode objective and the per-kernel preset do not."""
    cfg, base, spec = setup
    sc = C.scenario(cfg, "npic", n_steps=10)
    torsos = jax.tree.map(lambda a: jnp.stack([a, a]), base.torso)
    measured = jb.rollout_one_kernel()
    assert O.make_objective(base, sc, spec, cfg).one_kernel == measured
    assert not O.make_objective(base, sc, spec, cfg, torsos=torsos).one_kernel
    assert not O.make_objective(base, sc, spec, cfg, remat=False).one_kernel
    monkeypatch.setenv(jb._devices.ROLLOUT_PRESET_ENV, "fast_compile")
    assert not O.make_objective(base, sc, spec, cfg).one_kernel
