"""Rollouts of the MuJoCo twin: MuJoCo C (mj_step, RK4) and MJX (jit, vmap).

Torso coupling. The torso spring-damper is the world wrench of `convert.torso_world_wrench`
(the same wrench MuJoCo's `xfrc_applied` takes). Two ways of applying it:

* ``torso_mode="stage"`` (default, exact): the wrench is re-evaluated at every integrator
  stage from the stage's state, as our RK4 does with F_e. MuJoCo C: through the
  `mjcb_passive` callback (added to qfrc_passive, mapped like xfrc_applied); MJX: our RK4
  around `mjx.forward` sets `xfrc_applied` at each stage (same tableau as MuJoCo's RK4).
* ``torso_mode="step"``: `xfrc_applied` is set once per step from the state at its start and
  held over MuJoCo's RK4 stages (zero-order hold): what a plain per-step loop does; first
  order in dt, its error is measured in the report.

Actuator forces are held over each step in both simulators (as in `jb.rollout`).
"""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

import mujoco
from mujoco import mjx

from .._one_kernel import one_kernel_call
from .._packing import packing_of
from .._types import Brace, State, Torso
from .convert import (
    q_to_qpos, qacc_to_qdd, qd_to_qvel, quat_from_rotvec, state_from_mujoco,
    torso_world_wrench, torso_xfrc, wrench_to_qfrc,
)
from .mjcf import build_model

TORSO_MODES = ("stage", "step", "none")


def _check_mode(torso_mode):
    if torso_mode not in TORSO_MODES:
        raise ValueError(f"torso_mode must be one of {TORSO_MODES}, got {torso_mode!r}")


def _check_vec(name, x, n=18):
    x = np.asarray(x, dtype=float)
    if x.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {x.shape}")
    return x


@partial(jax.jit, static_argnames=())
def _torso_qfrc(brace, torso, qpos, qvel):
    return wrench_to_qfrc(qpos, torso_world_wrench(torso, *state_from_mujoco(brace, qpos, qvel)))


_torso_xfrc_jit = jax.jit(torso_xfrc, static_argnames=("nbody",))


_to_ours = jax.jit(state_from_mujoco)


@jax.jit
def _to_mujoco(brace, q, qd):
    return q_to_qpos(brace, q), qd_to_qvel(q, qd)


def set_state(brace: Brace, data: mujoco.MjData, q, qd):
    """Write our (q (18,), qd (18,)) into a MuJoCo MjData."""
    q, qd = _check_vec("q", q), _check_vec("qd", qd)
    qpos, qvel = _to_mujoco(brace, q, qd)
    data.qpos[:21], data.qvel[:18] = np.asarray(qpos), np.asarray(qvel)


def get_state(brace: Brace, data: mujoco.MjData):
    """(q (18,), qd (18,)) of a MuJoCo MjData."""
    q, qd = _to_ours(brace, data.qpos[:21], data.qvel[:18])
    return np.asarray(q), np.asarray(qd)


def mujoco_forward_dynamics(model, brace: Brace, torso: Torso | None, q, qd, tau):
    """(18,) qdd from MuJoCo C at the state (q, qd) with leg forces tau (18,) N.

    `model` from `build_model(brace, torso)` (with the torso mass as armature) or
    `build_model(brace)` (torso mass zero). `torso=None` applies no torso wrench.
    """
    data = mujoco.MjData(model)
    set_state(brace, data, q, qd)
    data.ctrl[:] = _check_vec("tau", tau)
    if torso is not None:
        data.xfrc_applied[:] = np.asarray(_torso_xfrc_jit(brace, torso, data.qpos, data.qvel, nbody=model.nbody))
    mujoco.mj_forward(model, data)
    return np.asarray(qacc_to_qdd(q, qd, data.qacc))


@partial(jax.jit, static_argnames=("packing",))
def _torso_qfrc_packed(fixed, qpos, qvel, *, packing):
    """`_torso_qfrc` of the (brace, torso) packed in `fixed` (`_packing`), as one XLA CPU
    function (`_one_kernel`): MuJoCo calls it at each of RK4's four stages, where a call's
    cost is its buffers and kernel launches, not its arithmetic."""
    return one_kernel_call(_torso_qfrc.__wrapped__, *packing.unpack(fixed), qpos, qvel)


