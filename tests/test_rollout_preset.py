"""The rollout's own program: `jb.simulate` called on arrays compiles the rollout with XLA
CPU's FAST_COMPILE preset (`jb.rollout_compiler_options`), which must compute XLA's default
pipeline's values bit for bit; inside a transformation the plain rollout is traced."""

import jax
import numpy as np
import pytest

import jaxbrace as jb
from jaxbrace import _simulate
from jaxbrace._devices import ROLLOUT_PRESET_ENV
from jaxbrace.experiments.bench import benchmark_case

# as the command line compiles: XLA's default CPU emitters and its default pipeline (the suite
# itself uses the older emitter and the FAST_COMPILE preset, tests/conftest.py)
CLI_EMITTERS = {"xla_cpu_use_fusion_emitters": True}
DEFAULT_PIPELINE = {"xla_cpu_opt_preset": "CPU_OPT_PRESET_DEFAULT"}


def _compiled(scenario, params, **jit_options):
    rollout = jax.jit(_simulate.simulate_trajectory.__wrapped__, static_argnames=("scenario",), **jit_options)
    return rollout.lower(params, scenario).compile(compiler_options=CLI_EMITTERS)


@pytest.mark.slow  # two rollouts compiled with the command line's emitters (10-16 s on 2 cores)
@pytest.mark.skipif(not jb.rollout_compiler_options(one_kernel=False), reason="no preset for this jaxlib")
def test_the_preset_program_computes_the_default_values_bit_for_bit():
    _, params, scenario = benchmark_case()
    scenario = scenario._replace(controller="pic", n_steps=300)
    preset = _compiled(scenario, params, compiler_options=jb.rollout_compiler_options(one_kernel=False))
    default = _compiled(scenario, params, compiler_options=DEFAULT_PIPELINE)
    assert preset.as_text().count("fusion(") > default.as_text().count("fusion(")  # the preset is in effect
    got, want = preset(params), default(params)
    assert int(want.status[-1]) == jb.STATUS_OK
    for name, a, b in zip(got._fields, got, want):
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=name)


def test_simulate_inside_a_transformation_traces_the_plain_rollout():
    # JAX refuses compiler options on a nested jit: this would raise if simulate passed them on
    _, params, scenario = benchmark_case()
    scenario = scenario._replace(controller="pic", n_steps=20)
    # (jitted: an eager vmap would run the metrics operation by operation)
    batched = jax.jit(jax.vmap(lambda s: jb.simulate(params._replace(seed=s), scenario)[1].position_mpe))(
        np.arange(2, dtype=np.uint32))
    assert batched.shape == (2, 3) and np.all(np.isfinite(batched))


def test_the_preset_is_chosen_by_the_environment(monkeypatch):
    monkeypatch.setenv(ROLLOUT_PRESET_ENV, "default")
    assert jb.rollout_compiler_options() == {}
    monkeypatch.setenv(ROLLOUT_PRESET_ENV, "fastest")
    with pytest.raises(ValueError, match=ROLLOUT_PRESET_ENV):
        jb.rollout_compiler_options()
    monkeypatch.setenv(ROLLOUT_PRESET_ENV, "fast_compile")
    assert jb.rollout_compiler_options() in ({}, {"xla_cpu_opt_preset": "CPU_OPT_PRESET_FAST_COMPILE"})
    monkeypatch.delenv(ROLLOUT_PRESET_ENV)  # the default: the one-kernel rollout, its per-kernel program the preset's
    assert jb.rollout_compiler_options() == jb.rollout_compiler_options(one_kernel=jb.rollout_one_kernel())
    assert jb.rollout_compiler_options(one_kernel=False) in ({}, {"xla_cpu_opt_preset": "CPU_OPT_PRESET_FAST_COMPILE"})


def test_simulate_on_arrays_is_two_programs():
    """On arrays, the rollout and its metrics are one compiled program each, not the
    metrics' operations compiled and dispatched one by one; the metrics are those of the
    same call inside a jit (where they are traced into the caller's program)."""
    _, params, scenario = benchmark_case()
    scenario = scenario._replace(controller="pic", n_steps=37)  # a length no other test compiles
    compiled = []
    counting = [True]
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, _, **kw: compiled.append(kw.get("fun_name")) if (
            counting[0] and event == "/jax/core/compile/backend_compile_duration") else None)
    _, metrics = jb.simulate(params, scenario)
    counting[0] = False
    assert sorted(compiled) == ["jit(_rollout_metrics)", "jit(simulate_trajectory)"], compiled
    # (inside a jit the rollout compiles without the preset: the suite's emitter rounds the
    # two programs differently in the last bits, which the small position errors magnify)
    inside = jax.jit(lambda p: jb.simulate(p, scenario)[1])(params)
    for name, a, b in zip(metrics._fields, metrics, inside):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=0, err_msg=name)
