"""The closed-loop rollout: plant -> sensors -> controller -> actuators -> plant, one `lax.scan`.

`simulate(params, scenario)` runs the JAX plant (brace + analytic torso, `_plants`), the
sensor models (`_sensors`) and the controller (`_control.controller_step`, the same step
that drives the plants outside JAX in `_closed_loop.run_closed_loop`). Every gain, impedance, torso,
brace and sensor parameter, the move (`params.reference`) and the noise seed live in
`params` as array leaves, so the same compiled function serves any of them and can be
`jax.grad`-ed and `jax.vmap`-ed; `scenario` holds only the structure (controller kind,
horizon, dt, integrator, sensor latencies, flags) and is static.

The controller's model of the brace is `params.model` (a `ControllerModel`); None is the
perfect-model default: the controller's IDC model is the plant's brace, torso mass
unknown to it. Only then, and with exact pose and velocity sensors, does the plant reuse
the controller's M, C qd + G, J (the same numbers at the same state) instead of
evaluating them again.

Order of one control period k (zero-order hold of the actuator forces over dt):
 1. the plant's truth at step k: q, qd and the interaction wrench (for the analytic torso
    with the mean acceleration of the previous period, what a sampled force sensor sees);
 2. sensors -> measurement (then the injected sensor faults, `params.faults`);
 3. controller -> Command (then the safety monitor, `params.safety`, and the injected
    actuator faults) -> tau; 4. plant step; status bookkeeping.
With `params.safety` and `params.faults` None (the default) steps 2-3 are exactly the
sensors and the controller: the results are those of the loop before either existed.

Status per trajectory: STATUS_OK, STATUS_LIMIT (an actuator force or stroke limit was
exceeded at some step; the run continues) or STATUS_DIVERGED (non-finite or absurd
state; the state is frozen from then on, so one bad sample never spreads NaN through a
batch). Beside it, per step, the FLAG_* bits of `_types.py` (`Trajectory.flags`): force,
stroke, pad pressure (the plant's, over `max_pressure_kpa(params)`), diverged, the RLS
covariance at its bound, and what the safety monitor saw and did; `compute_metrics`
folds them into `Metrics.status_flags` with its own checks.
"""

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._control import (
    ACCELERATION_SOURCES,
    CONTROLLERS,
    Controller,
    ControllerModel,
    ControllerParams,
    ControllerState,
    controller_init,
    controller_step,
    x_of,
)
from ._devices import rollout_compiler_options, rollout_one_kernel
from ._faults import FaultState, Faults, fault_init, faulty_actuators, faulty_measurement
from ._kinematics import leg_lengths
from ._linalg import SOLVE_FACTORS, contraction_tangents
from ._metrics import compute_metrics
from ._one_kernel import (one_kernel_call, one_kernel_checkpoint, one_kernel_forward,
                          one_reverse_pass_here, traced_in_batch_minor)
from ._packing import packing_of
from ._plants import PlantState, jax_plant_init, jax_plant_step
from ._sensors import (SensorLayout, SensorNoise, SensorParams, SensorState, Signals, sense, sensor_init,
                       sensor_noise)
from ._safety import CONTACT_AREA_M2, DEFAULT_MAX_PRESSURE_KPA, SafetyParams, SafetyState, safety_init, safety_update
from ._trajectory import Reference, check_reference
from ._types import (
    FLAG_DIVERGED,
    FLAG_ESTIMATOR_PINNED,
    FLAG_FORCE_LIMIT,
    FLAG_PRESSURE_LIMIT,
    FLAG_STROKE_LIMIT,
    STATUS_DIVERGED,
    STATUS_LIMIT,
    STATUS_OK,
    Brace,
    State,
    Torso,
    Trajectory,
)


# A state beyond these is called diverged (the brace's workspace is a few cm and rad).
_MAX_TRANSLATION = 0.2  # m
_MAX_ROTATION = 1.0  # rad


class SimParams(NamedTuple):
    """Everything a run depends on that is data (array leaves only)."""

    brace: Brace  # the plant's brace
    torso: Torso  # the plant's torso
    controller: ControllerParams  # gains, desired impedance, RLS
    reference: Reference  # the commanded move
    seed: jnp.ndarray  # () uint32, seed of the sensor noise and dropout (folded with k)
    sensors: SensorParams  # sensor models between plant and controller
    model: ControllerModel | None = None  # the controller's own model; None = perfect (see above)
    safety: SafetyParams | None = None  # the safety monitor (`_safety`); None = none, 112 kPa flag limit
    faults: Faults | None = None  # injected sensor and actuator faults (`_faults`); None = none




