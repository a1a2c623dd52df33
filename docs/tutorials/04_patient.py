# %% [markdown]
# # Identify a patient, then control it to the corrective position
#
# PIC and NPIC settle a fraction $K_T/(K_T + K_d)$ short of the move because the
# admittance filter balances the torso's own push. Knowing the patient fixes that: with a
# force feedforward $F_{ref} = \hat K x_d + \hat C \dot x_d + \hat M \ddot x_d$ the filter
# sees $F_m - F_{ref}$, which vanishes at $x = x_d$ when $\hat K = K_T$. This tutorial
# takes one (simulated) patient whose torso the controller does not know, records a
# short calibration move under the IDC with 2 N of force-sensor noise, identifies each
# ring's [M, C, K] from what the sensors gave, and closes the loop with the identified
# feedforward. `jaxbrace patient` does the same for 1,000 patients
# (`results/patient/REPORT.md`).

# %%
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import jaxbrace as jb

params, scenario, _ = jb.load_setup(controller="pic")
true_theta = jnp.array([[0.7, 160.0, 3300.0], [0.6, 120.0, 2400.0], [0.5, 150.0, 2900.0]])  # [M, C, K] per ring
patient = jb.with_torso_x(params.torso, true_theta)
# 2 N of white noise on each force component of the wrench sensor (ring k's force is
# components 6k..6k+2 of the generalised wrench; the moments stay clean)
force_noise = jnp.zeros(18).at[jnp.array([0, 1, 2, 6, 7, 8, 12, 13, 14])].set(2.0)
noisy = params.sensors._replace(wrench=params.sensors.wrench._replace(noise_std=force_noise))
plant_params = params._replace(torso=patient, sensors=noisy)

# %% [markdown]
# The calibration: a 16 mm cubic push over 0.27 s held to 0.5 s, the move that
# `jaxbrace patient design` found to minimise the variance of K̂ under the 112 kPa
# pressure limit. `record_full` keeps the pose, rate and actuator forces per step; the
# controller's force channel is the noisy one.

# %%
move = np.zeros(18)
move[list(jb.X_INDICES)] = -0.0162
calibration = plant_params._replace(reference=jb.make_reference(move, 0.266))
cal_scenario = scenario._replace(controller="idc", n_steps=500, record_full=True)
cal_traj, cal_metrics = jb.simulate(calibration, cal_scenario)
record = jb.calibration_record(cal_traj, cal_scenario.dt)
print(f"calibration: peak pressure {np.max(cal_metrics.peak_pressure_kpa):.0f} kPa, "
      f"status {jb.STATUS_NAMES[int(cal_metrics.status)]}")

for name, ident in [("least squares", jb.identify_least_squares(record, noise_std=2.0)),
                    ("Eq. (40) + line", jb.identify_eq40(record, params.brace, noise_std=2.0))]:
    k_hat, k_se = np.asarray(ident.theta[:, 2]), np.asarray(ident.stderr[:, 2])
    print(f"{name:16s} K^ = {np.round(k_hat, 0)} ± {np.round(k_se, 1)} N/m "
          f"(true {np.asarray(true_theta[:, 2])}); identifiable [M, C, K] ring B: "
          f"{np.asarray(ident.identifiable[0]).tolist()}")
identified = jb.identify_least_squares(record, noise_std=2.0)

# %% [markdown]
# Least squares on [ẍ, ẋ, x] recovers K to a fraction of a percent; the mass is not
# identifiable from so short a move (its standard error is large), which the result says
# rather than hides. The Eq. (40) route inverts the brace's dynamics to get the force and
# then fits a line: without the damping term it is biased.
#
# Now the corrective move itself, −12 mm over 2 s, with PIC and with PIC plus the
# identified feedforward (kind `pic_feedforward`; M̂ is used as estimated, it only scales
# the small acceleration term).

# %%
theta_ff = jnp.where(jnp.isfinite(identified.theta), identified.theta, 0.0)
runs = {
    "PIC": jb.simulate(plant_params, scenario),
    "PIC + identified feedforward": jb.simulate(
        plant_params._replace(controller=params.controller._replace(feedforward=theta_ff)),
        scenario._replace(controller="pic_feedforward")),
}
for name, (traj, m) in runs.items():
    final_mm = 1e3 * np.abs(np.asarray(traj.x_desired - traj.x)[-100:].mean(axis=0))
    print(f"{name:30s} final error {np.round(final_mm, 3)} mm (criterion 0.48 mm), "
          f"peak pressure {np.round(np.asarray(m.peak_pressure_kpa), 0)} kPa")

fig, ax = plt.subplots(figsize=(5, 3.2))
for name, (traj, _) in runs.items():
    ax.plot(traj.t, 1e3 * traj.x[:, 0], label=name)
ax.plot(traj.t, 1e3 * traj.x_desired[:, 0], "k--", label="desired")
ax.set(xlabel="t (s)", ylabel="ring B x (mm)", title="one patient, 2 N force noise")
ax.legend(fontsize=7)
fig.tight_layout()

# %% [markdown]
# With the patient known, the ring reaches the corrective position within the
# criterion; the peak pressure rises to what the torso's stiffness needs for 12 mm
# (K_T × 12 mm / 6 cm² ≈ 66 kPa on ring B) plus the transient. Over 1,000
# patients the fraction that meets both criteria, and how it falls with force noise, is
# in `results/patient/REPORT.md`.
