"""Rigid-limb variant of the twin: every leg a cylinder and a piston body, closed by an
equality constraint, so that the limb dynamics of the JAX core are checked by MuJoCo.

Per leg (k, i) of SGP k+1 (`brace.lower_points[k, i]` on body k, `upper_points[k, i]` on
body k+1), from the same `Brace` as the JAX model:

* cylinder body `cyl{k}_{i}`, child of ring k, at the base joint, its z axis along the
  leg's home direction, on a ball joint; centre of mass at `cylinder_com` along z, mass
  `cylinder_mass`, transverse inertia `cylinder_inertia`;
* piston body `pis{k}_{i}`, child of the cylinder, on a slide joint along z; centre of mass
  `piston_com` below the top joint, mass `piston_mass`, transverse inertia
  `piston_inertia`; a site `tip{k}_{i}` at the top joint;
* an equality `connect` between `tip{k}_{i}` and the ring's `b{k}_{i}` site (the top
  joint), and a `motor` on the slide joint (ctrl = leg force, N; positive extends the leg).

The spin of a leg about its own axis is a degree of freedom here (the JAX model leaves it
out): it carries an axial inertia of `AXIAL_INERTIA_FRACTION` x the transverse one and
starts at zero; no force has a moment about the axis, so it stays at zero (reported).
MuJoCo's equality constraints are soft: with impedance d the constraint keeps a fraction
~(1 - d)/d of the acceleration it should remove (`impedance`, see `rigid_limb_model`).
"""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

import mujoco

from .._kinematics import attachment_points, ring_poses
from .._types import Brace, State, Torso
from .convert import q_to_qpos, qacc_to_qdd, qd_to_qvel, qpos_to_q, qvel_to_qd, torso_world_wrench, wrench_to_qfrc
from .mjcf import _f, _vec, brace_mjcf

AXIAL_INERTIA_FRACTION = 1e-2  # axial / transverse inertia of the limb bodies (not in the JAX model)


def _home_legs(brace: Brace):
    """Home leg vectors: base points in the base ring frame (18, 3), unit directions (18, 3), lengths (18,)."""
    lower, upper = (np.asarray(x) for x in attachment_points(brace, jnp.zeros(18)))
    v = upper - lower
    length = np.linalg.norm(v, axis=1)
    return np.asarray(brace.lower_points).reshape(18, 3), v / length[:, None], length


def _quat_z_to(u):
    """(..., 3) unit vectors -> (..., 4) quaternion (w, x, y, z) of the shortest rotation e_z -> u."""
    w = 1.0 + u[..., 2:3]
    q = np.concatenate([w, -u[..., 1:2], u[..., 0:1], np.zeros_like(w)], axis=-1) if isinstance(u, np.ndarray) \
        else jnp.concatenate([w, -u[..., 1:2], u[..., 0:1], jnp.zeros_like(w)], axis=-1)
    return q / (np.linalg.norm(q, axis=-1, keepdims=True) if isinstance(u, np.ndarray)
                else jnp.linalg.norm(q, axis=-1, keepdims=True))


