"""The closed loop around a plant outside JAX (MuJoCo, the FE torso, recorded data).

`run_closed_loop` runs the very `control_period` (sensors, faults, controller, safety
monitor) and the status bookkeeping that the scan of `simulate` runs, one period after
another; only the plant differs, and it is stepped on the host between two periods.

Each period is one compiled program (`_period_program`): the status of the plant's last
step (row k - 1 of the records), then period k's sensors and controller. Its inputs and
outputs are packed into single vectors (`_packing`): the run's fixed parameters, the
loop's carry (sensor, controller and guard states, the running status and the values of
row k that are known before the plant steps), the force tau_k that the plant needs now,
and row k - 1. A call per leaf would cost more than the period's computation (a control
period has ~90 leaves in and out: ~300 us of the ~400 us a period took as its own program).
"""

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._control import Controller, ControllerState
from ._faults import Faults
from ._one_kernel import one_kernel_call
from ._packing import Packing, packing_of
from ._safety import DEFAULT_MAX_PRESSURE_KPA, SafetyParams
from ._sensors import SensorLayout, SensorParams, SensorState, Signals
from ._simulate import GuardState, _pinned_flag, _status, control_init, control_period, guard_init
from ._types import STATUS_DIVERGED, STATUS_OK, Brace, State, Trajectory


class ClosedLoopRun(NamedTuple):
    """`run_closed_loop`'s result: the records of `simulate` and the plant's own."""

    trajectory: Trajectory  # full = (q, qd, measured wrench, tau), each (n, 18)
    extras: dict  # name -> (n, ...) arrays from plant.extras (e.g. the FE pads), else {}


class _Fixed(NamedTuple):
    """What a run holds fixed: the controller and the layers around it, the plant's brace."""

    controller: Controller
    sensors: SensorParams
    seed: jnp.ndarray  # () uint32
    safety: SafetyParams | None
    faults: Faults | None
    brace: Brace  # the plant's, for its stroke and force limits
    max_pressure_kpa: jnp.ndarray  # () the pad pressure above which a step is flagged


class _Row(NamedTuple):
    """One step's record (the plant's truth at step k, the command of period k and the
    status of the step that followed it)."""

    q: jnp.ndarray  # (18,) the plant's truth at step k
    qd: jnp.ndarray  # (18,)
    wrench: jnp.ndarray  # (18,)
    tau: jnp.ndarray  # (18,) N held over the step
    x_desired: jnp.ndarray  # (3,)
    x_virtual: jnp.ndarray  # (3,)
    force: jnp.ndarray  # (3,)
    theta_hat: jnp.ndarray  # (3, 3)
    flags: jnp.ndarray  # () FLAG_* bits; before the plant steps, the estimator's and guard's
    tau_abs_max: jnp.ndarray  # () from here on: the status of the plant's step
    stroke_abs_max: jnp.ndarray
    status: jnp.ndarray
    pressure_kpa: jnp.ndarray

    @classmethod
    def zeros(cls):
        """A row of zeros with each field's shape and dtype (status STATUS_OK)."""
        zero = np.zeros(())
        return cls(*[np.zeros(18)] * 4, *[np.zeros(3)] * 3, np.zeros((3, 3)), np.asarray(0), zero, zero,
                   np.asarray(STATUS_OK), zero)


_ROW_PACKING = packing_of(_Row.zeros())  # a record row as the period program returns it


class _Carry(NamedTuple):
    sensors: SensorState
    controller: ControllerState
    guard: GuardState | None
    status: jnp.ndarray  # () running status after the plant's last step
    row: _Row  # the record of the period just run, less the status of its step


def _control(fixed: _Fixed, layout: SensorLayout, sstate, cstate, guard, truth: Signals, k):
    """Period k's sensors and controller: (SensorState, ControllerState, GuardState, the
    period's part of its record)."""
    out = control_period(fixed.controller, fixed.sensors, layout, fixed.seed, sstate, cstate, truth, k,
                         fixed.safety, fixed.faults, guard)
    command, _, sstate, cstate = out[:4]
    guard = out[4] if guard is not None else None
    flags = _pinned_flag(fixed.controller.params, cstate)
    if guard is not None:
        flags = flags | guard.flags
    row = _Row.zeros()._replace(q=truth.q, qd=truth.qd, wrench=truth.wrench, tau=command.tau,
                                x_desired=command.x_desired, x_virtual=command.x_virtual,
                                force=command.force, theta_hat=command.theta_hat, flags=flags)
    return sstate, cstate, guard, row


@partial(jax.jit, static_argnames=("layout", "fixed_packing"))
def _initial_carry(fixed_flat, truth: Signals, *, layout: SensorLayout, fixed_packing: Packing) -> _Carry:
    """The carry before period 0, the plant at rest at `truth` (row: zeros)."""
    fixed = fixed_packing.unpack(fixed_flat)
    sstate, cstate = control_init(fixed.controller, layout, truth)
    guard = guard_init(fixed.safety, fixed.faults, sstate.filtered)
    return _Carry(sstate, cstate, guard, jnp.asarray(STATUS_OK), _Row.zeros())