class TorsoCallback:
    """mjcb_passive that adds the torso wrench at every stage (restores the old callback).

    The brace and torso are packed into one device buffer once: a call per pytree leaf cost
    more than the wrench (2026-12-21, 2 cores: 55 -> 36 us per call with the one-kernel
    function, the same qfrc bit for bit, `tests/test_twin_limbs.py`)."""

    def __init__(self, brace, torso):
        self.brace, self.torso = brace, torso
        self._packing = packing_of((brace, torso))
        self._fixed = jnp.asarray(self._packing.pack((brace, torso), xp=np))

    def __call__(self, model, data):
        data.qfrc_passive[:18] += np.asarray(_torso_qfrc_packed(self._fixed, data.qpos[:21], data.qvel[:18],
                                                                packing=self._packing))

    def __enter__(self):
        self.previous = mujoco.get_mjcb_passive()
        mujoco.set_mjcb_passive(self)
        return self

    def __exit__(self, *exc):
        mujoco.set_mjcb_passive(self.previous)




def _plant_loop(model, brace, torso, state0, n_steps, tau_fn, torso_mode):
    """Shared MuJoCo C loop; tau_fn(i, q, qd, t) -> (18,) gives the force held over step i."""
    _check_mode(torso_mode)
    data = mujoco.MjData(model)
    set_state(brace, data, *state0)
    mujoco.mj_forward(model, data)
    qs, qds, taus = [], [], []
    q, qd = get_state(brace, data)
    qs.append(q), qds.append(qd)
    use_cb = torso is not None and torso_mode == "stage"
    ctx = TorsoCallback(brace, torso) if use_cb else None
    try:
        if ctx is not None:
            ctx.__enter__()
        for i in range(n_steps):
            tau = _check_vec("tau", tau_fn(i, q, qd, data.time))
            data.ctrl[:] = tau
            if torso is not None and torso_mode == "step":
                data.xfrc_applied[:] = np.asarray(_torso_xfrc_jit(brace, torso, data.qpos, data.qvel, nbody=model.nbody))
            mujoco.mj_step(model, data)
            q, qd = get_state(brace, data)
            qs.append(q), qds.append(qd), taus.append(tau)
    finally:
        if ctx is not None:
            ctx.__exit__()
    return State(q=np.stack(qs), qd=np.stack(qds)), np.stack(taus) if taus else np.zeros((0, 18))


def mujoco_rollout(brace: Brace, torso: Torso | None, state0: State, taus, dt: float,
                   torso_mode: str = "stage", torso_mass: bool = True):
    """Open-loop MuJoCo C rollout (RK4, step dt s) under leg forces taus (N, 18) N.

    Returns State(q (N+1, 18), qd (N+1, 18)) in our coordinates, the first being state0.
    `torso_mass` adds M_T as armature (see `mjcf.build_model`); `torso=None`: no torso.
    """
    taus = np.asarray(taus, dtype=float)
    if taus.ndim != 2 or taus.shape[1] != 18:
        raise ValueError(f"taus must have shape (N, 18), got {taus.shape}")
    model = build_model(brace, torso if (torso is not None and torso_mass) else None,
                        timestep=dt, integrator="RK4")
    states, _ = _plant_loop(model, brace, torso, state0, len(taus), lambda i, q, qd, t: taus[i], torso_mode)
    return states


def mujoco_closed_loop(brace: Brace, torso: Torso, policy, state0: State, n_steps: int, dt: float,
                       torso_mode: str = "stage", torso_mass: bool = True, model=None,
                       policy_state=None):
    """MuJoCo C as the plant of a controller written in JAX (or NumPy).

    policy(q (18,), qd (18,), t (s)) -> tau (18,) N is called once per step on the state
    measured from MuJoCo (converted to our coordinates) and held over the step, exactly
    as a sampled controller acting on `jb.step` would be. With `policy_state` given, the
    controller is stateful (optax style): policy(q, qd, t, policy_state) -> (tau,
    policy_state), e.g. an RLS estimator inside NPIC.

    Returns (State with N+1 rows, taus (N, 18) applied), plus the final policy_state when
    one was given. Pass `model` to reuse one (e.g. with other gains).
    """
    if model is None:
        model = build_model(brace, torso if torso_mass else None, timestep=dt, integrator="RK4")
    elif abs(model.opt.timestep - dt) > 1e-15:
        raise ValueError(f"model timestep {model.opt.timestep} differs from dt {dt}")
    if policy_state is None:
        return _plant_loop(model, brace, torso, state0, n_steps,
                           lambda i, q, qd, t: np.asarray(policy(q, qd, t)), torso_mode)
    holder = [policy_state]

    def tau_fn(i, q, qd, t):
        tau, holder[0] = policy(q, qd, t, holder[0])
        return np.asarray(tau)

    states, taus = _plant_loop(model, brace, torso, state0, n_steps, tau_fn, torso_mode)
    return states, taus, holder[0]


# --------------------------------------------------------------------------- MJX

