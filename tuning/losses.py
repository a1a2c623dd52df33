"""Differentiable losses on a closed-loop Trajectory.

Every term is a scalar (mean over the three rings), differentiable in every parameter
of the rollout (absolute values and hinges have sub-gradients; the time integrals keep
them smooth enough for Adam):

- position_mpe   mean_t |x_d - x| / |dx| * 100, the paper's Table 5 position error (%);
- position_rms   sqrt(mean_t (x_d - x)^2) (mm);
- mass_mpe, damping_mpe, stiffness_mpe
                 mean_t |theta_d - theta^| / theta_d * 100 of the RLS estimates (%);
- pressure, actuator_force, stroke
                 mean_t ((v - v_max) / v_max)_+^2, squared hinge on the interaction
                 pressure (|F| / 6 cm^2), max |tau| and max |stroke| per step;
- diverged       1 when the rollout's status is STATUS_DIVERGED, else 0 (a constant:
                 it moves the value, not the gradient, so optimisers see a diverged
                 run as bad while the gradient stays finite).

`total(terms, weights)` is the weighted sum with the weights of config [loss].
"""

import jax.numpy as jnp

import jaxbrace as jb

TERMS = ("position_mpe", "position_rms", "mass_mpe", "damping_mpe", "stiffness_mpe",
         "pressure", "actuator_force", "stroke")
WEIGHT_OF = {"diverged": "divergence"}


def _hinge2(value, limit):
    return jnp.mean(jnp.maximum(value / limit - 1.0, 0.0) ** 2)


def loss_terms(traj: jb.Trajectory, params: jb.SimParams, scenario: jb.Scenario,
               pressure_kpa: float) -> dict:
    """Dict of scalar loss terms (see module doc) of one rollout."""
    ctrl, brace = params.controller, params.brace
    disp_x = jnp.abs(params.reference.displacement[jnp.asarray(jb.X_INDICES)])
    pos_err = traj.x_desired - traj.x  # (n, 3)
    desired = jnp.stack([ctrl.desired_mass, ctrl.desired_damping, ctrl.desired_stiffness], -1)
    imp = jnp.abs((desired - traj.theta_hat) / desired) * 100  # (n, 3, 3)
    pressure = jnp.abs(traj.force) / jb.CONTACT_AREA_M2 / 1e3  # (n, 3) kPa
    return dict(
        position_mpe=jnp.mean(jnp.mean(jnp.abs(pos_err), axis=0) / disp_x * 100),
        position_rms=jnp.mean(jnp.sqrt(jnp.mean(pos_err**2, axis=0) + 1e-30)) * 1e3,
        mass_mpe=jnp.mean(imp[:, :, 0]),
        damping_mpe=jnp.mean(imp[:, :, 1]),
        stiffness_mpe=jnp.mean(imp[:, :, 2]),
        pressure=_hinge2(pressure, pressure_kpa),
        actuator_force=_hinge2(traj.tau_abs_max, jnp.min(brace.max_force)),
        stroke=_hinge2(traj.stroke_abs_max, jnp.min(brace.stroke)),
        diverged=(traj.status[-1] == jb.STATUS_DIVERGED).astype(jnp.float64),
    )


def total(terms: dict, weights: dict):
    """Weighted sum of the terms; weights keyed as config [loss]."""
    out = 0.0
    for name, value in terms.items():
        w = weights.get(WEIGHT_OF.get(name, name), 0.0)
        if w:
            out = out + w * value
    return out


def cvar(losses, alpha: float):
    """Conditional value at risk: mean of the worst (1 - alpha) fraction (at least one)."""
    n = losses.shape[0]
    k = max(1, int(round((1.0 - alpha) * n)))
    return jnp.mean(jnp.sort(losses)[-k:])
