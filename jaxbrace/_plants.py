"""Plants: what the controller acts on, behind one small interface.

A plant has `brace` (its true brace, for the limits), `dt` (s) and two methods,

    init()               -> (state, truth)        the brace at rest at its start pose
    step(state, tau)     -> (state, truth)        tau (18,) N held over one period dt

where truth is the plant's `Signals` (pose q, rate qd, interaction wrench, each (18,))
at the new step, before any sensor model. Plants that know more (the FE torso's pads)
also have `extras(state) -> dict` of arrays recorded every step. Three plants:

* `JaxPlant`: our brace + the analytic torso (Eq. 26), pure and jittable (the scan of
  `jb.simulate` uses its functional form `jax_plant_init` / `jax_plant_step`);
* `MujocoPlant`: the MuJoCo twin (RK4; massless legs, torso mass as armature) + the
  analytic torso wrench applied at every RK4 stage;
* `FEPlant`: the MuJoCo twin with leg force actuators pressing 18 pads on the flexcomp
  torso of `jaxbrace.twin.fe_torso`; the measured wrench of each ring is the sum of its
  six pads' contact forces (and their moment about the ring origin).

The analytic torso's wrench F_e = M_T qdd + C_T qd + K_T (q - chi_e) is measured with the
mean acceleration of the previous period, (qd - qd_prev) / dt: what a sampled force
sensor between brace and torso reads without an algebraic loop through the torso mass.
"""

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._eom import dynamics_terms, forward_dynamics_from_terms
from ._integrate import step as integrate_step
from ._rotation import left_jacobian
from ._sensors import Signals
from ._torso import torso_wrench
from ._types import Brace, State, Torso


class PlantState(NamedTuple):
    """State of the JAX plant (`JaxPlant`, `jax_plant_step`): the brace's mechanical state."""

    mech: State  # q (18,), qd (18,)


def jax_plant_init(torso: Torso, mech0: State):
    """(PlantState, truth) at the start, the brace at rest (no previous acceleration)."""
    zeros = jnp.zeros_like(mech0.q)
    return PlantState(mech0), Signals(mech0.q, mech0.qd, torso_wrench(torso, mech0.q, mech0.qd, zeros))


def jax_plant_step(brace: Brace, torso: Torso, pstate: PlantState, tau, dt, integrator, terms=None):
    """One period of brace + analytic torso under tau (18,): returns (PlantState, truth, qdd).

    terms: M, C qd + G, J at the current state if already known (see `jb.simulate`).
    qdd (18,) is the acceleration of this period (semi-implicit Euler) or its mean (RK4).
    """
    q, qd = pstate.mech
    if integrator == "semi_implicit_euler":
        terms = dynamics_terms(brace, q, qd) if terms is None else terms
        qdd = forward_dynamics_from_terms(terms, torso, q, qd, tau)
        qd_new = qd + dt * qdd
        mech = State(q + dt * qd_new, qd_new)
    else:
        mech = integrate_step(brace, torso, pstate.mech, tau, dt, integrator)
        qdd = (mech.qd - qd) / dt
    wrench = torso_wrench(torso, mech.q, mech.qd, (mech.qd - qd) / dt)
    return PlantState(mech), Signals(mech.q, mech.qd, wrench), qdd


class JaxPlant:
    """Our brace + analytic torso as a plant object (see `jax_plant_step`)."""

    def __init__(self, brace: Brace, torso: Torso, dt: float, integrator: str = "semi_implicit_euler",
                 q0=None):
        self.brace, self.torso, self.dt, self.integrator = brace, torso, float(dt), integrator
        self.q0 = jnp.zeros(18) if q0 is None else jnp.asarray(q0, dtype=jnp.float64)
        self._step = jax.jit(lambda b, t, s, tau: jax_plant_step(b, t, s, tau, self.dt, integrator)[:2])

    def init(self):
        return jax_plant_init(self.torso, State(self.q0, jnp.zeros(18)))

    def step(self, state, tau):
        return self._step(self.brace, self.torso, state, jnp.asarray(tau))


