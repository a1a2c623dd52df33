# %% [markdown]
# # Tune gains by gradient, and compare with CMA-ES
#
# The `tuning` package turns the closed loop into an objective: a weighted sum of
# differentiable loss terms of the trajectory (position error, impedance-estimate errors,
# penalties for pressure, force and stroke over their limits and for divergence), on a
# normalised vector u ∈ [0, 1]ⁿ of the tuned gains. Here we tune NPIC's K1–K3 per ring
# (9 numbers) with Adam on reverse-mode gradients through the `jax.checkpoint`-ed
# rollout, then give CMA-ES the same loss and a budget of rollouts. The full study is
# `jaxbrace tune tune` (results/tuning/REPORT.md).

# %%
import matplotlib.pyplot as plt
import numpy as np

import jaxbrace as jb
from tuning import baselines, config, objective, params as P, tuner

cfg = config.load()                       # tuning/config.toml, validated
setup = jb.load_setup(controller="npic")
base, gain_sets = setup.params, setup.controller.gain_sets
scenario = config.scenario(cfg, "npic", base=setup.scenario)
spec = P.make_spec(base.controller, P.DEFAULT_SPEC, cfg["ranges"])   # k1, k2, k3 per ring
u0 = P.to_unit(spec, P.get(spec, P.with_gain_set(base.controller, gain_sets["set1"])))
print("tuned:", P.labels(spec))
print("loss weights:", {k: v for k, v in cfg["loss"].items() if v})

# %% [markdown]
# `make_objective` gives f(u) → (loss, aux) on the nominal patient; `value_and_grad`
# compiles its reverse-mode gradient once. `tuner.tune` runs optax with gradient
# clipping, projection onto the box and a back-off if a step diverges.

# %%
f = objective.make_objective(base, scenario, spec, cfg)
vg = objective.value_and_grad(f, "rev")
result = tuner.tune(vg, spec, np.asarray(u0), dict(cfg["tuner"], max_iters=8), progress=False)
print(f"Adam: loss {result.history[0]['loss']:.3f} -> {result.best_loss:.3f} in {len(result.history)} iterations")
print("tuned K1-K3 per ring:", np.round(result.best_x, 4))

# %% [markdown]
# CMA-ES sees the same loss through a `BatchEvaluator` (each generation one vmapped
# batch). One reverse-mode gradient costs a few rollouts, so we give it 80 rollouts.

# %%
evaluator = objective.BatchEvaluator(scenario, cfg, chunk=int(cfg["cma"]["popsize"]))
cma = baselines.cma_es(evaluator, base, spec, np.asarray(u0), cfg, max_rollouts=80)
print(f"CMA-ES: best loss {cma['best_loss']:.3f} after {cma['history'][-1]['rollouts']} rollouts")

fig, ax = plt.subplots(figsize=(5, 3.2))
ax.plot(range(1, len(result.history) + 1), [h["loss"] for h in result.history], "o-",
        label="Adam (one gradient per iteration)")
ax.plot([h["rollouts"] / int(cfg["cma"]["popsize"]) for h in cma["history"]],
        [h["best_loss"] for h in cma["history"]], "s-", label="CMA-ES (per generation)")
ax.set(xlabel="iteration / generation", ylabel="loss", title="NPIC K1–K3 on the nominal patient")
ax.legend()
fig.tight_layout()

# %% [markdown]
# The loss terms at the start (gain set 1) and at the best Adam iterate. Over this 3 s
# horizon the position term is a mean over the move and the hold of an error that ends
# near $K_T/(K_T + K_d)$ = 44 % for every K1–K3 (the landscape of `jaxbrace tune
# landscape` shows it): the gains trade transient and estimate errors, not where the ring
# settles.

# %%
best = min(result.history, key=lambda h: h["loss"])
for label, row in (("start", result.history[0]), ("best", best)):
    print(label, {k: round(float(row[k]), 3) for k in ("position_mpe", "stiffness_mpe")})
