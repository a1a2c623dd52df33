"""`jb.simulate(..., one_kernel=True)`: each step of the rollout's scan compiled as one XLA CPU
function (`jaxbrace/_one_kernel.py`) computes what the per-kernel program computes, to
round-off (its older IR emitter rounds differently: ~1e-15 relative on the pose)."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxbrace as jb
from jaxbrace import _simulate
from jaxbrace._devices import ROLLOUT_PRESET_ENV
from jaxbrace._one_kernel import is_one_kernel_call
from jaxbrace.experiments.bench import benchmark_case, gain_loss, traced_equations

MEASURED = bool(jb.rollout_compiler_options(one_kernel=True))  # a jaxlib the attributes were measured on


def _noisy(params):
    """Every sensor channel noisy and dropping out (the noise-block path of the scan)."""
    channel = jb.ideal_channel()._replace(noise_std=jnp.full(18, 2e-4), dropout=jnp.asarray(0.1))
    return params._replace(sensors=jb.SensorParams(channel, channel, channel._replace(noise_std=jnp.full(18, 0.5))))


def _gain_loss(params, scenario, one_kernel):
    """loss(gains (3, 3) rows K1-K3, torso=None: params') -> the mean position MPE (%): the
    bench's `gain_loss`."""
    return lambda g, torso=None: gain_loss(params, g, scenario, torso, one_kernel=one_kernel)


def _assert_same_rollout(got, want):
    for name, a, b in zip(want._fields, got, want):
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
            x, y = np.asarray(x), np.asarray(y)
            if x.dtype.kind in "iub":  # status, flags: the same decisions
                np.testing.assert_array_equal(x, y, err_msg=name)
            else:
                np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-12, err_msg=name)


@pytest.mark.skipif(not MEASURED, reason="one-kernel rollout not measured with this jaxlib")
@pytest.mark.parametrize("case", ["npic", "pic_noisy_rk4_full"])
def test_the_one_kernel_rollout_computes_the_per_kernel_values(case):
    _, params, scenario = benchmark_case()
    scenario = scenario._replace(n_steps=300)
    if case != "npic":
        params = _noisy(params)
        scenario = scenario._replace(controller="pic", integrator="rk4", record_full=True,
                                     sensors=jb.SensorLayout(latency=(1, 0, 2), exact_state=False))
    one = jax.jit(partial(_simulate._trajectory, one_kernel=True), static_argnames=("scenario",))
    lowered = one.lower(params, scenario)
    assert 'xla_cpu_small_call = "true"' in lowered.as_text()  # the step is the marked call
    compiled = lowered.compile()
    assert 'xla_cpu_small_call="true"' in compiled.as_text()  # ... and XLA kept it out of line
    got = compiled(params)
    want = jax.jit(_simulate.simulate_trajectory.__wrapped__, static_argnames=("scenario",))(params, scenario)
    assert int(want.status[-1]) == jb.STATUS_OK and np.any(np.asarray(want.force) != 0.0)
    _assert_same_rollout(got, want)


@pytest.mark.skipif(not MEASURED, reason="one-kernel rollout not measured with this jaxlib")
def test_simulate_takes_one_kernel_inside_a_jit_and_a_batch():
    # batched over the torso (not only the seed), XLA hands the legs' sums to YNNPACK fusions that a one-kernel call
    # cannot emit ("Fusion kind not implemented on CPU") unless the options turn them off
    base, params, scenario = benchmark_case()
    scenario = scenario._replace(n_steps=20)
    torsos = jax.tree.map(lambda a: jnp.stack([a, 1.3 * a]), base.torso)
    options = jb.rollout_compiler_options(one_kernel=True)
    assert options["xla_cpu_experimental_ynn_fusion_type"] == ""

    def mpe_of(one_kernel):
        return jax.vmap(lambda t: jb.simulate(params._replace(torso=t), scenario, one_kernel=one_kernel)[1].position_mpe)

    got = jax.jit(mpe_of(True), compiler_options=options)(torsos)
    np.testing.assert_allclose(np.asarray(got), np.asarray(jax.jit(mpe_of(False))(torsos)), rtol=1e-9)


def _marked_calls(compiled) -> int:
    return sum(1 for line in compiled.as_text().splitlines()
               if " call(" in line and 'xla_cpu_small_call="true"' in line)


