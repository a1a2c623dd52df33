"""The safety monitor between the controller and the actuators, in init/update form.

It sees what the controller sees (the measurement, `Signals`) and what the controller
asks for (its `Command`), never the plant. Each period it

 1. checks limits on the measurement: pad pressure |F_x| / CONTACT_AREA_M2 over
    `max_pressure_kpa` (default 112 kPa, the literature's upper bound for in-brace
    pressure), a leg's stroke |l(q) - l_0| (on the controller's own brace model) over
    `max_stroke`;
 2. checks for faults: a non-finite measurement, a jump of a measured x force over
    `max_wrench_jump` in one period, a wrench reading frozen bit for bit for
    `stale_periods` periods (a dropped-out, stuck or stalled sensor), the measured x
    pose more than `max_tracking_error` from the controller's virtual pose (a failed or
    stuck actuator, an obstruction);
 3. on the first limit or fault: **stops the move and releases**. From then on the
    commanded move is ignored; the brace is driven from the pose where it stopped to
    `safe_pose` (the start of the move by default, where the torso is at rest) along a
    cubic ramp of `release_time` s, by a PD law with gravity and Coriolis compensation on
    the controller's model, M (q_r'' + kd (q_r' - qd) + kp (q_r - q)) + C qd + G, and
    **without** the measured wrench fed forward: the brace stops pushing, the torso's own
    compliance unloads it, and a faulty force sensor cannot drive the release. The stop
    latches (a reset is a new run);
 4. saturates every actuator force to +-`max_force` (the actuators' rating), and reports
    when it did (FLAG_SATURATED).

With `monitor` = 0 it only reports (the flags of 1 and 2), and changes no force.

The frozen-reading rule needs `stale_periods` above the longest stretch a healthy sensor
reads bit-identical values: with a quantised force sensor (quantum >= 0.05 N) the
default 25 periods false-trip (docs/api/safety.md).

`SimParams.safety = None` (the default) is no monitor at all (the code path is absent, the
results are those of the loop without it); `default_safety(brace, reference)` gives the
monitor with the brace's limits.
"""

from typing import NamedTuple

import jax.numpy as jnp

from ._control import Command, x_of
from ._eom import actuator_forces_from_terms
from ._sensors import Signals
from ._types import (
    FLAG_PRESSURE_LIMIT,
    FLAG_SAFETY_STOP,
    FLAG_SATURATED,
    FLAG_SENSOR_FAULT,
    FLAG_STROKE_LIMIT,
    FLAG_TRACKING_FAULT,
    Brace,
)

CONTACT_AREA_M2 = 6e-4  # 6 cm^2 contact pad, paper Section 4.1 (as _metrics)
DEFAULT_MAX_PRESSURE_KPA = 112.0  # upper bound of in-brace pressure in the literature


class SafetyParams(NamedTuple):
    """Array leaves (differentiable where it makes sense, vmappable)."""

    max_force: jnp.ndarray  # (18,) N, actuator force saturation
    max_stroke: jnp.ndarray  # (18,) m, allowed |leg length - home length| before a stop
    home_lengths: jnp.ndarray  # (18,) m, the home leg lengths of the controller's brace model
    max_pressure_kpa: jnp.ndarray  # () kPa, pad pressure that stops the move
    max_wrench_jump: jnp.ndarray  # () N, largest plausible change of a measured x force per period
    stale_periods: jnp.ndarray  # () periods of a bit-identical wrench reading called a frozen sensor
    max_tracking_error: jnp.ndarray  # () m, |x_virtual - x_measured| called a tracking fault
    release_time: jnp.ndarray  # () s, duration of the ramp to the safe pose
    safe_pose: jnp.ndarray  # (18,) q the brace releases to
    hold_kp: jnp.ndarray  # (18,) 1/s^2, PD of the release
    hold_kd: jnp.ndarray  # (18,) 1/s
    monitor: jnp.ndarray  # () 1.0 = act (stop, release, saturate); 0.0 = only report the flags


class SafetyState(NamedTuple):
    """What the monitor remembers between periods (init/update pattern)."""

    stopped: jnp.ndarray  # () bool, latched
    stop_time: jnp.ndarray  # () s (inf before a stop)
    stop_pose: jnp.ndarray  # (18,) measured pose at the stop
    last_force: jnp.ndarray  # (3,) the previous measured x forces
    stale_count: jnp.ndarray  # () consecutive periods of a bit-identical wrench reading
    cause: jnp.ndarray  # () int, flags of the period that caused the stop (0 before)