class _MujocoState:
    """Mutable MuJoCo state of a plant (MjData) and the last velocity (for the acceleration)."""

    def __init__(self, data, qd):
        self.data, self.qd = data, qd


class MujocoPlant:
    """The MuJoCo twin (MuJoCo C, RK4) with the analytic torso.

    The torso's spring-damper acts at every RK4 stage (`twin.simulate`'s passive callback)
    and its mass as armature (`twin.build_model`); compare with `JaxPlant` on
    `twin.massless_limbs(brace)`, the twin's legs being massless. The measured wrench is
    the torso model at the MuJoCo state with the previous period's mean acceleration.
    """

    def __init__(self, brace: Brace, torso: Torso, dt: float, q0=None, torso_mass: bool = True):
        from .twin.mjcf import build_model
        from .twin.simulate import TorsoCallback

        self.brace, self.dt = brace, float(dt)
        self.torso = torso if torso_mass else torso._replace(mass=jnp.zeros_like(torso.mass))
        self.model = build_model(brace, torso if torso_mass else None, timestep=dt, integrator="RK4")
        self.q0 = np.zeros(18) if q0 is None else np.asarray(q0, float)
        self._torso_callback = TorsoCallback(brace, self.torso)  # built once: it packs its inputs

    def _truth(self, state, qd_prev):
        truth = _mujoco_signals(self.brace, self.torso, state.data.qpos[:21], state.data.qvel[:18], qd_prev,
                                self.dt)
        state.qd = truth.qd
        return truth

    def init(self):
        import mujoco

        from .twin.simulate import set_state

        data = mujoco.MjData(self.model)
        set_state(self.brace, data, self.q0, np.zeros(18))
        mujoco.mj_forward(self.model, data)
        state = _MujocoState(data, np.zeros(18))
        return state, self._truth(state, np.zeros(18))

    def step(self, state, tau):
        import mujoco

        qd_prev = state.qd
        state.data.ctrl[:] = np.asarray(tau, float)
        with self._torso_callback:
            mujoco.mj_step(self.model, state.data)
        return state, self._truth(state, qd_prev)


@jax.jit
def _mujoco_signals(brace: Brace, torso: Torso, qpos, qvel, qd_prev, dt) -> Signals:
    """The analytic torso plant's truth at a MuJoCo state (qpos (21,), qvel (18,)): our q, qd
    and the torso wrench with the mean acceleration since qd_prev (18,) over dt (s)."""
    from .twin.convert import state_from_mujoco

    q, qd = state_from_mujoco(brace, qpos, qvel)
    return Signals(q, qd, torso_wrench(torso, q, qd, (qd - qd_prev) / dt))


@partial(jax.jit, static_argnames=("moments",))
def _fe_signals(brace: Brace, qpos, qvel, pad_pos, ring_pos, pad_force, moments: bool) -> Signals:
    """The FE plant's truth at a MuJoCo state: our q, qd and the wrench of the pads' forces
    (`_pads_to_wrench`; moments=False: the moment channels read 0). pad_pos (18, 3), ring_pos
    (3, 3) and pad_force (18, 3) as in `_pads_to_wrench`."""
    from .twin.convert import state_from_mujoco

    q, qd = state_from_mujoco(brace, qpos, qvel)
    wrench = _pads_to_wrench(q.reshape(3, 6)[:, 3:], pad_pos.reshape(3, 6, 3), ring_pos,
                             pad_force.reshape(3, 6, 3))
    if not moments:  # a force sensor per ring: the moment channels read 0
        wrench = wrench.reshape(3, 6).at[:, 3:].set(0.0).reshape(18)
    return Signals(q, qd, wrench)