def mjx_model(brace: Brace, torso: Torso | None = None, dt: float = 1e-3):
    """MJX model of the twin (torso mass as armature if `torso` is given)."""
    return mjx.put_model(build_model(brace, torso, timestep=dt, integrator="RK4"))


def _quat_mul(a, b):
    w1, v1 = a[..., :1], a[..., 1:]
    w2, v2 = b[..., :1], b[..., 1:]
    return jnp.concatenate([w1 * w2 - jnp.sum(v1 * v2, -1, keepdims=True),
                            w1 * v2 + w2 * v1 + jnp.cross(v1, v2)], axis=-1)


def _dexp_inv_body(phi, w):
    """(3, 3) chart coordinates phi, body angular velocities w -> dphi/dt = J_r(phi)^-1 w.

    For R = R0 exp([phi]) the body angular velocity is w = J_r(phi) dphi/dt, with
    J_r^-1 = I + [phi]/2 + (1/t^2 - (1 + cos t) / (2 t sin t)) [phi]^2, t = |phi|.
    """
    t2 = jnp.sum(phi * phi, axis=-1, keepdims=True)
    small = t2 < 1e-6
    t = jnp.sqrt(jnp.where(small, 1.0, t2))
    c = jnp.where(small, 1.0 / 12.0 + t2 / 720.0, 1.0 / t**2 - (1.0 + jnp.cos(t)) / (2.0 * t * jnp.sin(t)))
    pw = jnp.cross(phi, w)
    return w + 0.5 * pw + c * jnp.cross(phi, pw)


def _chart_pos(qpos0, disp):
    """qpos0 (21,) '+' disp (18,) = [linear displacement (3), body chart phi (3)] per ring."""
    qp, dv = qpos0.reshape(3, 7), disp.reshape(3, 6)
    quat = _quat_mul(qp[:, 3:], quat_from_rotvec(dv[:, 3:]))
    quat = quat / jnp.linalg.norm(quat, axis=-1, keepdims=True)
    return jnp.concatenate([qp[:, :3] + dv[:, :3], quat], axis=-1).reshape(21)


def _mjx_qacc(m, d, brace, torso, qpos, qvel, tau):
    d = d.replace(qpos=qpos, qvel=qvel, ctrl=tau)
    if torso is not None:
        d = d.replace(xfrc_applied=torso_xfrc(brace, torso, qpos, qvel, nbody=m.nbody))
    with jax.numpy_dtype_promotion("standard"):  # MJX's own code mixes bools and floats
        return mjx.forward(m, d).qacc


def mjx_step(m, d, brace: Brace, torso: Torso | None, tau, torso_mode: str = "stage"):
    """One RK4 step of MJX Data `d` with leg forces tau (18,); returns the new Data.

    "stage": classical RK4 with the torso wrench at every stage, in a chart of each ring's
    rotation around the step's start (R = R0 exp([phi]), dphi/dt = J_r(phi)^-1 w_body): fourth
    order in the rotations too, as MuJoCo C 4's mj_step (the 1-step difference scales as
    dt^5). Combining body angular velocities directly in the quaternion update (what
    `mjx.step` of mujoco-mjx 3.x does, and this function did before) is second order in the
    rotations: ~3e-9 per 1-ms step at 0.5 rad/s, the source of the old 1.6e-6 m MJX gap.
    "step": `mjx.step` with xfrc_applied from the step's start. `torso=None`: `mjx.step`.
    """
    _check_mode(torso_mode)
    dt = m.opt.timestep
    if torso_mode == "step" or torso is None:
        d = d.replace(ctrl=tau)
        if torso is not None:
            d = d.replace(xfrc_applied=torso_xfrc(brace, torso, d.qpos, d.qvel, nbody=m.nbody))
        with jax.numpy_dtype_promotion("standard"):
            return mjx.step(m, d)
    qpos0, qvel0 = d.qpos, d.qvel

    def rate(disp, qvel):
        # d(disp)/dt: linear velocity, and dphi/dt from the body angular velocity.
        v = qvel.reshape(3, 6)
        return jnp.concatenate([v[:, :3], _dexp_inv_body(disp.reshape(3, 6)[:, 3:], v[:, 3:])], -1).reshape(18)

    disp = jnp.zeros(18, qvel0.dtype)
    k_pos, k_acc = [rate(disp, qvel0)], [_mjx_qacc(m, d, brace, torso, qpos0, qvel0, tau)]
    for a in (0.5, 0.5, 1.0):
        disp = a * dt * k_pos[-1]
        qvel = qvel0 + a * dt * k_acc[-1]
        k_pos.append(rate(disp, qvel))
        k_acc.append(_mjx_qacc(m, d, brace, torso, _chart_pos(qpos0, disp), qvel, tau))
    w = (1 / 6, 1 / 3, 1 / 3, 1 / 6)
    disp = dt * sum(wi * k for wi, k in zip(w, k_pos))
    acc = sum(wi * k for wi, k in zip(w, k_acc))
    return d.replace(qpos=_chart_pos(qpos0, disp), qvel=qvel0 + dt * acc, time=d.time + dt)