def rigid_limb_mjcf(brace: Brace, timestep: float = 1e-3, impedance: float = 0.9999,
                    timeconst: float | None = None, integrator: str = "RK4") -> str:
    """MJCF of the brace with rigid cylinder and piston bodies (see the module docstring).

    impedance: MuJoCo solimp d of the connect constraints (at most 0.9999); timeconst:
    their solref time constant (s), default 2 timesteps (MuJoCo's smallest safe value).
    """
    if not 0 < impedance <= 0.9999:
        raise ValueError(f"impedance must be in (0, 0.9999], got {impedance}")
    masses = [np.asarray(getattr(brace, n)) for n in ("cylinder_mass", "piston_mass", "cylinder_inertia", "piston_inertia")]
    if any(np.any(m <= 0) for m in masses):
        raise ValueError("the rigid-limb twin needs positive limb masses and inertias (MuJoCo bodies)")
    timeconst = 2 * timestep if timeconst is None else timeconst
    base, s0, l0 = _home_legs(brace)
    quats = _quat_z_to(s0)
    c1, c2 = np.asarray(brace.cylinder_com), np.asarray(brace.piston_com)
    mc, mp, ic, ip = masses
    bodies = {0: [], 1: [], 2: []}
    eq, act = [], []
    for leg in range(18):
        k, i = divmod(leg, 6)
        n = f"{k}_{i}"
        bodies[k].append(
            f'''<body name="cyl{n}" pos="{_vec(base[leg])}" quat="{_vec(quats[leg])}">
        <joint name="ball{n}" type="ball"/>
        <inertial pos="0 0 {_f(c1[leg])}" mass="{_f(mc[leg])}" diaginertia="{_vec([ic[leg], ic[leg], AXIAL_INERTIA_FRACTION * ic[leg]])}"/>
        <geom type="capsule" fromto="0 0 0 0 0 {_f(0.6 * l0[leg])}" size="0.008" contype="0" conaffinity="0" density="0" rgba="0.3 0.3 0.8 1"/>
        <body name="pis{n}">
          <joint name="slide{n}" type="slide" axis="0 0 1"/>
          <inertial pos="0 0 {_f(l0[leg] - c2[leg])}" mass="{_f(mp[leg])}" diaginertia="{_vec([ip[leg], ip[leg], AXIAL_INERTIA_FRACTION * ip[leg]])}"/>
          <geom type="capsule" fromto="0 0 {_f(0.4 * l0[leg])} 0 0 {_f(l0[leg])}" size="0.005" contype="0" conaffinity="0" density="0" rgba="0.8 0.8 0.8 1"/>
          <site name="tip{n}" pos="0 0 {_f(l0[leg])}" size="0.004"/>
        </body>
      </body>''')
        eq.append(f'<connect site1="tip{n}" site2="b{n}" solref="{_f(timeconst)} 1" '
                  f'solimp="{_f(impedance)} {_f(impedance)} 0.001 0.5 2"/>')
        act.append(f'<motor name="leg{n}" joint="slide{n}" gear="1" ctrllimited="false"/>')
    nl = "\n    "
    extra = f"<equality>\n    {nl.join(eq)}\n  </equality>\n  <actuator>\n    {nl.join(act)}\n  </actuator>"
    return brace_mjcf(brace, timestep=timestep, integrator=integrator, actuator="none",
                      extra_body={k: "\n      ".join(v) for k, v in bodies.items()},
                      extra_option='tolerance="1e-14" iterations="200" ls_iterations="100"', extra_xml=extra)


