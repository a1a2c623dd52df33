# %% [markdown]
# # Simulate PIC and NPIC
#
# The paper's scenario: every moving ring is pushed −12 mm in x by a cubic move over 2 s
# and held for 2 s, against the torso of Eq. (26), on the full 18-DOF model with limb
# masses. We run the position-based impedance controller (PIC, Eq. 28) and the paper's
# NPIC (Eqs. 36–39) with its gain set 1, and plot the ring positions and the RLS
# impedance estimates.
#
# `load_setup` reads the packaged configs: `params` is a pytree of arrays (brace, torso,
# controller gains, the move, the noise seed, sensors), `scenario` the static structure
# (controller kind, horizon, dt, integrator), `cc` the controller config with the
# paper's gain sets.

# %%
import jax.numpy as jnp
import matplotlib.pyplot as plt

import jaxbrace as jb

params, scenario, cc = jb.load_setup(controller="npic")
print(scenario.controller, scenario.n_steps, "steps of", scenario.dt, "s")
print("desired impedance (ring B): M_d =", float(params.controller.desired_mass[0]), "kg, C_d =",
      float(params.controller.desired_damping[0]), "N s/m, K_d =",
      float(params.controller.desired_stiffness[0]), "N/m")
print("torso x stiffness per ring:", params.torso.stiffness[:, 0], "N/m")

# %% [markdown]
# `jb.simulate` is one jit-compiled `lax.scan` over the control periods. The controller
# kind is static (it picks the control law), so PIC and NPIC compile separately; the
# gains are data, so NPIC with another gain set reuses the compiled rollout.

# %%
npic_params = params._replace(controller=jb.with_npic_gains(params.controller, cc.gain_sets["set1"]))
runs = {
    "PIC": jb.simulate(params, scenario._replace(controller="pic")),
    "NPIC set 1": jb.simulate(npic_params, scenario),
}
for name, (traj, m) in runs.items():
    print(f"{name:10s} status {jb.STATUS_NAMES[int(m.status)]:8s} position MPE {m.position_mpe} %  "
          f"final error {m.position_final_error_pct} %")
k_t, k_d = params.torso.stiffness[0, 0], params.controller.desired_stiffness[0]
print(f"steady-state bound K_T / (K_T + K_d) = {float(k_t / (k_t + k_d)) * 100:.2f} %")

# %% [markdown]
# Both controllers settle the same fraction short of the move, $K_T/(K_T + K_d)$: at
# rest the admittance filter balances $K_d (x_d - x) = F_e = K_T x$, whatever NPIC's
# correction terms do (see [Findings](../findings.md)).

# %%
fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
for name, (traj, _) in runs.items():
    ax[0].plot(traj.t, 1e3 * traj.x[:, 0], label=name)
ax[0].plot(traj.t, 1e3 * traj.x_desired[:, 0], "k--", label="desired")
ax[0].set(xlabel="t (s)", ylabel="ring B x (mm)", title="position")
ax[0].legend()
for name, (traj, _) in runs.items():
    ax[1].plot(traj.t, traj.theta_hat[:, 0, 2], label=f"{name}: K̂")
ax[1].axhline(float(k_d), color="k", ls="--", label="K_d (desired)")
ax[1].axhline(float(k_t), color="gray", ls=":", label="K_T (torso)")
ax[1].set(xlabel="t (s)", ylabel="N/m", title="RLS stiffness estimate, ring B", ylim=(0, 8000))
ax[1].legend(fontsize=7)
fig.tight_layout()

# %% [markdown]
# The RLS regresses the measured force on the *error* $e = x_d - x$, so it converges to
# the controller's own desired stiffness $K_d$, not the torso's $K_T$. To learn the
# patient, regress on the pose instead: see [the patient tutorial](04_patient.md).
#
# Gradients run through the whole rollout; here the position error with respect to the
# NPIC gains K1 = K2 = K3 per ring (reverse mode):

# %%
import jax

def position_error(k):
    c = jb.with_npic_gains(params.controller, k)
    return jb.simulate(params._replace(controller=c), scenario)[1].position_mpe.mean()

print("d position MPE / dK per ring:", jax.grad(position_error)(jnp.asarray(cc.gain_sets["set1"])))
