"""The benchmark's NumPy peer is the same model and controller as the JAX rollout."""

import numpy as np
import pytest

import jaxbrace as jb
from jaxbrace.experiments.peers import numpy_loop


def test_numpy_peer_reproduces_the_jax_rollout():
    """NPIC (gain set 1) runs every part: RLS, NPIC wrench, admittance, IDC, plant."""
    base = jb.load_params()
    _, sets, _ = jb.load_controller()
    params = base._replace(controller=jb.with_npic_gains(base.controller, sets["set1"]))
    n = 200
    sc = jb.load_scenario(controller="npic")._replace(n_steps=n, record_full=True)
    traj, _ = jb.simulate(params, sc)
    xs, forces, thetas, taus, qs = numpy_loop.rollout(*numpy_loop.pack(params, sc), n)
    for ours, ref in [(xs, traj.x), (forces, traj.force), (thetas, traj.theta_hat),
                      (taus, traj.full[3]), (qs, traj.full[0])]:
        ref = np.asarray(ref)
        assert np.max(np.abs(ours - ref)) <= 1e-9 * np.max(np.abs(ref))


def test_numpy_peer_rejects_what_it_does_not_model():
    params = jb.load_params()
    sc = jb.load_scenario()
    with pytest.raises(ValueError, match="Euler"):
        numpy_loop.pack(params, sc._replace(integrator="rk4"))


def test_paired_ratio_is_the_median_of_per_pair_ratios(monkeypatch):
    """The bench's ratio targets divide runs made side by side (one pair at a time), so a
    load that slows both runs of a pair leaves their ratio alone. A fake clock that only
    the runs advance: a real busy-wait flaked on a loaded host (a preempted run)."""
    from jaxbrace.experiments import bench

    clock, calls = [0.0], []
    monkeypatch.setattr(bench.time, "perf_counter", lambda: clock[0])

    def make(cost):
        def fn():
            calls.append(cost)
            clock[0] += cost * (3.0 if len(calls) in (3, 4) else 1.0)  # the second pair under load
        return fn

    ours, theirs, ratio = bench._paired(make(0.02), 2, make(0.01), 1, pairs=3)
    assert calls == [0.02, 0.01] * 3  # alternating
    assert len(ours) == len(theirs) == 3 and ratio["pairs"] == 3
    assert max(ours) > 2 * min(ours)  # the loaded pair shows in the times ...
    assert ratio["median"] == pytest.approx(1.0, rel=1e-9)  # ... not in the ratio (0.02/2 / 0.01)
    assert ratio["min"] == pytest.approx(1.0, rel=1e-9) and ratio["max"] == pytest.approx(1.0, rel=1e-9)


def test_scan_body_op_count_reads_both_loops_of_a_checkpointed_gradient():
    """The bench's op counter: a rollout has one step loop; the gradient of a checkpointed
    one has two (forward pass, backward), the backward the longer, each counted apart."""
    import jax
    import jax.numpy as jnp

    from jaxbrace.experiments.bench import scan_body_op_count

    a = jnp.asarray(np.random.default_rng(0).normal(size=(4, 4)))

    def loss(x):
        step = jax.checkpoint(lambda c, _: (jnp.tanh(a @ c) * x, None))
        return jnp.sum(jax.lax.scan(step, jnp.ones(4), None, length=50)[0])

    forward = scan_body_op_count(jax.jit(loss).lower(1.0).compile().as_text())
    grad_hlo = jax.jit(jax.grad(loss)).lower(1.0).compile().as_text()
    backward, forward_pass = scan_body_op_count(grad_hlo), scan_body_op_count(grad_hlo, rank=1)
    assert forward["total"] >= 1 and forward.get("dot", 0) >= 1
    assert backward["total"] > forward_pass["total"] >= forward["total"]


def test_scan_body_op_count_counts_a_one_kernel_step_as_one_call():
    """A one-kernel step (`_one_kernel.one_kernel_call` inside the scan, the loop of blocks
    around it) counts as the call and the few operations around it, not as the loops that
    the marked function holds, and the step loop is found though the block loop is longer."""
    import jax
    import jax.numpy as jnp

    from jaxbrace._one_kernel import one_kernel_call
    from jaxbrace.experiments.bench import scan_body_op_count

    a = jnp.asarray(np.random.default_rng(0).normal(size=(4, 4)))

    def loss(x):
        def step(c, _):
            inner = lambda v: jax.lax.fori_loop(0, 5, lambda i, w: jnp.tanh(a @ w) * x, v)  # noqa: E731
            return one_kernel_call(inner, c), None

        def block(c, _):
            c = jnp.cos(jnp.sin(c) * x) + jnp.exp(-c)  # the block loop's own operations
            return jax.lax.scan(step, c, None, length=10)[0], None
        return jnp.sum(jax.lax.scan(block, jnp.ones(4), None, length=5)[0])

    hlo = jax.jit(loss).lower(1.0).compile().as_text()
    assert 'xla_cpu_small_call="true"' in hlo
    counts = scan_body_op_count(hlo)
    assert counts.get("call") == 1.0 and counts["total"] < 5, counts