class Scenario(NamedTuple):
    """Static structure of a run (hashable: Python scalars, strings and tuples only)."""

    controller: str = "npic"  # one of CONTROLLERS
    n_steps: int = 4000
    dt: float = 1e-3
    integrator: str = "semi_implicit_euler"
    acceleration_source: str = "model"
    record_full: bool = False  # also record q, qd, qdd, tau (18,) per step
    remat: bool = False  # for reverse mode only: each period checkpointed, with contraction
    # derivatives of the small products and the solves (`contraction_tangents`; forward mode
    # through it raises a TypeError: use remat=False for jvp / jacfwd). Per kernel (a batch, or
    # $JAXBRACE_ROLLOUT_PRESET=fast_compile): jax.checkpoint keeping the carry and the two
    # linear solves' results and factors per step (~4 kB); a single gradient (`simulate`):
    # the step's linearisation and, in the backward pass, its transpose one XLA CPU function
    # each, keeping the linearisation (~32 kB per step) up to 256 MiB, or else the carry,
    # recomputing it (`_one_kernel.one_kernel_checkpoint`)
    sensors: SensorLayout = SensorLayout()  # latencies, exact pose and velocity


class GuardState(NamedTuple):
    """State of the layers around the controller: the safety monitor and the injected faults
    (each None when absent), and the monitor's flags of the last period."""

    safety: SafetyState | None
    faults: FaultState | None
    flags: jnp.ndarray  # () int


class LoopState(NamedTuple):
    plant: PlantState
    truth: Signals  # the plant's signals at the current step
    sensors: SensorState
    controller: ControllerState
    status: jnp.ndarray  # () int
    guard: GuardState | None = None  # None without safety monitor and faults


def _check_scenario(scenario: Scenario):
    if scenario.controller not in CONTROLLERS:
        raise ValueError(f"scenario.controller: {scenario.controller!r} is not one of {CONTROLLERS}")
    if scenario.acceleration_source not in ACCELERATION_SOURCES:
        raise ValueError(f"scenario.acceleration_source: {scenario.acceleration_source!r} "
                         f"is not one of {ACCELERATION_SOURCES}")
    if not (scenario.n_steps > 0 and scenario.dt > 0):
        raise ValueError("scenario: n_steps and dt must be positive")
    lat = scenario.sensors.latency
    if len(lat) != 3 or not all(isinstance(n, int) and n >= 0 for n in lat):
        raise ValueError(f"scenario.sensors.latency: expected 3 integers >= 0, got {lat!r}")


def perfect_model(brace: Brace) -> ControllerModel:
    """The controller's model when it knows the brace exactly and not the torso mass."""
    return ControllerModel(brace=brace, torso_mass=jnp.zeros((3, 6)))


def make_controller(params: SimParams, scenario: Scenario) -> Controller:
    """The Controller of a run: params.controller, params.model (None: `perfect_model` of the
    plant's brace), params.reference, and the scenario's kind, dt and e'' source."""
    model = perfect_model(params.brace) if params.model is None else params.model
    return Controller(params.controller, model, params.reference, kind=scenario.controller,
                      dt=scenario.dt, acceleration_source=scenario.acceleration_source)


def control_period(ctrl: Controller, sensors: SensorParams, layout: SensorLayout, seed,
                   sstate: SensorState, cstate: ControllerState, truth: Signals, k,
                   safety: SafetyParams | None = None, faults: Faults | None = None,
                   guard: GuardState | None = None, noise: SensorNoise | None = None):
    """Sensors, (sensor faults,) controller, (safety monitor, actuator faults) for period k.

    noise: the sensors' draws of period k, `sensor_noise(layout, seed, k)` (None: drawn here).

    Returns (Command, measurement, SensorState, ControllerState), and the new GuardState
    as a fifth element when `guard` (from `guard_init`) is given; Command.tau is the force
    that reaches the plant. The one code path of `simulate` and of `run_closed_loop`.
    """
    if noise is None:
        noise = sensor_noise(layout, seed, k)
    measurement, sstate = sense(sensors, layout, sstate, truth, noise)
    if guard is None:
        command, cstate = controller_step(ctrl, cstate, measurement, k)
        return command, measurement, sstate, cstate
    t = jnp.asarray(k, dtype=jnp.float64) * ctrl.dt
    fstate, sfstate, flags = guard.faults, guard.safety, jnp.asarray(0)
    if faults is not None:
        measurement, fstate = faulty_measurement(faults, fstate, measurement, t)
    command, cstate = controller_step(ctrl, cstate, measurement, k)
    if safety is not None:
        command, sfstate, flags = safety_update(safety, sfstate, measurement, command, t)
    if faults is not None:
        tau, fstate = faulty_actuators(faults, fstate, command.tau, t)
        command = command._replace(tau=tau)
    return command, measurement, sstate, cstate, GuardState(sfstate, fstate, flags)