class RigidLimbModel:
    """The compiled rigid-limb model and its addresses (rings' and legs' qpos/qvel slices)."""

    def __init__(self, brace: Brace, **kwargs):
        self.brace = brace
        self.model = mujoco.MjModel.from_xml_string(rigid_limb_mjcf(brace, **kwargs))
        m = self.model
        jid = lambda name: m.joint(name).id
        self.ring_qpos = np.concatenate([m.jnt_qposadr[jid(f"free{k}")] + np.arange(7) for k in (1, 2, 3)])
        self.ring_dof = np.concatenate([m.jnt_dofadr[jid(f"free{k}")] + np.arange(6) for k in (1, 2, 3)])
        names = [f"{k}_{i}" for k in range(3) for i in range(6)]
        self.ball_qpos = np.stack([m.jnt_qposadr[jid(f"ball{n}")] + np.arange(4) for n in names])
        self.ball_dof = np.stack([m.jnt_dofadr[jid(f"ball{n}")] + np.arange(3) for n in names])
        self.slide_qpos = np.array([m.jnt_qposadr[jid(f"slide{n}")] for n in names])
        self.slide_dof = np.array([m.jnt_dofadr[jid(f"slide{n}")] for n in names])
        self.tip_sites = np.array([m.site(f"tip{n}").id for n in names])
        self.top_sites = np.array([m.site(f"b{n}").id for n in names])
        self.cyl_bodies = np.array([m.body(f"cyl{n}").id for n in names])
        _, s0, self.home_length = _home_legs(brace)
        self.home_quat = _quat_z_to(s0)

    def set_state(self, data, q, qd):
        """Write (q (18,), qd (18,)) and the consistent leg states (zero spin) into `data`."""
        qpos, qvel = (np.asarray(x) for x in _full_state(self.brace, jnp.asarray(self.home_quat),
                                                         jnp.asarray(self.home_length), jnp.asarray(q), jnp.asarray(qd)))
        rp, rv, bq, bv, sq, sv = _split(qpos, qvel)
        data.qpos[self.ring_qpos], data.qvel[self.ring_dof] = rp, rv
        data.qpos[self.ball_qpos], data.qvel[self.ball_dof] = bq, bv
        data.qpos[self.slide_qpos], data.qvel[self.slide_dof] = sq, sv

    def get_state(self, data):
        """(q (18,), qd (18,)) of the rings."""
        q = qpos_to_q(self.brace, data.qpos[self.ring_qpos])
        return np.asarray(q), np.asarray(qvel_to_qd(q, data.qvel[self.ring_dof]))

    def constraint_violation(self, data):
        """(position m, velocity m/s): max over legs of |tip - top joint| and of its rate."""
        pos = float(np.max(np.linalg.norm(data.site_xpos[self.tip_sites] - data.site_xpos[self.top_sites], axis=1)))
        jac_a, jac_b = np.zeros((3, self.model.nv)), np.zeros((3, self.model.nv))
        vel = 0.0
        for a, b in zip(self.tip_sites, self.top_sites):
            mujoco.mj_jacSite(self.model, data, jac_a, None, int(a))
            mujoco.mj_jacSite(self.model, data, jac_b, None, int(b))
            vel = max(vel, float(np.linalg.norm((jac_a - jac_b) @ data.qvel)))
        return pos, vel

    def leg_spin(self, data):
        """Max |angular velocity of a cylinder about its own axis| (rad/s)."""
        out = 0.0
        for b in self.cyl_bodies:
            w = np.zeros(6)
            mujoco.mj_objectVelocity(self.model, data, mujoco.mjtObj.mjOBJ_BODY, int(b), w, 1)  # local frame
            out = max(out, abs(w[2]))
        return out


def _split(qpos, qvel):
    return qpos[:21], qvel[:18], qpos[21:93].reshape(18, 4), qvel[18:72].reshape(18, 3), qpos[93:], qvel[72:]


@jax.jit
def _full_state(brace, home_quat, home_length, q, qd):
    """Rings' (qpos, qvel) and every leg's ball quaternion, ball angular velocity (child
    frame, relative to the base ring), slide position and rate, packed in one vector each."""

    def geometry(x):
        positions, rotations = ring_poses(brace, x)
        lower, upper = attachment_points(brace, x)
        v = upper - lower
        length = jnp.linalg.norm(v, axis=1)
        return rotations, v / length[:, None], length

    (rot, s, length), (rot_dot, s_dot, length_dot) = jax.jvp(geometry, (q,), (qd,))
    base_rot = jnp.repeat(rot[:3], 6, axis=0)  # (18, 3, 3): the base ring of each leg
    w_hat = jnp.einsum("kij,klj->kil", rot_dot, rot)  # dR/dt R^T
    w_ring = jnp.stack([w_hat[:, 2, 1], w_hat[:, 0, 2], w_hat[:, 1, 0]], axis=-1)
    w_base = jnp.repeat(w_ring[:3], 6, axis=0)
    r0 = jax.vmap(_quat_to_mat)(home_quat)  # cylinder home frame in its ring's frame
    u = jnp.einsum("lji,lkj,lk->li", r0, base_rot, s)  # leg direction in the cylinder's home frame
    ball = _quat_z_to(u)
    r_cyl = base_rot @ r0 @ jax.vmap(_quat_to_mat)(ball)
    w_cyl = jnp.cross(s, s_dot)  # no spin about the leg axis
    w_rel_child = jnp.einsum("lji,lj->li", r_cyl, w_cyl - w_base)
    qpos = jnp.concatenate([q_to_qpos(brace, q), ball.reshape(-1), length - home_length])
    qvel = jnp.concatenate([qd_to_qvel(q, qd), w_rel_child.reshape(-1), length_dot])
    return qpos, qvel