_TOY_HLO = """HloModule toy

%branch_small (x: f64[3]) -> f64[3] {
  %x = f64[3]{0} parameter(0)
  ROOT %n = f64[3]{0} negate(%x)
}

%branch_large (y: f64[3]) -> f64[3] {
  %y = f64[3]{0} parameter(0)
  %s = f64[3]{0} sine(%y)
  %c = f64[3]{0} cosine(%s)
  ROOT %e = f64[3]{0} exponential(%c)
}

%body (p: (s64[], f64[3])) -> (s64[], f64[3]) {
  %p = (s64[], f64[3]{0}) parameter(0)
  %a = f64[3]{0} get-tuple-element(%p), index=1
  %two = (f64[3]{0}, s64[3]{0}) fusion(%a), kind=kLoop, calls=%fc
  %one = f64[3]{0} fusion(%a), kind=kLoop, calls=%fc
  %pick = (f64[3]{0}) conditional(%i, %a, %a), branch_computations={%branch_small, %branch_large}
  ROOT %t = (s64[], f64[3]{0}) tuple(%i, %one)
}

ENTRY %main (q: (s64[], f64[3])) -> (s64[], f64[3]) {
  %q = (s64[], f64[3]{0}) parameter(0)
  ROOT %w = (s64[], f64[3]{0}) while(%q), condition=%cond, body=%body, backend_config={"known_trip_count":{"n":"10"}}
}
"""


def test_scan_body_op_count_counts_tuple_shaped_ops_and_a_conditional_s_largest_branch():
    """Multi-output fusions print a tuple shape ("(f64[3]{0}, s64[3]{0}) fusion(") and were
    not counted before 2026-12-18; a conditional counts with its largest branch."""
    from jaxbrace.experiments.bench import scan_body_op_count

    counts = scan_body_op_count(_TOY_HLO)
    assert counts["fusion"] == 2 and counts["conditional"] == 1
    assert counts["total"] == 2 + 1 + 3  # the two fusions, the conditional, sine-cosine-exp


def test_a_ratio_target_met_only_in_its_median_says_so():
    """The bench's verdicts: a median of per-pair ratios under its limit is met, and the
    target records whether every pair was (load can move single pairs across the limit)."""
    from jaxbrace.experiments.bench import _targets

    def pairs(lo, median, hi):
        return {"median": median, "min": lo, "max": hi, "pairs": 5}

    res = {
        "single": {"us_per_step": 30.0, "compile_s": 2.0,
                   "paired_with_mujoco_euler": {"ratio": pairs(2.4, 2.7, 4.4)}},
        "peers": {"numpy loop": {"us_per_step": 3000.0}, "numba": {"us_per_step": 100.0}},
        "batched": [{"patients": 1000, "n_steps": 4000, "wall_s": 10.0, "batching": "vmap_minor",
                     "ratio_to_adjacent_mujoco_euler": pairs(0.3, 0.35, 0.4)}],
        "gradients": {"modes": {"reverse, checkpointed": {"multiple_of_forward": 3.1, "compile_s": 9.0,
                                                          "paired_with_forward": pairs(2.9, 3.1, 3.3)}}},
    }
    t = {x["target"].split(" (")[0].split(" wall")[0]: x for x in _targets(res)}
    single = t["single step / MuJoCo C open-loop Euler step"]
    assert single["met"] and not single["every_pair"] and single["pairs_range"] == [2.4, 4.4]
    batch = t["batched"]
    assert batch["met"] and batch["every_pair"]
    grad = t["reverse-mode gradient"]
    assert not grad["met"] and not grad["every_pair"]
    assert t["Monte Carlo 1000 x 4000"]["met"] and t["compile, rollout"]["met"]
    assert not t["compile, reverse-mode gradient"]["met"] and "every_pair" not in t["compile, rollout"]