def guard_init(safety: SafetyParams | None, faults: Faults | None, measurement0: Signals):
    """The GuardState before period 0 (None when there is neither monitor nor fault)."""
    if safety is None and faults is None:
        return None
    return GuardState(None if safety is None else safety_init(measurement0),
                      None if faults is None else fault_init(measurement0), jnp.asarray(0))


def control_init(ctrl: Controller, layout: SensorLayout, truth0: Signals):
    """(SensorState, ControllerState) before period 0, the brace at rest at `truth0`."""
    sstate = sensor_init(layout, truth0)
    return sstate, controller_init(ctrl, sstate.filtered)  # what the sensors last gave


def _status(brace, q, tau, mech_new, status_prev, wrench=None, max_pressure_kpa=DEFAULT_MAX_PRESSURE_KPA,
            lengths=None):
    """Status bookkeeping of one step: (diverged, status, stroke, max |tau|, flags, pressure).

    q, tau: the step's pose and actuator forces; lengths: the leg lengths at q when the
    caller has them (None: computed); mech_new: the state after it; wrench (18,)
    the plant's interaction wrench at q (pressure = max over rings of |F_x| / contact area,
    kPa; None: 0). flags: the FLAG_* bits of this step (force, stroke, pressure, diverged)."""
    finite = jnp.all(jnp.isfinite(mech_new.q)) & jnp.all(jnp.isfinite(mech_new.qd))
    q_rings = jnp.where(finite, mech_new.q, 0.0).reshape(3, 6)
    sane = (jnp.max(jnp.abs(q_rings[:, :3])) < _MAX_TRANSLATION) & (
        jnp.max(jnp.abs(q_rings[:, 3:])) < _MAX_ROTATION)
    diverged = ~(finite & sane) | (status_prev == STATUS_DIVERGED)
    stroke = jnp.max(jnp.abs((leg_lengths(brace, q) if lengths is None else lengths) - brace.home_lengths))
    tau_abs = jnp.max(jnp.abs(tau))
    over_limit = (stroke > jnp.min(brace.stroke)) | (tau_abs > jnp.min(brace.max_force))
    status = jnp.where(diverged, STATUS_DIVERGED,
                       jnp.maximum(status_prev, jnp.where(over_limit, STATUS_LIMIT, STATUS_OK)))
    pressure = (jnp.asarray(0.0) if wrench is None else
                jnp.max(jnp.abs(x_of(jnp.asarray(wrench)))) / CONTACT_AREA_M2 / 1e3)
    flags = (jnp.where(tau_abs > jnp.min(brace.max_force), FLAG_FORCE_LIMIT, 0)
             | jnp.where(stroke > jnp.min(brace.stroke), FLAG_STROKE_LIMIT, 0)
             | jnp.where(pressure > max_pressure_kpa, FLAG_PRESSURE_LIMIT, 0)
             | jnp.where(diverged, FLAG_DIVERGED, 0))
    return diverged, status, stroke, tau_abs, flags, pressure


def _pinned_flag(ctrl_params: ControllerParams, cstate: ControllerState):
    """FLAG_ESTIMATOR_PINNED when some ring's trace(P) sits at its bound this period."""
    trace = jnp.trace(cstate.rls.covariance, axis1=-2, axis2=-1)
    return jnp.where(jnp.any(trace >= ctrl_params.rls.covariance_max_trace * (1 - 1e-9)),
                     FLAG_ESTIMATOR_PINNED, 0)


def max_pressure_kpa(params: SimParams):
    """The pad pressure (kPa) above which a step is flagged: the monitor's, else 112 kPa."""
    return DEFAULT_MAX_PRESSURE_KPA if params.safety is None else params.safety.max_pressure_kpa


