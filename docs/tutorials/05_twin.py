# %% [markdown]
# # The controller on the MuJoCo twin with the FE torso
#
# The controller sees only measurements, so it can be closed around a plant it has never
# seen. `jb.FEPlant` is the MuJoCo twin of the brace (massless legs, force-controlled)
# pressing a flexcomp finite-element torso through 18 contact pads; the measured wrench
# per ring is the sum of its pads' contact forces. `jb.run_closed_loop` runs the same
# sensor and controller step as `jb.simulate`, one period after another. A coarse mesh
# and a short move keep this tutorial to a minute or two; `jaxbrace closed-loop` runs
# the full study.

# %%
import matplotlib.pyplot as plt
import numpy as np

import jaxbrace as jb
from jaxbrace import twin
from jaxbrace.twin import fe_torso

setup = jb.load_setup(controller="pic")
brace = twin.massless_limbs(setup.params.brace)   # the twin's legs carry no mass
dt, move, hold = 2e-3, 0.6, 0.4
n_steps = int(round((move + hold) / dt))
displacement = np.zeros(18)
displacement[0] = -0.012                           # ring B only, -12 mm in x
params = setup.params._replace(brace=brace, reference=jb.make_reference(displacement, move))
scenario = jb.Scenario(controller="pic", n_steps=n_steps, dt=dt)

plant = jb.FEPlant(brace, dt, shape=fe_torso.TorsoShape(n_cross=2, n_height=4))
run = jb.run_closed_loop(plant, jb.make_controller(params, scenario), n_steps, params.sensors,
                         scenario.sensors, params.seed)
traj = run.trajectory
print("status:", jb.STATUS_NAMES[int(traj.status[-1])])
print(f"ring B: x = {1e3 * traj.x[-1, 0]:.2f} mm (desired {1e3 * traj.x_desired[-1, 0]:.1f}), "
      f"measured force {traj.force[-1, 0]:.1f} N")

# %% [markdown]
# The same controller on the analytic torso (Eq. 26, the paper's stiffness) for
# comparison. The FE torso is a different patient: its stiffness under the pads is
# whatever the mesh and its modulus make it, so the ring settles elsewhere.

# %%
analytic, _ = jb.simulate(setup.params._replace(reference=params.reference), scenario)
x_fe = 1e3 * np.asarray(traj.x)[-50:, 0].mean()
f_fe = np.asarray(traj.force)[-50:, 0].mean()
print(f"FE torso: x = {x_fe:.2f} mm, F = {f_fe:.1f} N -> secant stiffness {abs(f_fe / x_fe) * 1e3:.0f} N/m")
print(f"analytic: x = {1e3 * analytic.x[-1, 0]:.2f} mm, F = {analytic.force[-1, 0]:.1f} N")

fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
ax[0].plot(traj.t, 1e3 * np.asarray(traj.x)[:, 0], label="FE torso (MuJoCo)")
ax[0].plot(analytic.t, 1e3 * analytic.x[:, 0], label="analytic torso (JAX)")
ax[0].plot(traj.t, 1e3 * np.asarray(traj.x_desired)[:, 0], "k--", label="desired")
ax[0].set(xlabel="t (s)", ylabel="ring B x (mm)")
ax[0].legend(fontsize=7)
ax[1].plot(traj.t, np.asarray(traj.force)[:, 0], label="FE: sum of pad forces")
ax[1].plot(analytic.t, analytic.force[:, 0], label="analytic: Eq. (26)")
ax[1].set(xlabel="t (s)", ylabel="measured x force (N)")
ax[1].legend(fontsize=7)
fig.tight_layout()