def mjx_rollout(m, brace: Brace, torso: Torso | None, state0: State, taus, torso_mode: str = "stage"):
    """MJX rollout (jit-able, vmap-able) under taus (N, 18); returns State with N+1 rows.

    `m` from `mjx_model` (its timestep is the step). Pure function of its array inputs.
    """
    d0 = mjx.make_data(m)
    carry = (q_to_qpos(brace, state0.q), qd_to_qvel(state0.q, state0.qd), d0.time)

    def body(carry, tau):
        # Only (qpos, qvel, time) are carried: mjx.step may change the dtypes of Data's
        # integer fields, which a scan carry must not.
        qpos, qvel, time = carry
        d = mjx_step(m, d0.replace(qpos=qpos, qvel=qvel, time=time), brace, torso, tau, torso_mode)
        return (d.qpos, d.qvel, d.time), state_from_mujoco(brace, d.qpos, d.qvel)

    _, (qs, qds) = jax.lax.scan(body, carry, taus)
    return State(q=jnp.concatenate([state0.q[None], qs]), qd=jnp.concatenate([state0.qd[None], qds]))


@partial(jax.jit, static_argnames=("torso_mode",))
def _batched(m, brace, torso, stiffness, state0, taus, torso_mode):
    run = lambda k: mjx_rollout(m, brace, torso._replace(stiffness=k), state0, taus, torso_mode)
    return jax.vmap(run)(stiffness)


def mjx_batched_rollout(m, brace: Brace, torso: Torso, stiffness, state0: State, taus,
                        torso_mode: str = "stage"):
    """MJX rollouts of a batch of patients differing in torso stiffness, under one jit.

    Args:
      m: from `mjx_model` (dt = its timestep). stiffness: (B, 3, 6) torso stiffness per
      patient. taus: (N, 18) shared leg forces. Compiled once per (B, N, torso_mode).
    Returns State(q (B, N+1, 18), qd (B, N+1, 18)).
    """
    stiffness = jnp.asarray(stiffness)
    if stiffness.ndim != 3 or stiffness.shape[1:] != (3, 6):
        raise ValueError(f"stiffness must have shape (B, 3, 6), got {stiffness.shape}")
    _check_mode(torso_mode)
    return _batched(m, brace, torso, stiffness, state0, jnp.asarray(taus), torso_mode)


def leg_pd_policy(brace: Brace, q_target, kp: float = 5e3, kd: float = 20.0, move_duration: float = 1.0):
    """A simple jitted PD on the leg lengths, policy(q, qd, t) -> tau (18,) N.

    Tracks the leg lengths of `jb.cubic_trajectory(q_target (18,), move_duration, t)`:
    tau = kp (l_d - l(q)) + kd (dl_d/dt - J(q) qd). For testing the closed-loop plant.
    """
    from .._kinematics import jacobian, leg_lengths
    from .._trajectory import cubic_trajectory

    q_target = jnp.asarray(q_target)

    @jax.jit
    def policy(q, qd, t):
        qdes, qddes, _ = cubic_trajectory(q_target, move_duration, t)
        l_d, ld_d = jax.jvp(lambda x: leg_lengths(brace, x), (qdes,), (qddes,))
        return kp * (l_d - leg_lengths(brace, q)) + kd * (ld_d - jacobian(brace, q) @ qd)

    return policy


def jax_closed_loop(brace: Brace, torso: Torso, policy, state0: State, n_steps: int, dt: float,
                    integrator: str = "rk4"):
    """The same sampled loop with `jb.step` as the plant (reference for `mujoco_closed_loop`)."""
    from .._integrate import step

    step_jit = jax.jit(step, static_argnames=("integrator",))
    state = State(jnp.asarray(state0.q), jnp.asarray(state0.qd))
    qs, qds, taus = [state.q], [state.qd], []
    for i in range(n_steps):
        tau = jnp.asarray(policy(state.q, state.qd, i * dt))
        state = step_jit(brace, torso, state, tau, dt, integrator=integrator)
        qs.append(state.q), qds.append(state.qd), taus.append(tau)
    return State(q=np.asarray(jnp.stack(qs)), qd=np.asarray(jnp.stack(qds))), np.asarray(jnp.stack(taus))