def loop_step(params: SimParams, scenario: Scenario, carry: LoopState, k, noise: SensorNoise | None = None):
    """One period of the closed loop of `simulate` (sensors, controller, plant, status):
    returns (LoopState, Trajectory record). The scan body; public for profiling.
    noise: the sensors' draws of period k (None: drawn here, `sensor_noise`).
    Once the state has diverged, the LoopState is frozen (all but its status)."""
    new, diverged, record = _period(params, scenario, carry, k, noise)
    frozen = jax.tree.map(lambda a, b: jnp.where(diverged, b, a), new, carry)
    return frozen._replace(status=new.status), record


def _period(params: SimParams, scenario: Scenario, carry: LoopState, k, noise: SensorNoise | None):
    """`loop_step` before the freeze: (LoopState, diverged (), Trajectory record)."""
    ctrl = make_controller(params, scenario)
    q, qd = carry.plant.mech
    out = control_period(ctrl, params.sensors, scenario.sensors, params.seed, carry.sensors,
                         carry.controller, carry.truth, k, params.safety, params.faults, carry.guard,
                         noise)
    command, _, sstate, cstate = out[:4]
    guard = out[4] if carry.guard is not None else None
    tau = command.tau
    # same brace, same state: the controller's terms are the plant's
    shared = params.model is None and scenario.sensors.exact_state
    pstate, truth, qdd = jax_plant_step(params.brace, params.torso, carry.plant, tau, scenario.dt,
                                        scenario.integrator, command.terms if shared else None)
    diverged, status, stroke, tau_abs, flags, pressure = _status(
        params.brace, q, tau, pstate.mech, carry.status, carry.truth.wrench, max_pressure_kpa(params),
        command.terms.lengths if shared else None)
    flags = flags | _pinned_flag(params.controller, cstate)
    if guard is not None:
        flags = flags | guard.flags

    new_carry = LoopState(pstate, truth, sstate, cstate, status, guard)
    record = Trajectory(
        t=jnp.asarray(k, dtype=jnp.float64) * scenario.dt,
        x=x_of(q),
        x_desired=command.x_desired,
        x_virtual=command.x_virtual,
        force=command.force,
        theta_hat=command.theta_hat,
        tau_abs_max=tau_abs,
        stroke_abs_max=stroke,
        status=status,
        flags=flags,
        pressure_kpa=pressure,
        full=(q, qd, qdd, tau) if scenario.record_full else (),
    )
    return new_carry, diverged, record


def loop_init(params: SimParams, scenario: Scenario) -> LoopState:
    """The LoopState at t = 0 (plant at rest at reference.initial_offset)."""
    pstate, truth = jax_plant_init(params.torso, State(params.reference.initial_offset, jnp.zeros(18)))
    sstate, cstate = control_init(make_controller(params, scenario), scenario.sensors, truth)
    guard = guard_init(params.safety, params.faults, sstate.filtered)
    return LoopState(pstate, truth, sstate, cstate, jnp.asarray(STATUS_OK), guard)


@partial(jax.jit, static_argnames=("scenario",))
def simulate_trajectory(params: SimParams, scenario: Scenario) -> Trajectory:
    """Closed-loop rollout; after a divergence the records repeat the last sane state."""
    return _trajectory(params, scenario)