def default_safety(brace: Brace, reference=None, *, max_pressure_kpa=DEFAULT_MAX_PRESSURE_KPA,
                   max_wrench_jump=20.0, stale_periods=25, max_tracking_error=0.01,
                   release_time=1.0, hold_kp=None, hold_kd=None, monitor=True) -> SafetyParams:
    """The monitor with the brace's force and stroke limits; safe pose = the start of the
    move (`reference.initial_offset`, else home). PD gains default to 400 1/s^2, 40 1/s
    (critically damped, 20 rad/s)."""
    f = lambda v, shape=(): jnp.broadcast_to(jnp.asarray(v, dtype=jnp.float64), shape)
    safe = jnp.zeros(18) if reference is None else jnp.asarray(reference.initial_offset)
    return SafetyParams(
        max_force=f(brace.max_force, (18,)), max_stroke=f(brace.stroke, (18,)),
        home_lengths=f(brace.home_lengths, (18,)),
        max_pressure_kpa=f(max_pressure_kpa), max_wrench_jump=f(max_wrench_jump),
        stale_periods=f(stale_periods), max_tracking_error=f(max_tracking_error),
        release_time=f(release_time), safe_pose=safe,
        hold_kp=f(400.0 if hold_kp is None else hold_kp, (18,)),
        hold_kd=f(40.0 if hold_kd is None else hold_kd, (18,)), monitor=f(1.0 if monitor else 0.0))


def safety_init(measurement0: Signals) -> SafetyState:
    """The monitor's state before period 0, from the first measurement (not stopped)."""
    return SafetyState(stopped=jnp.asarray(False), stop_time=jnp.asarray(jnp.inf),
                       stop_pose=measurement0.q, last_force=x_of(measurement0.wrench),
                       stale_count=jnp.asarray(0.0), cause=jnp.asarray(0))


def _ramp(s):
    """Cubic 0 -> 1 on s in [0, 1] and its first two derivatives (per unit s)."""
    s = jnp.clip(s, 0.0, 1.0)
    return 3 * s**2 - 2 * s**3, 6 * s - 6 * s**2, 6 - 12 * s


def safety_update(params: SafetyParams, state: SafetyState, measurement: Signals, command: Command, t):
    """One period at time t (s): returns (Command with the tau to apply, SafetyState, flags).

    flags: int, the FLAG_* bits of this period (limits and faults seen, a stop, saturation).
    """
    q, qd, wrench = measurement
    finite = jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(qd)) & jnp.all(jnp.isfinite(wrench))
    fx = x_of(wrench)
    pressure = jnp.max(jnp.abs(fx)) / CONTACT_AREA_M2 / 1e3
    stroke = jnp.abs(command.terms.lengths - params.home_lengths)
    over_pressure = pressure > params.max_pressure_kpa
    over_stroke = jnp.any(stroke > params.max_stroke)
    jump = jnp.max(jnp.abs(fx - state.last_force)) > params.max_wrench_jump
    same = jnp.all(fx == state.last_force)
    stale_count = jnp.where(same, state.stale_count + 1.0, 0.0)
    frozen = stale_count >= params.stale_periods
    tracking = jnp.max(jnp.abs(command.x_virtual - x_of(q))) > params.max_tracking_error
    sensor_fault = ~finite | jump | frozen
    seen = (jnp.where(over_pressure, FLAG_PRESSURE_LIMIT, 0) | jnp.where(over_stroke, FLAG_STROKE_LIMIT, 0)
            | jnp.where(sensor_fault, FLAG_SENSOR_FAULT, 0) | jnp.where(tracking, FLAG_TRACKING_FAULT, 0))
    act = params.monitor > 0
    trigger = (seen != 0) & ~state.stopped & act
    stopped = state.stopped | trigger
    stop_time = jnp.where(trigger, t, state.stop_time)
    stop_pose = jnp.where(trigger, jnp.where(finite, q, state.stop_pose), state.stop_pose)

    # release: cubic ramp from the stop pose to the safe pose, PD + C qd + G, no wrench feed-forward
    T = params.release_time
    s, ds, dds = _ramp((t - stop_time) / T)
    s = jnp.where(stopped, s, 0.0)
    delta = params.safe_pose - stop_pose
    q_r, qd_r, qdd_r = stop_pose + s * delta, ds / T * delta, dds / T**2 * delta
    q_s, qd_s = jnp.where(finite, q, stop_pose), jnp.where(finite, qd, 0.0)
    acc = qdd_r + params.hold_kd * (qd_r - qd_s) + params.hold_kp * (q_r - q_s)
    terms = command.terms
    release = actuator_forces_from_terms(terms, terms.mass @ acc + terms.bias)
    tau = jnp.where(stopped, release, command.tau)

    tau_out = jnp.where(act, jnp.clip(tau, -params.max_force, params.max_force), tau)
    saturated = jnp.any(tau_out != tau)
    flags = seen | jnp.where(stopped, FLAG_SAFETY_STOP, 0) | jnp.where(saturated, FLAG_SATURATED, 0)
    new = SafetyState(stopped=stopped, stop_time=stop_time, stop_pose=stop_pose,
                      last_force=jnp.where(finite, fx, state.last_force), stale_count=stale_count,
                      cause=jnp.where(trigger, seen, state.cause))
    return command._replace(tau=tau_out), new, flags

