"""Per-patient gradient tuning of PIC with a force feedforward (kind "pic_feedforward") on
the identified torso only (issue 12, item 3).

The tuned quantities per ring are log factors u (3, 6) on the desired impedance
[M_d, C_d, K_d] (of `params.controller`) and on the feedforward [M^, C^, K^] (the
identified torso, `theta_hat`): M_d = M_d0 exp(u[:, 0]), ..., F_ref's K^ = K^0 exp(u[:, 5]).
The loss is computed on a closed-loop rollout (`jb.simulate`, the sensors of `params`, a
seed of its own) of the *identified* patient: the torso's x parameters are theta_hat (M,
C clipped at 0), never the true ones. Its terms, each 1 where its criterion is just met:

* position: (|mean of x_d - x over the last `settle_steps`| / tol)^2 per ring, plus the
  same of the RMS error over the hold after the move (more samples: less fitting of one
  noise realisation);
* impedance: (softplus-hinge of rms(x_v - x) / |move| over 1 %)^2, rms(x_v - x) the
  distance between the pose the desired impedance prescribes (the admittance's x_v,
  Eq. 28) and the pose the brace reaches, over the run;
* pressure: (softplus-hinge of the smooth peak pad pressure / limit over 1)^2 x weight,
  the plant's pad pressure of the rollout (`Trajectory.pressure_kpa`).

`tune_feedforward` runs a fixed number of Adam steps (optax) from u = 0 (the untuned
identified feedforward) and returns the u of the lowest loss seen, so the tuned
controller is never worse than the untuned one *on the tuning loss*; vmappable over
patients.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._control import X_INDICES, ControllerParams
from ._identification import with_torso_x


class TuningTargets(NamedTuple):
    """Criteria of the tuning loss (array leaves)."""

    position_tol_m: jnp.ndarray  # () final position error criterion (m), e.g. 4 % of the move
    pressure_limit_kpa: jnp.ndarray  # () peak pad pressure limit (kPa)
    # defaults are Python floats: an array default would start the JAX backend at import
    impedance_tol: jnp.ndarray | float = 0.01  # () rms(x_v - x) / |move| criterion
    pressure_weight: jnp.ndarray | float = 100.0  # weight of the pressure term


def tuned_controller(ctrl: ControllerParams, theta_hat, u) -> ControllerParams:
    """ctrl with M_d, C_d, K_d scaled by exp(u[:, :3]) and feedforward theta_hat (3, 3)
    [M^, C^, K^] scaled by exp(u[:, 3:]); u (3, 6)."""
    f = jnp.exp(u)
    return ctrl._replace(desired_mass=ctrl.desired_mass * f[:, 0],
                         desired_damping=ctrl.desired_damping * f[:, 1],
                         desired_stiffness=ctrl.desired_stiffness * f[:, 2],
                         feedforward=theta_hat * f[:, 3:])


def identified_model(params, theta_hat):
    """params whose torso x parameters are the identified theta_hat (3, 3), M and C >= 0
    (a noisy least-squares M^ can be negative; a negative torso mass is no model)."""
    th = theta_hat.at[:, :2].set(jnp.maximum(theta_hat[:, :2], 0.0))
    return params._replace(torso=with_torso_x(params.torso, th))


def _soft_hinge(z, sharpness=20.0):
    """A smooth max(z, 0) (softplus); ~0 for z < -0.2 at the default sharpness."""
    return jax.nn.softplus(sharpness * z) / sharpness


def tuning_terms(u, params, scenario, theta_hat, targets: TuningTargets, settle_steps: int,
                 hold_from: int):
    """dict of the loss terms (each ()) of u (3, 6) on a rollout of the identified patient.

    params: the run as the controller's designer knows it (brace, sensors, reference,
    controller with its untuned impedance); scenario: kind "pic_feedforward"; hold_from:
    the first period after the move (position RMS over [hold_from, n_steps)).
    """
    from ._simulate import simulate_trajectory

    model = identified_model(params, theta_hat)
    p = model._replace(controller=tuned_controller(params.controller, theta_hat, u))
    traj = simulate_trajectory(p, scenario._replace(record_full=False))
    move = jnp.abs(params.reference.displacement[jnp.asarray(X_INDICES)])
    err = traj.x_desired - traj.x
    settled = jnp.mean(err[-settle_steps:], axis=0)
    hold_rms = jnp.sqrt(jnp.mean(err[hold_from:] ** 2, axis=0))
    position = jnp.mean((settled / targets.position_tol_m) ** 2 + (hold_rms / targets.position_tol_m) ** 2)
    imp = jnp.sqrt(jnp.mean((traj.x_virtual - traj.x) ** 2, axis=0)) / move
    impedance = jnp.mean(_soft_hinge(imp / targets.impedance_tol - 1.0) ** 2)
    sharp = 0.5  # 1/kPa: smooth peak within ~1 kPa of the max over 2500 samples... roughly
    peak = jax.scipy.special.logsumexp(sharp * traj.pressure_kpa) / sharp
    pressure = targets.pressure_weight * _soft_hinge(peak / targets.pressure_limit_kpa - 1.0) ** 2
    return dict(position=position, impedance=impedance, pressure=pressure,
                loss=position + impedance + pressure, settled_error_m=jnp.abs(settled),
                impedance_error=imp, peak_pressure_kpa=jnp.max(traj.pressure_kpa))


def tuning_loss(u, params, scenario, theta_hat, targets: TuningTargets, settle_steps: int, hold_from: int):
    """The scalar tuning loss of u (3, 6) (`tuning_terms`'s "loss")."""
    return tuning_terms(u, params, scenario, theta_hat, targets, settle_steps, hold_from)["loss"]


class TuningResult(NamedTuple):
    """Outcome of `tune_feedforward` for one patient."""

    u: jnp.ndarray  # (3, 6) log factors of the lowest loss seen
    controller: ControllerParams  # the tuned controller (desired impedance and feedforward)
    loss_initial: jnp.ndarray  # () loss at u = 0 (the untuned identified feedforward)
    loss_final: jnp.ndarray  # () loss at u
    history: jnp.ndarray  # (iters,) loss at each Adam iterate


def tune_feedforward(params, scenario, theta_hat, targets: TuningTargets, settle_steps: int,
                     hold_from: int, iters: int = 8, learning_rate: float = 0.05,
                     max_log_factor: float = 1.0) -> TuningResult:
    """Adam (optax) on `tuning_loss` from u = 0, `iters` gradient steps (reverse mode: set
    scenario.remat=True for the memory); u is clipped to +-max_log_factor (a factor e of the
    untuned value at most). Returns the lowest-loss iterate (the start included)."""
    import optax

    vg = jax.value_and_grad(tuning_loss)
    opt = optax.adam(learning_rate)
    u0 = jnp.zeros((3, 6))

    def body(carry, _):
        u, state, best_u, best = carry
        val, g = vg(u, params, scenario, theta_hat, targets, settle_steps, hold_from)
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        better = val < best  # nan compares False
        best_u, best = jnp.where(better, u, best_u), jnp.where(better, val, best)
        upd, state = opt.update(g, state, u)
        u = jnp.clip(optax.apply_updates(u, upd), -max_log_factor, max_log_factor)
        return (u, state, best_u, best), val

    with jax.numpy_dtype_promotion("standard"):  # optax's step count is an int32
        carry = (u0, opt.init(u0), u0, jnp.asarray(jnp.inf))
        (u_last, _, best_u, best), history = jax.lax.scan(body, carry, None, length=iters)
    # the last iterate is evaluated too (one more forward rollout, no gradient)
    last = tuning_loss(u_last, params, scenario, theta_hat, targets, settle_steps, hold_from)
    better = last < best
    best_u, best = jnp.where(better, u_last, best_u), jnp.where(better, last, best)
    return TuningResult(best_u, tuned_controller(params.controller, theta_hat, best_u), history[0], best,
                        history)