@pytest.mark.skipif(not MEASURED, reason="one-kernel rollout not measured with this jaxlib")
def test_vmap_minor_keeps_the_one_kernel_step_of_a_rollout_it_traces():
    """jb.vmap_minor traces its function so that a rollout inside compiles each step as one
    function (no compiler options needed: its reductions are unrolled, no YNNPACK fusion),
    the values those of jax.vmap's per-kernel batch; a jax.vmap inside its function stays
    per-kernel (that one-kernel call would need the options)."""
    base, params, scenario = benchmark_case()
    scenario = scenario._replace(n_steps=20)
    torsos = jax.tree.map(lambda a: jnp.stack([a, 1.3 * a]), base.torso)

    def mpe(t, seed=params.seed):
        return jb.simulate(params._replace(torso=t, seed=seed), scenario)[1].position_mpe

    minor = jax.jit(jb.vmap_minor(mpe)).lower(torsos).compile()
    assert _marked_calls(minor) == 1
    np.testing.assert_allclose(np.asarray(minor(torsos)), np.asarray(jax.jit(jax.vmap(mpe))(torsos)), rtol=1e-9)
    seeds = jnp.arange(2, dtype=jnp.uint32)
    inner = jax.jit(jb.vmap_minor(lambda t: jax.vmap(lambda s: mpe(t, s))(seeds)))
    assert _marked_calls(inner.lower(torsos).compile()) == 0


@pytest.mark.slow  # two gradient compiles (~24 s on 2 cores)
@pytest.mark.skipif(not MEASURED, reason="one-kernel rollout not measured with this jaxlib")
def test_a_checkpointed_gradient_through_the_one_kernel_rollout_is_the_per_kernel_gradient():
    _, params, scenario = benchmark_case()
    scenario = scenario._replace(n_steps=40, remat=True)
    gains = jnp.stack([params.controller.k1, params.controller.k2, params.controller.k3])

    got = jax.jit(jax.grad(_gain_loss(params, scenario, True))).lower(gains)
    assert 'xla_cpu_small_call = "true"' in got.as_text()
    got, want = got.compile()(gains), jax.jit(jax.grad(_gain_loss(params, scenario, False)))(gains)
    assert np.all(np.asarray(want) != 0.0)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-9)


@pytest.mark.skipif(not MEASURED, reason="one-kernel rollout not measured with this jaxlib")
@pytest.mark.parametrize("derivative", [jax.grad, pytest.param(jax.jacfwd, marks=pytest.mark.slow)])
def test_an_unchecked_one_kernel_rollout_is_differentiated_per_kernel(derivative):
    """Without `Scenario.remat`, a one-kernel rollout differentiated is the per-kernel one
    (`_one_kernel.one_kernel_forward`): XLA CPU aborted the process compiling the reverse-mode
    gradient through the marked step, and could not compile `jax.jacfwd`'s batched tangents.
    Its values: the slow test below."""
    _, params, scenario = benchmark_case()
    gains = jnp.stack([params.controller.k1, params.controller.k2, params.controller.k3])
    jaxpr = jax.make_jaxpr(derivative(_gain_loss(params, scenario._replace(n_steps=10), True)))(gains)
    assert traced_equations(jaxpr.jaxpr, is_one_kernel_call) == 0
    forward = jax.make_jaxpr(_gain_loss(params, scenario._replace(n_steps=10), True))(gains)
    assert traced_equations(forward.jaxpr, is_one_kernel_call) == 1  # the step, once, in the scan's body



@pytest.mark.slow  # two gradient compiles each (~40 s on 2 cores)
@pytest.mark.skipif(not MEASURED, reason="one-kernel rollout not measured with this jaxlib")
@pytest.mark.parametrize("derivative", [jax.grad, jax.jacfwd])
def test_an_unchecked_one_kernel_rollout_has_the_per_kernel_derivatives(derivative):
    _, params, scenario = benchmark_case()
    scenario = scenario._replace(n_steps=10)
    gains = jnp.stack([params.controller.k1, params.controller.k2, params.controller.k3])
    got = jax.jit(derivative(_gain_loss(params, scenario, True)))(gains)
    want = jax.jit(derivative(_gain_loss(params, scenario, False)))(gains)
    assert np.all(np.asarray(want) != 0.0)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-12)