def _trajectory(params: SimParams, scenario: Scenario, one_kernel: bool = False,
                checkpoint_one_kernel: bool = False) -> Trajectory:
    """`simulate_trajectory`; one_kernel (static): each step of its scan compiled as one XLA
    CPU function (`_one_kernel`: faster rollouts and gradients, other round-off);
    checkpoint_one_kernel (static, with scenario.remat and not one_kernel): each step a
    `one_kernel_checkpoint` (its reverse-mode derivative one function per pass too)."""
    _check_scenario(scenario)
    check_reference(params.reference)

    # The loop carries the LoopState, less its status, as one flat vector: one buffer and
    # one select for the freeze after a divergence (`loop_step`) instead of one of each per
    # leaf; the slices that unpack it fuse into their users.
    carry0 = loop_init(params, scenario)
    in_batch_minor = traced_in_batch_minor(params)
    packing = packing_of(carry0._replace(status=None))
    rest0 = packing.pack(carry0._replace(status=None))

    def period_step(carry, k_noise):
        rest, status = carry
        new, diverged, record = _period(params, scenario, packing.unpack(rest)._replace(status=status), *k_noise)
        new_rest = jnp.where(diverged, rest, packing.pack(new._replace(status=None)))
        return (new_rest, new.status), record

    def step(carry, k_noise):
        if checkpoint_one_kernel:  # one function per pass: the step (its linearisation), its transpose
            return one_kernel_checkpoint(period_step, carry, k_noise, calls=scenario.n_steps)
        if one_kernel and (scenario.remat or in_batch_minor):  # the step as one function,
            # differentiated as one too (checkpointed); jb.vmap_minor evaluates it itself
            return one_kernel_call(period_step, carry, k_noise)
        if one_kernel:  # the step as one function, differentiated per kernel (`one_kernel_forward`)
            return one_kernel_forward(period_step, carry, k_noise)
        return period_step(carry, k_noise)

    if scenario.remat:  # for reverse mode: checkpointed, traced with compact transposes
        step = contraction_tangents()(step)
        if not checkpoint_one_kernel:  # the backward step reuses the saved factors of the
            # solves instead of eliminating again
            step = jax.checkpoint(step, policy=jax.checkpoint_policies.save_only_these_names(SOLVE_FACTORS))

    def block(carry, ks):  # the sensors' draws of a block of periods in one call, then its steps
        noise = jax.vmap(lambda k: sensor_noise(scenario.sensors, params.seed, k))(ks)
        return jax.lax.scan(step, carry, (ks, noise))

    n, size = scenario.n_steps, _noise_block(scenario.n_steps, scenario.remat)
    _, traj = jax.lax.scan(block, (rest0, carry0.status), jnp.arange(n).reshape(n // size, size))
    traj = jax.tree.map(lambda x: x.reshape((n,) + x.shape[2:]), traj)
    # a plain (n, ...) record to every consumer: otherwise XLA may fuse the (blocks, block)
    # shape into a reduction over the steps and sum in an order that depends on the device
    # layout (rows must be bit-identical on 1 or many devices)
    return jax.lax.optimization_barrier(traj)


# Periods whose sensor draws are made in one call (memory: 0.43 kB each, per patient). The
# draws are XLA loops of small integer kernels (threefry: 5 calls, each a loop of 5 trips),
# run once per block: from blocks of 100 periods to 500 the single step went from 163.6 to
# 159.9 XLA operations (NPIC, 2026-12-21; alternating in one process, 4000 steps: 0.952x the
# wall time; 200 patients through vmap_minor: 0.949x). With XLA's default compiler settings
# (the command line's) the values do not depend on the block, bit for bit; with the older
# emitter at -O0 (the test suite's) its last bits may (tests/test_sensors.py). In reverse
# mode the gradient's partial sums follow the blocks: a checkpointed rollout (Scenario.remat:
# the tuning and identification gradients) keeps blocks of at most 100, so that its gradients
# keep their summation order (with 500 they moved by round-off and ran no faster).
NOISE_BLOCK_MAX = 500
NOISE_BLOCK_MAX_REMAT = 100


def _noise_block(n_steps: int, remat: bool = False) -> int:
    """The block length: the largest divisor of n_steps up to NOISE_BLOCK_MAX
    (NOISE_BLOCK_MAX_REMAT for a checkpointed rollout; static)."""
    most = NOISE_BLOCK_MAX_REMAT if remat else NOISE_BLOCK_MAX
    return max(b for b in range(1, min(n_steps, most) + 1) if n_steps % b == 0)


# `simulate_trajectory` compiled as a program of its own, with the rollout's XLA options
# (`jb.rollout_compiler_options`: XLA's FAST_COMPILE preset, the same values in 0.7-0.8x the
# time), per-kernel (False) or with each step of its scan as one function (True, `_one_kernel`). JAX takes
# compiler options only from the outermost jit, so inside a transformation (a gradient, a
# batch, the user's own jit) the plain `simulate_trajectory` is traced instead.
def _compiled_alone(one_kernel: bool):
    def simulate_trajectory(params, scenario):  # the program's name in XLA's logs and profiles
        return _trajectory(params, scenario, one_kernel)
    return jax.jit(simulate_trajectory, static_argnames=("scenario",),
                   compiler_options=rollout_compiler_options(one_kernel))


_simulate_trajectory_alone = {one_kernel: _compiled_alone(one_kernel) for one_kernel in (False, True)}


@partial(jax.jit, static_argnames=("scenario",))
def simulate_trajectory_checkpointed(params: SimParams, scenario: Scenario) -> Trajectory:
    """`simulate_trajectory` of a checkpointed scenario (scenario.remat) whose gradient is not
    batched: each step a `_one_kernel.one_kernel_checkpoint` (`simulate`'s choice). A jit of
    its own, so that its trace is cached apart from the per-kernel one."""
    return _trajectory(params, scenario, checkpoint_one_kernel=True)


def _rollout_metrics(traj: Trajectory, ctrl: ControllerParams, displacement):
    """`compute_metrics` of a rollout; displacement (18,) the reference's move."""
    return compute_metrics(traj, ctrl, x_of(displacement))


# The metrics of a rollout called on arrays, as one program: evaluated eagerly, JAX would
# compile and dispatch each of their ~60 operations on its own (~3 s on a process's first
# rollout of each length). Its values are those that the metrics take inside a batch or a
# gradient, where they are traced into the caller's program.
_rollout_metrics_alone = jax.jit(_rollout_metrics)


def simulate(params: SimParams, scenario: Scenario, one_kernel: bool | None = None):
    """Closed-loop rollout and its metrics: returns (Trajectory, Metrics).

    jit-compiled (scenario static); differentiable and vmappable in params. Called on
    arrays (not inside a transformation), the rollout compiles with the rollout's own XLA
    options (`jb.rollout_compiler_options`) and its metrics as a second program.

    one_kernel: compile each step of the rollout's loop as one XLA CPU function instead of
    a kernel per operation (a single rollout ~1.5-1.8x faster for about the same compile time, the
    records other by round-off: `jaxbrace._one_kernel`, results/bench). None: as
    $JAXBRACE_ROLLOUT_PRESET says (`jb.rollout_one_kernel`: on unless the variable says
    "fast_compile" or "default") for a call on arrays and for a call that `jb.vmap_minor`
    traces itself (a batch of 100 patients in ~0.6x the time), off inside another
    transformation but for a checkpointed gradient (`Scenario.remat`) with no `jax.vmap`, no
    forward mode and no second linearisation in sight (`_one_kernel.one_reverse_pass_here`):
    its steps' linearisations, and in its backward pass their transposes, are one XLA
    CPU function each (`_one_kernel.one_kernel_checkpoint`; 0.78x the per-kernel gradient's
    time in the bench's NPIC case, 2026-12-22), and run per kernel if batched
    after all (a `jax.jacrev`, a `jax.vmap` of your jit), with no compiler options needed.
    A second derivative in sight (`jax.grad(jax.grad(f))`, the Hessian-vector product
    `jax.jvp(jax.grad(f), ...)`, `jax.hessian`) takes the per-kernel program; one that is
    not (a derivative of a jit of a gradient traced alone first) raises JAX's "Linearization
    failed to produce known values", as `jax.linearize`'s linear map raises "can't apply
    forward-mode autodiff": pass one_kernel=False there. False: per kernel, also there (a
    batch's checkpointed gradient is that program, bit for bit; it also takes second
    derivatives). True also inside your own jit: a checkpointed gradient of one rollout
    through it (`Scenario.remat`) ran in 0.63x the time; a `jax.vmap`, `jax.jacrev` or
    `jb.vmap_minor` of it compiles only with
    `compiler_options=jb.rollout_compiler_options(one_kernel=True)` on your jit. A rollout
    that is not checkpointed is differentiated (forward or reverse mode) as the per-kernel
    rollout, its values included (`_one_kernel.one_kernel_forward`).
    """
    traced = any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(params))
    checkpoint_one_kernel = False
    if one_kernel is None:  # on arrays, and traced by jb.vmap_minor itself: as the variable says
        preset = rollout_one_kernel()
        one_kernel = (not traced or traced_in_batch_minor(params)) and preset
        # a checkpointed rollout traced for a gradient that no jax.vmap batches (in sight)
        checkpoint_one_kernel = traced and scenario.remat and not one_kernel and preset and one_reverse_pass_here()
    if not traced:  # a program of its own, with the rollout's compiler options
        traj = _simulate_trajectory_alone[bool(one_kernel)](params, scenario)
    elif one_kernel:  # traced into the caller's program
        traj = _trajectory(params, scenario, one_kernel=True)
    elif checkpoint_one_kernel:
        traj = simulate_trajectory_checkpointed(params, scenario)
    else:
        traj = simulate_trajectory(params, scenario)
    metrics = _rollout_metrics if traced else _rollout_metrics_alone
    return traj, metrics(traj, params.controller, params.reference.displacement)
