"""State and parameter pytrees. Every field is an array leaf (float64, SI units).

Bodies are numbered 0 (fixed ring A), 1, 2, 3 (moving rings B, C, D). Platform k
(SGP k+1, k = 0, 1, 2) joins body k (its lower ring) to body k+1 (its upper ring).
Legs are ordered SGP 1 legs 1-6, SGP 2 legs 1-6, SGP 3 legs 1-6.

Generalised coordinates q (18,) are three moving rings x [displacement of the ring
origin from its home position (m), rotation vector of the ring relative to its home
orientation, expressed in {A} (rad)]; q = 0 is the home pose of Table 2. The
generalised velocity is the true time derivative dq/dt (not a twist): the world
angular velocity of ring k is left_jacobian(theta_k) @ dtheta_k/dt.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp


class Brace(NamedTuple):
    """Geometry and inertia of the three stacked 6-6 Stewart-Gough platforms."""

    lower_points: jax.Array  # (3, 6, 3) leg base points on body k, in body k's frame (m)
    upper_points: jax.Array  # (3, 6, 3) leg top points on body k+1, in body k+1's frame (m)
    ring_origins: jax.Array  # (3, 3) home positions of the frames of rings B, C, D in {A} (m)
    ring_mass: jax.Array  # (3,) kg
    ring_inertia: jax.Array  # (3, 3, 3) about the ring origin, ring axes (kg m^2)
    cylinder_mass: jax.Array  # (18,) kg
    cylinder_com: jax.Array  # (18,) distance of the cylinder's centre of mass from the base joint (m)
    cylinder_inertia: jax.Array  # (18,) transverse inertia about its centre of mass (kg m^2)
    piston_mass: jax.Array  # (18,) kg
    piston_com: jax.Array  # (18,) distance of the piston's centre of mass from the top joint (m)
    piston_inertia: jax.Array  # (18,) transverse inertia about its centre of mass (kg m^2)
    home_lengths: jax.Array  # (18,) leg lengths at q = 0 (m)
    stroke: jax.Array  # (18,) allowed |leg length - home length| (m)
    max_force: jax.Array  # (18,) allowed |actuator force| (N)
    gravity: jax.Array  # (3,) m/s^2, in {A}


class Torso(NamedTuple):
    """Per-ring diagonal mass-spring-damper of the torso, paper Eq. (26).

    Rows are rings (T11 on ring B, T7 on ring C, T4 on ring D), columns the six
    generalised coordinates of that ring [x, y, z, theta_x, theta_y, theta_z].
    """

    mass: jax.Array  # (3, 6) kg, kg m^2
    damping: jax.Array  # (3, 6) N s/m, N m s/rad
    stiffness: jax.Array  # (3, 6) N/m, N m/rad
    rest_pose: jax.Array  # (18,) chi_e, the torso's unloaded pose in q coordinates


class State(NamedTuple):
    """Mechanical state of the brace."""

    q: jax.Array  # (18,) generalised coordinates
    qd: jax.Array  # (18,) their time derivatives


# Per-trajectory status of a closed-loop run (int array leaf; the worst seen so far).
STATUS_OK = 0  # nothing unusual
STATUS_LIMIT = 1  # an actuator force or stroke limit was exceeded at some step (the run goes on)
STATUS_DIVERGED = 2  # non-finite or absurd state; the state is frozen from then on
STATUS_NAMES = {STATUS_OK: "ok", STATUS_LIMIT: "limit hit", STATUS_DIVERGED: "diverged"}

# Status flags: bits of an int (Trajectory.flags per step, Metrics.status_flags per run) that
# say *what* happened; STATUS_* above stays the worst-case code. `flag_names(flags)` reads them.
FLAG_FORCE_LIMIT = 1  # some |actuator force| over brace.max_force
FLAG_STROKE_LIMIT = 2  # some |leg length - home length| over brace.stroke
FLAG_PRESSURE_LIMIT = 4  # the plant's pad pressure |F_x| / CONTACT_AREA_M2 over the maximum (112 kPa)
FLAG_DIVERGED = 8  # non-finite or absurd state (STATUS_DIVERGED)
FLAG_ESTIMATOR_UNPHYSICAL = 16  # M^, C^ or K^ <= 0 after the warm-up (Metrics only)
FLAG_ESTIMATOR_PINNED = 32  # trace(P) at its bound for most of the run after the warm-up (Metrics only)
FLAG_NONFINITE_METRIC = 64  # some metric is NaN or infinite (Metrics only)
FLAG_SATURATED = 128  # the safety layer clipped an actuator force command
FLAG_SENSOR_FAULT = 256  # the safety monitor saw a non-finite, jumping or frozen measurement
FLAG_TRACKING_FAULT = 512  # the safety monitor saw the pose leave the commanded one (actuator fault?)
FLAG_SAFETY_STOP = 1024  # the safety monitor stopped the move and released to its safe pose
FLAG_NAMES = {FLAG_FORCE_LIMIT: "force limit", FLAG_STROKE_LIMIT: "stroke limit",
              FLAG_PRESSURE_LIMIT: "pressure limit", FLAG_DIVERGED: "diverged",
              FLAG_ESTIMATOR_UNPHYSICAL: "estimator unphysical",
              FLAG_ESTIMATOR_PINNED: "estimator covariance pinned",
              FLAG_NONFINITE_METRIC: "non-finite metric", FLAG_SATURATED: "force saturated",
              FLAG_SENSOR_FAULT: "sensor fault", FLAG_TRACKING_FAULT: "tracking fault",
              FLAG_SAFETY_STOP: "safety stop"}
# A run with any of these is not a valid sample for statistics (its numbers mean nothing).
INVALID_FLAGS = FLAG_DIVERGED | FLAG_NONFINITE_METRIC


def combine_flags(flags, axis=0):
    """Bitwise OR of int status flags along `axis` (e.g. over steps, or over patients).

    Written as a max per bit, not a reduce with a custom OR: XLA partitions a max across
    devices (a patient batch sharded over them), and it cannot partition the custom one.
    """
    flags = jnp.moveaxis(jnp.asarray(flags), axis, -1)
    bits = jnp.asarray(sorted(FLAG_NAMES), dtype=flags.dtype)
    present = jnp.max(flags[..., None, :] & bits[:, None], axis=-1)  # (..., n_bits): bit or 0
    return jnp.sum(present, axis=-1)  # distinct bits: the sum is their OR


def flag_names(flags) -> tuple:
    """The names of the bits set in an int of status flags, lowest bit first."""
    flags = int(flags)
    return tuple(name for bit, name in FLAG_NAMES.items() if flags & bit)


class Trajectory(NamedTuple):
    """Per-step records, each with a leading time axis (n_steps,)."""

    t: jnp.ndarray
    x: jnp.ndarray  # (n, 3) ring x positions (m), the plant's
    x_desired: jnp.ndarray  # (n, 3)
    x_virtual: jnp.ndarray  # (n, 3)
    force: jnp.ndarray  # (n, 3) measured x force (N), brace on torso
    theta_hat: jnp.ndarray  # (n, 3, 3) RLS [M^, C^, K^] per ring
    tau_abs_max: jnp.ndarray  # (n,) max |actuator force| (N)
    stroke_abs_max: jnp.ndarray  # (n,) max |leg length - home length| (m)
    status: jnp.ndarray  # (n,) running status
    flags: jnp.ndarray  # (n,) int status flags of each step (FLAG_*), not accumulated
    pressure_kpa: jnp.ndarray  # (n,) the plant's peak pad pressure over the rings (kPa)
    full: tuple = ()  # (q, qd, qdd, tau) each (n, 18) when scenario.record_full