@pytest.mark.slow  # two batched-gradient compiles (~50 s on 2 cores)
@pytest.mark.skipif(not MEASURED, reason="one-kernel rollout not measured with this jaxlib")
def test_vmap_minor_of_a_checkpointed_one_kernel_gradient_compiles_with_the_one_kernel_options():
    base, params, scenario = benchmark_case()
    scenario = scenario._replace(n_steps=20, remat=True)
    torsos = jax.tree.map(lambda a: jnp.stack([a, 1.3 * a, 0.8 * a]), base.torso)
    gains = jnp.stack([params.controller.k1, params.controller.k2, params.controller.k3])

    def per_patient(one_kernel):
        return lambda t: jax.grad(_gain_loss(params, scenario, one_kernel))(gains, t)

    got = jax.jit(jb.vmap_minor(per_patient(True)), compiler_options=jb.rollout_compiler_options(one_kernel=True))
    want = jax.jit(jax.vmap(per_patient(False)))(torsos)
    np.testing.assert_allclose(np.asarray(got(torsos)), np.asarray(want), rtol=1e-9)


@pytest.mark.slow  # two batched-gradient compiles (~50 s on 2 cores)
@pytest.mark.skipif(not MEASURED, reason="one-kernel rollout not measured with this jaxlib")
def test_a_batched_checkpointed_gradient_compiles_with_the_one_kernel_options():
    base, params, scenario = benchmark_case()
    scenario = scenario._replace(n_steps=30, remat=True)
    torsos = jax.tree.map(lambda a: jnp.stack([a, 1.3 * a]), base.torso)
    gains = jnp.stack([params.controller.k1, params.controller.k2, params.controller.k3])

    def gradient(one_kernel):
        loss = _gain_loss(params, scenario, one_kernel)
        return jax.grad(lambda g: jnp.mean(jax.vmap(lambda t: loss(g, t))(torsos)))

    got = jax.jit(gradient(True), compiler_options=jb.rollout_compiler_options(one_kernel=True))(gains)
    want = jax.jit(gradient(False))(gains)
    assert np.all(np.asarray(want) != 0.0)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-9)


def test_one_kernel_is_chosen_by_the_environment(monkeypatch):
    monkeypatch.delenv(ROLLOUT_PRESET_ENV, raising=False)  # the default
    assert jb.rollout_one_kernel() == MEASURED
    monkeypatch.setenv(ROLLOUT_PRESET_ENV, "one_kernel")
    assert jb.rollout_one_kernel() == MEASURED
    assert jb.rollout_compiler_options() == jb.rollout_compiler_options(one_kernel=True)
    for name in ("fast_compile", "default"):
        monkeypatch.setenv(ROLLOUT_PRESET_ENV, name)
        assert not jb.rollout_one_kernel()
    monkeypatch.setenv(ROLLOUT_PRESET_ENV, "one-kernel")
    with pytest.raises(ValueError, match=ROLLOUT_PRESET_ENV):
        jb.rollout_one_kernel()


_CACHED_ONE_KERNEL = """
import hashlib, sys
import jax, jax.numpy as jnp, numpy as np
import jaxbrace as jb
from jaxbrace.experiments.bench import benchmark_case
jb.use_compile_cache(sys.argv[1])
_, params, scenario = benchmark_case()
traj, _ = jb.simulate(params, scenario._replace(n_steps=200), one_kernel=True)
print(hashlib.sha256(np.concatenate([np.ravel(np.asarray(x, dtype=float)) for x in jax.tree.leaves(traj)]).tobytes()).hexdigest())
"""


@pytest.mark.slow  # two processes compile or load a one-kernel rollout (~25 s on 2 cores)
@pytest.mark.skipif(not MEASURED, reason="one-kernel rollout not measured with this jaxlib")
def test_a_one_kernel_rollout_loaded_from_the_compile_cache_computes_the_same_records(tmp_path):
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != jb._devices.COMPILE_CACHE_ENV}
    hashes, entries = [], []
    for _ in range(2):  # the first compiles and writes, the second loads
        hashes.append(subprocess.run([sys.executable, "-c", _CACHED_ONE_KERNEL, str(tmp_path)], check=True,
                                     env=env, capture_output=True, text=True).stdout.split()[-1])
        entries.append(sorted(os.listdir(tmp_path)))
    # the rollout's program; the metrics' compiles in about the cache's threshold (0.5 s), so
    # that either process may write it or neither (this test failed 2 runs in 5 on 2026-12-21)
    rollouts = [[e for e in names if e.startswith("jit_simulate_trajectory")] for names in entries]
    assert rollouts[0], "the first process wrote no compiled rollout"
    assert rollouts[1] == rollouts[0]  # the rollout not compiled again
    assert hashes[0] == hashes[1]
