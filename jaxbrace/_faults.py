"""Injected faults of the sensors and actuators, as data (`Faults`, array leaves).

A fault starts at its onset time (s; inf = never) and lasts to the end of the run,
except the latency spike, which lasts `latency_duration`. Faults act on the measurement
boundary: the sensor faults change what the controller (and the safety monitor) are
given, after `jaxbrace._sensors.sense`; the actuator faults change the force that reaches
the plant, after the controller and the safety monitor. The plant's truth is untouched.

    wrench dropout   the wrench channel reads 0 (a disconnected transducer)
    wrench stuck     the wrench reading holds its last value before the onset
    wrench bias      the wrench reading gains `wrench_bias` (18,) from the onset
    actuator         the actuators in `actuator_mask` (18,) give 0 N (`actuator_stuck` 0)
                     or hold their last force before the onset (`actuator_stuck` 1)
    latency spike    the whole measurement (pose, rate, wrench) freezes at its last value
                     before the onset for `latency_duration` s (a stalled bus), then is live again

`SimParams.faults = None` (the default) is no fault at all: the code path is absent.
"""

from typing import NamedTuple

import jax.numpy as jnp

from ._sensors import Signals

NEVER = jnp.inf


class Faults(NamedTuple):
    """Array leaves (vmappable over fault scenarios); times in s, inf = never."""

    wrench_dropout_onset: jnp.ndarray  # ()
    wrench_stuck_onset: jnp.ndarray  # ()
    wrench_bias_onset: jnp.ndarray  # ()
    wrench_bias: jnp.ndarray  # (18,) N, N m
    actuator_onset: jnp.ndarray  # ()
    actuator_mask: jnp.ndarray  # (18,) 1 = this actuator fails, 0 = healthy
    actuator_stuck: jnp.ndarray  # () 0 = failed actuators give zero force, 1 = they stick
    latency_onset: jnp.ndarray  # ()
    latency_duration: jnp.ndarray  # () s


class FaultState(NamedTuple):
    """The values the faults hold (stuck readings and forces, the frozen measurement)."""

    wrench_held: jnp.ndarray  # (18,) last wrench reading before the stuck onset
    tau_held: jnp.ndarray  # (18,) last actuator force before the actuator onset
    frozen: Signals  # last measurement before the latency spike


def no_faults() -> Faults:
    """Every onset at inf: a Faults that changes nothing (a template for `_replace`)."""
    f = lambda v: jnp.asarray(v, dtype=jnp.float64)
    return Faults(wrench_dropout_onset=f(NEVER), wrench_stuck_onset=f(NEVER),
                  wrench_bias_onset=f(NEVER), wrench_bias=jnp.zeros(18), actuator_onset=f(NEVER),
                  actuator_mask=jnp.zeros(18), actuator_stuck=f(0.0), latency_onset=f(NEVER),
                  latency_duration=f(0.0))


def fault_init(measurement0: Signals) -> FaultState:
    """The faults' state before period 0, from the first measurement."""
    return FaultState(wrench_held=measurement0.wrench, tau_held=jnp.zeros(18), frozen=measurement0)


def faulty_measurement(faults: Faults, state: FaultState, measurement: Signals, t):
    """The measurement the controller gets at time t (s): returns (Signals, FaultState)."""
    w = jnp.where(t >= faults.wrench_bias_onset, measurement.wrench + faults.wrench_bias,
                  measurement.wrench)
    stuck = t >= faults.wrench_stuck_onset
    held = jnp.where(stuck, state.wrench_held, w)
    w = jnp.where(stuck, held, w)
    w = jnp.where(t >= faults.wrench_dropout_onset, 0.0, w)
    out = measurement._replace(wrench=w)
    spike = (t >= faults.latency_onset) & (t < faults.latency_onset + faults.latency_duration)
    frozen = Signals(*(jnp.where(spike, a, b) for a, b in zip(state.frozen, out)))
    return frozen, state._replace(wrench_held=held, frozen=frozen)


def faulty_actuators(faults: Faults, state: FaultState, tau, t):
    """The actuator forces (18,) that reach the plant at time t: returns (tau, FaultState)."""
    failed = (t >= faults.actuator_onset) & (faults.actuator_mask > 0)
    broken = jnp.where(faults.actuator_stuck > 0, state.tau_held, 0.0)
    out = jnp.where(failed, broken, tau)
    return out, state._replace(tau_held=out)