def _quat_to_mat(quat):
    w, x, y, z = quat
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def rigid_limb_forward_dynamics(rl: RigidLimbModel, q, qd, tau):
    """(qdd (18,), constraint violation (pos m, vel m/s)) from MuJoCo C at (q, qd), leg forces tau (18,) N.

    No torso. Rings' qdd from their free-joint qacc (`convert.qacc_to_qdd`).
    """
    data = mujoco.MjData(rl.model)
    rl.set_state(data, q, qd)
    data.ctrl[:] = np.asarray(tau, dtype=float)
    mujoco.mj_forward(rl.model, data)
    qdd = np.asarray(qacc_to_qdd(jnp.asarray(q), jnp.asarray(qd), data.qacc[rl.ring_dof]))
    return qdd, rl.constraint_violation(data)


@partial(jax.jit, static_argnames=())
def _ring_torso_qfrc(brace, torso, qpos, qvel):
    q = qpos_to_q(brace, qpos)
    return wrench_to_qfrc(qpos, torso_world_wrench(torso, q, qvel_to_qd(q, qvel)))


def rigid_limb_rollout(rl: RigidLimbModel, torso: Torso | None, state0: State, taus):
    """MuJoCo C RK4 rollout of the rigid-limb twin under leg forces taus (N, 18) N.

    The torso spring-damper (no mass) acts at every RK4 stage through `mjcb_passive`.
    Returns (State with N+1 rows, dict of per-step constraint violation: `violation_pos`
    (N+1,) max over legs of |tip - top joint| (m), `violation_vel` (N+1,) max |its rate|
    (m/s), and `spin` (N+1,) max |leg spin about its axis| (rad/s)).
    """
    taus = np.asarray(taus, dtype=float)
    if taus.ndim != 2 or taus.shape[1] != 18:
        raise ValueError(f"taus must have shape (N, 18), got {taus.shape}")
    m = rl.model
    data = mujoco.MjData(m)
    rl.set_state(data, np.asarray(state0.q), np.asarray(state0.qd))
    eq_rows = None

    def passive(model, d):
        if torso is not None:
            d.qfrc_passive[rl.ring_dof] += np.asarray(
                _ring_torso_qfrc(rl.brace, torso, d.qpos[rl.ring_qpos], d.qvel[rl.ring_dof]))

    previous = mujoco.get_mjcb_passive()
    mujoco.set_mjcb_passive(passive)
    qpos, qvel, viol_p, viol_v, spin = [], [], [], [], []
    try:
        for i in range(len(taus) + 1):
            mujoco.mj_forward(m, data)  # constraint rows at the current state
            if eq_rows is None:
                eq_rows = np.nonzero(data.efc_type[: data.nefc] == mujoco.mjtConstraint.mjCNSTR_EQUALITY)[0]
            qpos.append(data.qpos[rl.ring_qpos].copy()), qvel.append(data.qvel[rl.ring_dof].copy())
            viol_p.append(np.abs(data.efc_pos[eq_rows]).max()), viol_v.append(np.abs(data.efc_vel[eq_rows]).max())
            # Spin: angular velocity of each cylinder about its own z axis (world cvel -> axis).
            axis = data.xmat[rl.cyl_bodies].reshape(18, 3, 3)[:, :, 2]
            spin.append(np.abs(np.einsum("li,li->l", data.cvel[rl.cyl_bodies, :3], axis)).max())
            if i < len(taus):
                data.ctrl[:] = taus[i]
                mujoco.mj_step(m, data)
    finally:
        mujoco.set_mjcb_passive(previous)
    q, qd = _ring_states(rl.brace, jnp.asarray(np.stack(qpos)), jnp.asarray(np.stack(qvel)))
    diag = dict(violation_pos=np.array(viol_p), violation_vel=np.array(viol_v), spin=np.array(spin))
    return State(q=np.asarray(q), qd=np.asarray(qd)), diag


@jax.jit
def _ring_states(brace, qpos, qvel):
    def one(p, v):
        q = qpos_to_q(brace, p)
        return q, qvel_to_qd(q, v)

    return jax.vmap(one)(qpos, qvel)
