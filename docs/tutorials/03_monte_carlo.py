# %% [markdown]
# # Monte Carlo over 1,000 patients, with statuses
#
# Patients differ in their torso's x stiffness (N(2758.34, 361.22) N/m per ring, the
# paper's ref. [13]), damping and mass (normal with the coefficients of variation of
# `tuning/config.toml`), each truncated to positive values. One compiled, vmapped rollout
# serves every chunk of patients, and each chunk is split over the XLA CPU devices (one
# per core). Every patient carries a status computed inside jit, so a diverged patient is
# counted and set aside, never averaged in.

# %%
import time

import matplotlib.pyplot as plt
import numpy as np

import jaxbrace as jb
from tuning import config, monte_carlo, objective, params as P

print("XLA devices:", jb.use_cpu_devices())   # one per core; call before any computation
cfg = config.load()
setup = jb.load_setup(controller="npic")
base = setup.params
torsos = monte_carlo.sample_torsos(base.torso, 1000, cfg, seed=0)
print("stiffness of ring B, first patients:", np.round(torsos.stiffness[:4, 0, 0], 1), "N/m")

# %% [markdown]
# To show what a status is for, patient 0 gets a torso that pushes outward
# (negative stiffness): its closed loop diverges.

# %%
torsos = torsos._replace(stiffness=torsos.stiffness.at[0, :, 0].set(-20000.0))

controllers = {"PIC": ("pic", base.controller),
               "NPIC set 1": ("npic", P.with_gain_set(base.controller, setup.controller.gain_sets["set1"]))}
results = {}
for name, (kind, ctrl) in controllers.items():
    evaluator = objective.BatchEvaluator(config.scenario(cfg, kind, base=setup.scenario), cfg, chunk=100)
    t0 = time.perf_counter()
    (loss, terms, metrics), summary = monte_carlo.run(evaluator, base, torsos, ctrl)
    results[name] = metrics
    print(f"{name}: {time.perf_counter() - t0:.0f} s, status counts {summary['status_counts']}, "
          f"diverged patients {summary['diverged_patients']}")
    fe = summary["metrics"]["position_final_error_pct"]
    print(f"   final position error over the {fe['n']} valid patients: median {np.round(fe['p50'], 2)} %, "
          f"p5-p95 {np.round(fe['p5'], 1)}-{np.round(fe['p95'], 1)} %")

# %% [markdown]
# The final error follows each patient's own $K_T/(K_T + K_d)$: the histogram is the
# stiffness distribution seen through that map. PIC's and NPIC's histograms lie on top
# of each other: the same bound holds for both.

# %%
ok = np.asarray(results["PIC"].status) != jb.STATUS_DIVERGED
fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
for name, m in results.items():
    ax[0].hist(np.asarray(m.position_final_error_pct)[ok, 0], bins=40, alpha=0.6, label=name)
    ax[1].hist(np.asarray(m.peak_pressure_kpa)[ok, 0], bins=40, alpha=0.6, label=name)
k_t = np.asarray(torsos.stiffness)[ok, 0, 0]
k_d = float(base.controller.desired_stiffness[0])
ax[0].axvline(np.median(k_t / (k_t + k_d)) * 100, color="k", ls="--", label="median K_T/(K_T+K_d)")
ax[0].set(xlabel="final position error, ring B (%)", ylabel="patients")
ax[1].set(xlabel="peak pressure, ring B (kPa)")
ax[0].legend(fontsize=7); ax[1].legend(fontsize=7)
fig.tight_layout()