def _pads_to_wrench(theta, pad_pos, ring_pos, pad_force):
    """(18,) generalised wrench on the torso from the torso's force on each pad.

    theta (3, 3) ring rotation vectors; pad_pos (3, 6, 3) pad centres and ring_pos (3, 3)
    ring origins in {A} (m); pad_force (3, 6, 3) force of the torso on each pad (N).
    The brace pushes the torso with -pad_force; its moment about the ring origin n maps
    to the rotation-vector coordinates as Q = J_l(theta)^T n.
    """
    f = -pad_force
    force = f.sum(axis=1)
    moment = jnp.cross(pad_pos - ring_pos[:, None, :], f).sum(axis=1)
    gen = jnp.einsum("kji,kj->ki", left_jacobian(theta), moment)
    return jnp.concatenate([force, gen], axis=-1).reshape(18)


class FEPlant:
    """The MuJoCo twin pressing the flexcomp FE torso through 18 pads, force-controlled legs.

    Built with `twin.fe_torso.fe_model(..., actuator="motor")`: ctrl is the leg force tau
    (N), the torso is weightless (its gravity cancelled per vertex, as in the open-loop FE
    experiment), the rings keep gravity. The measured wrench per ring is the sum of its
    pads' contact forces and their moment about the ring origin, as they acted over the
    last period (MuJoCo solves the contacts at the start of each step, the positions of
    `data.geom_xpos` are those of that solve): one period old, as the analytic plant's
    inertial term is; evaluating them again at the new state would double the cost.
    `extras`: pad_force (18, 3), normal force per pad. moments=False (default): the pads'
    forces only (a 3-axis force sensor per ring; the moment channels read 0), so the IDC
    does not cancel the torso's rotational stiffness with a one-period-old moment.
    """

    def __init__(self, brace: Brace, dt: float, shape=None, fe_params=None, q0=None, moments: bool = False):
        import mujoco

        from .twin.fe_torso import FEParams, TorsoShape, fe_model

        self.brace, self.dt = brace, float(dt)
        shape = TorsoShape() if shape is None else shape
        fe_params = (FEParams() if fe_params is None else fe_params)._replace(timestep=float(dt))
        self.model, self.info = fe_model(brace, shape, fe_params, actuator="motor")
        self.normals = np.array([p[2] for p in self.info["pads"]])  # (18, 3) outward
        self.q0 = np.zeros(18) if q0 is None else np.asarray(q0, float)
        self.moments = moments
        self._mj = mujoco

    def _truth(self, state):
        from .twin.fe_torso import pad_contact_forces

        data = state.data
        state.pad_force = pad_contact_forces(self.model, data, self.info["pad_geoms"])  # torso on pad
        truth = _fe_signals(self.brace, data.qpos[:21], data.qvel[:18], data.geom_xpos[self.info["pad_geoms"]],
                            data.xpos[1:4], state.pad_force, self.moments)
        state.qd = truth.qd
        return truth

    def init(self):
        from .twin.simulate import set_state

        mj = self._mj
        data = mj.MjData(self.model)
        for b in self.info["flex_bodies"]:  # weightless torso
            data.xfrc_applied[b, :3] = -self.model.body_mass[b] * self.model.opt.gravity
        set_state(self.brace, data, self.q0, np.zeros(18))
        mj.mj_forward(self.model, data)
        state = _MujocoState(data, np.zeros(18))
        return state, self._truth(state)

    def step(self, state, tau):
        mj = self._mj
        state.data.ctrl[:] = np.asarray(tau, float)
        mj.mj_step(self.model, state.data)
        if state.data.warning[mj.mjtWarning.mjWARN_BADQACC].number > 0:
            raise FloatingPointError(f"FE plant diverged at t = {state.data.time:.4f} s")
        return state, self._truth(state)

    def extras(self, state):
        """pad_force (18, 3): force of the torso on each pad in {A} (N); pad_normal_force (18,) N
        (>= 0 when pressed)."""
        return dict(pad_force=state.pad_force,
                    pad_normal_force=np.einsum("pi,pi->p", state.pad_force, self.normals))