@partial(jax.jit, static_argnames=("layout", "fixed_packing", "carry_packing"))
def _period_program(fixed_flat, carry_flat, truth: Signals, k, plant_failed, *, layout: SensorLayout,
                    fixed_packing: Packing, carry_packing: Packing):
    """The status of the plant's last step (ending row k - 1), then period k.

    truth: the plant's signals after its last step; plant_failed (): the step raised (truth
    is then the one before it and the state counts as non-finite). Returns (carry, (19,)
    [tau_k (N), status after step k - 1], row k - 1 packed). Period 0 has no last step: its
    row is meaningless and the status stays. Compiled as one XLA CPU function (`_one_kernel`):
    a period's few hundred small operations cost more to launch one by one than to compute
    (2026-12-21, 2 cores, the MuJoCo plant: ~0.75x the time per closed-loop step with the
    one-kernel torso callback; results/bench times the loop).
    """
    period = partial(_period, layout=layout, fixed_packing=fixed_packing, carry_packing=carry_packing)
    return one_kernel_call(period, fixed_flat, carry_flat, truth, k, plant_failed)


def _period(fixed_flat, carry_flat, truth: Signals, k, plant_failed, *, layout: SensorLayout,
            fixed_packing: Packing, carry_packing: Packing):
    """`_period_program`'s computation."""
    fixed, carry = fixed_packing.unpack(fixed_flat), carry_packing.unpack(carry_flat)
    last = carry.row
    mech_new = State(jnp.where(plant_failed, jnp.nan, truth.q), truth.qd)
    _, status, stroke, tau_abs, flags, pressure = _status(
        fixed.brace, last.q, last.tau, mech_new, carry.status, last.wrench, fixed.max_pressure_kpa)
    status = jnp.where(k > 0, status, carry.status)
    last = last._replace(flags=flags | last.flags, tau_abs_max=tau_abs, stroke_abs_max=stroke, status=status,
                         pressure_kpa=pressure)
    sstate, cstate, guard, row = _control(fixed, layout, carry.sensors, carry.controller, carry.guard, truth, k)
    new_carry = _Carry(sstate, cstate, guard, status, row)
    host = jnp.concatenate([row.tau, status[None].astype(row.tau.dtype)])
    return carry_packing.pack(new_carry), host, _ROW_PACKING.pack(last)


def run_closed_loop(plant, controller: Controller, n_steps: int, sensors: SensorParams,
                    layout: SensorLayout = SensorLayout(), seed=0, safety: SafetyParams | None = None,
                    faults: Faults | None = None) -> ClosedLoopRun:
    """The closed loop around any plant (`jaxbrace._plants`), one period after another.

    Runs the very `control_period` (sensors, then `controller_step`) that the scan of
    `simulate` runs; only the plant differs. The plant's dt must equal controller.dt.
    A plant that raises FloatingPointError, or a non-finite or absurd state, ends the run
    with STATUS_DIVERGED (the remaining records repeat the last state). safety, faults: the
    safety monitor and injected faults of `simulate` (`SimParams.safety`, `.faults`).
    """
    if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
        raise ValueError(f"run_closed_loop: n_steps must be a positive integer, got {n_steps!r}")
    if abs(plant.dt - controller.dt) > 1e-15:
        raise ValueError(f"plant dt {plant.dt} differs from the controller's dt {controller.dt}")
    p_max = DEFAULT_MAX_PRESSURE_KPA if safety is None else safety.max_pressure_kpa
    fixed = _Fixed(controller, sensors, np.asarray(seed, dtype=np.uint32), safety, faults, plant.brace,
                   np.asarray(p_max, dtype=np.float64))
    fixed_packing = packing_of(fixed)
    fixed_flat = fixed_packing.pack(fixed, xp=np)  # on the host: no device operation per leaf
    state, truth = plant.init()
    carry = _initial_carry(fixed_flat, truth, layout=layout, fixed_packing=fixed_packing)
    carry_packing = packing_of(carry)
    period = partial(_period_program, fixed_flat, layout=layout, fixed_packing=fixed_packing,
                     carry_packing=carry_packing)
    carry, host, _ = period(carry_packing.pack(carry), truth, 0, False)  # period 0: no last step
    host = np.asarray(host)  # the one wait per period: the plant needs tau now
    rows, extras = [], []
    for k in range(n_steps):
        extras.append(plant.extras(state) if hasattr(plant, "extras") else {})
        failed = False
        try:
            state, truth = plant.step(state, host[:18])
        except FloatingPointError:
            failed = True  # truth stays the one before the step
        carry, host, row = period(carry, truth, k + 1, failed)  # ends row k (the last: wasted period n)
        host = np.asarray(host)
        rows.append(row)
        if int(host[18]) == STATUS_DIVERGED:
            break
    return ClosedLoopRun(_trajectory(np.stack([np.asarray(r) for r in rows]), n_steps, controller.dt),
                         _extras(extras, n_steps))


def _trajectory(rows, n_steps: int, dt: float) -> Trajectory:
    """The Trajectory of the packed rows (m, W), m <= n_steps: a run that diverged at its
    last row repeats that row to n_steps."""
    rows = np.concatenate([rows, np.repeat(rows[-1:], n_steps - len(rows), axis=0)])
    r = _ROW_PACKING.unpack(rows)
    return Trajectory(t=np.arange(n_steps) * dt, x=r.q[:, 0::6], x_desired=r.x_desired, x_virtual=r.x_virtual,
                      force=r.force, theta_hat=r.theta_hat, tau_abs_max=r.tau_abs_max,
                      stroke_abs_max=r.stroke_abs_max, status=r.status, flags=r.flags,
                      pressure_kpa=r.pressure_kpa, full=(r.q, r.qd, r.wrench, r.tau))


def _extras(extras: list, n_steps: int) -> dict:
    """name -> (n_steps, ...) of the plant's per-step extras (the last repeated after a divergence)."""
    extras = extras + [extras[-1]] * (n_steps - len(extras))
    return {name: np.stack([e[name] for e in extras]) for name in extras[0]}
