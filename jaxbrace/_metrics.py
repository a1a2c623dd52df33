"""Metrics of a closed-loop run, per ring (x direction).

Mean percentage errors follow the paper's Table 5, mean((desired - actual) / desired)
* 100, taken as the mean of the absolute value over all time steps. For the position
the desired value is zero at the start, so the error is normalised by the commanded
displacement |dx_d| (12 mm) rather than by x_d(t).
"""

from typing import NamedTuple

import jax.numpy as jnp

from ._control import ControllerParams
from ._types import (
    FLAG_ESTIMATOR_PINNED,
    FLAG_ESTIMATOR_UNPHYSICAL,
    FLAG_NONFINITE_METRIC,
    INVALID_FLAGS,
    STATUS_DIVERGED,
    Trajectory,
    combine_flags,
)

# The RLS estimates are judged (<= 0: unphysical; trace(P) at its bound) only after this
# much of the run: they start from theta0 and swing while the first samples come in.
ESTIMATOR_WARMUP_S = 0.5
PINNED_FRACTION = 0.5  # trace(P) at its bound for more than this share of the judged steps

CONTACT_AREA_M2 = 6e-4  # 6 cm^2 contact pad, paper Section 4.1


class Metrics(NamedTuple):
    """Each field (3,) per ring unless noted; percentages in %, forces in N, pressure in kPa."""

    position_mpe: jnp.ndarray
    mass_mpe: jnp.ndarray
    damping_mpe: jnp.ndarray
    stiffness_mpe: jnp.ndarray
    position_rms_mm: jnp.ndarray
    position_final_error_pct: jnp.ndarray
    mass_final: jnp.ndarray  # final estimates M^, C^, K^
    damping_final: jnp.ndarray
    stiffness_final: jnp.ndarray
    peak_force: jnp.ndarray
    final_force: jnp.ndarray
    peak_pressure_kpa: jnp.ndarray
    final_pressure_kpa: jnp.ndarray
    peak_actuator_force: jnp.ndarray  # () N
    peak_stroke_mm: jnp.ndarray  # () mm
    status: jnp.ndarray  # () int, final status (STATUS_*; the worst seen)
    status_flags: jnp.ndarray  # () int, FLAG_* bits of what happened (`jb.flag_names`)


def compute_metrics(traj: Trajectory, ctrl: ControllerParams, displacement_x) -> Metrics:
    """Metrics from a Trajectory; displacement_x (3,) the commanded x move (m)."""
    scale = jnp.abs(displacement_x)
    pos_err = traj.x_desired - traj.x
    desired = jnp.stack([ctrl.desired_mass, ctrl.desired_damping, ctrl.desired_stiffness], -1)
    imp_err = jnp.abs((desired - traj.theta_hat) / desired) * 100  # (n, 3, 3)
    force = jnp.abs(traj.force)
    m = Metrics(
        position_mpe=jnp.mean(jnp.abs(pos_err), axis=0) / scale * 100,
        mass_mpe=jnp.mean(imp_err[:, :, 0], axis=0),
        damping_mpe=jnp.mean(imp_err[:, :, 1], axis=0),
        stiffness_mpe=jnp.mean(imp_err[:, :, 2], axis=0),
        position_rms_mm=jnp.sqrt(jnp.mean(pos_err**2, axis=0)) * 1e3,
        position_final_error_pct=jnp.abs(pos_err[-1]) / scale * 100,
        mass_final=traj.theta_hat[-1, :, 0],
        damping_final=traj.theta_hat[-1, :, 1],
        stiffness_final=traj.theta_hat[-1, :, 2],
        peak_force=jnp.max(force, axis=0),
        final_force=force[-1],
        peak_pressure_kpa=jnp.max(force, axis=0) / CONTACT_AREA_M2 / 1e3,
        final_pressure_kpa=force[-1] / CONTACT_AREA_M2 / 1e3,
        peak_actuator_force=jnp.max(traj.tau_abs_max),
        peak_stroke_mm=jnp.max(traj.stroke_abs_max) * 1e3,
        status=traj.status[-1],
        status_flags=jnp.asarray(0),
    )
    return m._replace(status_flags=_run_flags(traj, m))


def _run_flags(traj: Trajectory, m: Metrics):
    """The run's flags: the OR of the steps' flags, the estimator's checks after the warm-up
    and whether every metric is finite."""
    flags = combine_flags(traj.flags & ~FLAG_ESTIMATOR_PINNED)
    judged = traj.t >= ESTIMATOR_WARMUP_S  # (n,)
    unphysical = jnp.any(judged[:, None, None] & ~(traj.theta_hat > 0))
    n_pinned = jnp.sum((judged & ((traj.flags & FLAG_ESTIMATOR_PINNED) != 0)).astype(jnp.float64))
    pinned = n_pinned > PINNED_FRACTION * jnp.sum(judged.astype(jnp.float64))
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in m[:-2]]))
    return (flags | jnp.where(unphysical, FLAG_ESTIMATOR_UNPHYSICAL, 0)
            | jnp.where(pinned, FLAG_ESTIMATOR_PINNED, 0) | jnp.where(finite, 0, FLAG_NONFINITE_METRIC))


def is_diverged(metrics: Metrics):
    return metrics.status == STATUS_DIVERGED


def is_valid(metrics: Metrics):
    """True where a run's numbers mean something: not diverged and every metric finite."""
    return (metrics.status != STATUS_DIVERGED) & ((metrics.status_flags & INVALID_FLAGS) == 0)
