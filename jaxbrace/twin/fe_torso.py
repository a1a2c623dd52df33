"""MB-FE-style torso in MuJoCo C (paper Section 2.1 / 4.1), with the brace of `mjcf`: model
building and the experiment as a simulation. Its analysis (stiffness fits, pressures, the
Eq. (40) pipeline) is in `jaxbrace.experiments.fe_analysis`.

The patient scan of the paper is not available, so the torso is a parametric elliptic
cylinder (`TorsoShape`), meshed with linear tetrahedra and simulated as a MuJoCo 3D flex
with the paper's material (E = 10 kPa, nu = 0.394, rho = 1250 kg/m^3). Its lowest layers
(hip and lumbar region, below `pinned_height`) are pinned to ring A (sitting posture).
18 rectangular pads (6 cm^2 faces) on rings B, C, D just touch the torso at home (see pad_clearance).
The rings are driven along the paper's -12 mm x cubic by stiff PD position actuators on
the leg lengths `jb.leg_lengths(cubic(t))`; the contact force on the rings is read from
the constraint force on their free joints.

Torso weight: with E = 10 kPa, a 0.5 m column of rho = 1250 kg/m^3 would sag by ~30 %
under gravity (rho g H / E = 0.6). The paper does not say how it handles this; here the
flex vertices carry an upward xfrc_applied equal to their weight (torso weightless), while
the rings keep gravity, so that the actuator forces include gravity support as in Eq. (40).
"""

from typing import NamedTuple

import numpy as np

import mujoco

from .._types import Brace
from .mjcf import brace_mjcf

YOUNG, POISSON, DENSITY = 1.0e4, 0.394, 1250.0  # paper Section 2.1
PAD_AREA = 6e-4  # m^2, paper Section 4.1
FLEX_RADIUS = 0.002  # m: MuJoCo's flex collision radius (contacts start this far off the mesh)


class TorsoShape(NamedTuple):
    """Parametric torso: an elliptic cylinder along y from y = 0 (ring A) up."""

    half_width: float = 0.15  # a, along x (coronal), m
    half_depth: float = 0.10  # b, along z (sagittal), m
    height: float = 0.50  # m (paper's interface frames span 0 to 507 mm)
    centre_x: float = -0.015  # axis position in {A} (the rings' centres), m
    centre_z: float = -0.008
    n_cross: int = 4  # hexahedra across the section (per direction)
    n_height: int = 8  # hexahedra along y
    pinned_height: float = 0.07  # vertices with y below this are pinned (hip, lumbar), m


class FEParams(NamedTuple):
    """Contact, drive and run settings of the FE experiment."""

    solref: tuple = (0.01, 1.0)  # contact (timeconst s, dampratio)
    solimp: tuple = (0.9, 0.95, 0.001, 0.5, 2.0)  # MuJoCo default
    flex_damping: float = 0.05  # Rayleigh stiffness-proportional damping of the flex, s
    kp: float = 3e4  # position-actuator stiffness per leg, N/m
    # Its damping, N s/m. The "discrete" integrator treats kv implicitly, so the recorded
    # (explicit) actuator_force differs from the force that acted by O(h kv d(ldot)):
    # ~1.6 N rms on ring B with kv = 1e3, 0.5 N with 300 (REPORT.md); kept small.
    kv: float = 100.0
    displacement: float = -12e-3  # ring x displacement, m
    move_duration: float = 1.0  # cubic move, s
    hold: float = 0.5  # held afterwards, s
    timestep: float = 2e-3  # s (1e-3 changes the forces by < 1 %, see REPORT.md)
    pad_angles_deg: tuple = (-35.0, 0.0, 35.0, 145.0, 180.0, 215.0)  # around the torso axis
    pad_thickness: float = 0.01  # m
    pad_size: tuple = (0.02, 0.03)  # tangential x vertical face, m (6 cm^2)
    integrator: str = "discrete"  # MuJoCo 4: flex elasticity needs "discrete" or "Euler"
    moving_rings: tuple = (0, 1, 2)  # rings driven (0, 1, 2 = B, C, D); the others held home
    # Gap between the mesh surface and a pad's face, m. The flex collides with a radius of
    # FLEX_RADIUS, so a pad on the surface (0.0, the first version) starts 2 mm deep in
    # contact (a preload); FLEX_RADIUS makes the pads just touch at home (dist = 0).
    pad_clearance: float = FLEX_RADIUS
    young: float = YOUNG  # Pa (the paper's 10 kPa; varied in the E sweep)


_PATHS = ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0))  # Kuhn split: monotone paths 000 -> 111


def torso_mesh(shape: TorsoShape):
    """Tetrahedral mesh of the elliptic cylinder.

    A structured n_cross x n_height x n_cross grid of hexahedra on [-1, 1]^2 x [0, 1] is
    mapped square -> disc (x sqrt(1 - z^2/2), z sqrt(1 - x^2/2)) and scaled to (a, b, H);
    each hexahedron is split into 6 tetrahedra along its main diagonal (conforming).
    Returns points (V, 3) in {A} (m) and tets (E, 4) int, all of positive volume.
    """
    n, m = int(shape.n_cross), int(shape.n_height)
    if n < 2 or m < 2:
        raise ValueError(f"n_cross and n_height must be >= 2, got {n}, {m}")
    if min(shape.half_width, shape.half_depth, shape.height) <= 0:
        raise ValueError("torso dimensions must be positive")
    u = np.linspace(-1.0, 1.0, n + 1)
    return structured_torso_mesh(shape, u, np.linspace(0.0, 1.0, m + 1), u)


def _square_to_disc(x, z):
    return x * np.sqrt(1 - z**2 / 2), z * np.sqrt(1 - x**2 / 2)


def structured_torso_mesh(shape: TorsoShape, ux, yh, uz, half=False):
    """Tetrahedral mesh of the elliptic cylinder on a tensor grid of 1-D node coordinates.

    ux, uz: increasing node coordinates on [-1, 1] of the square (mapped square -> disc as
    in `torso_mesh`); yh: increasing heights on [0, 1] (x shape.height). half: uz on
    [0, 1] instead, the half z >= shape.centre_z (for a mirror-symmetric model).
    Returns points (V, 3) m and tets (E, 4), every volume positive; with uniform
    coordinates it is `torso_mesh` (same node order and tets).
    """
    ux, yh, uz = (np.asarray(c, float) for c in (ux, yh, uz))
    uz_lo = 0.0 if half else -1.0
    for name, c, lo, hi in (("ux", ux, -1.0, 1.0), ("yh", yh, 0.0, 1.0), ("uz", uz, uz_lo, 1.0)):
        if c.ndim != 1 or len(c) < 3 or np.any(np.diff(c) <= 0) or c[0] != lo or c[-1] != hi:
            raise ValueError(f"{name} must be >= 3 increasing coordinates from {lo} to {hi}")
    n, m, p = len(ux) - 1, len(yh) - 1, len(uz) - 1
    ix, iy, iz = np.meshgrid(np.arange(n + 1), np.arange(m + 1), np.arange(p + 1), indexing="ij")
    xd, zd = _square_to_disc(ux[ix], uz[iz])
    pts = np.stack([shape.centre_x + shape.half_width * xd, shape.height * yh[iy],
                    shape.centre_z + shape.half_depth * zd], axis=-1).reshape(-1, 3)
    i, j, k = (a.ravel() for a in np.meshgrid(np.arange(n), np.arange(m), np.arange(p), indexing="ij"))
    idx = lambda a, b, c: (a * (m + 1) + b) * (p + 1) + c
    tets = []
    for path in _PATHS:
        c = [0, 0, 0]
        verts = [idx(i, j, k)]
        for axis in path:
            c[axis] += 1
            verts.append(idx(i + c[0], j + c[1], k + c[2]))
        tets.append(np.stack(verts, axis=1))
    # hexahedron-major order: the 6 tets of each hexahedron together
    tets = np.stack(tets, axis=1).reshape(-1, 4)
    vol = signed_volumes(pts, tets)
    flip = vol < 0
    tets[flip, 2], tets[flip, 3] = tets[flip, 3].copy(), tets[flip, 2].copy()
    return pts, tets


def signed_volumes(pts, tets):
    """(E,) signed tetrahedron volumes (m^3)."""
    a, b, c, d = (pts[tets[:, r]] for r in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0


def mesh_volume(pts, tets):
    """Total volume of a tetrahedral mesh (m^3)."""
    return float(np.sum(np.abs(signed_volumes(pts, tets))))


def _surface_radius(shape: TorsoShape, phi):
    """Distance from the axis to the faceted mesh surface along direction phi (rad), and
    the outward normal of that facet, in the xz plane."""
    n = int(shape.n_cross)
    u = np.linspace(-1.0, 1.0, n + 1)
    # Boundary nodes of the mapped square, counter-clockwise.
    sq = [(1.0, z) for z in u] + [(x, 1.0) for x in u[::-1][1:]] + \
         [(-1.0, z) for z in u[::-1][1:]] + [(x, -1.0) for x in u[1:-1]]
    ring = np.array([[shape.half_width * x * np.sqrt(1 - z**2 / 2), shape.half_depth * z * np.sqrt(1 - x**2 / 2)]
                     for x, z in sq])
    d = np.array([np.cos(phi), np.sin(phi)])
    best = None
    for j in range(len(ring)):
        p, q = ring[j], ring[(j + 1) % len(ring)]
        # Solve t d = p + s (q - p).
        mat = np.array([d, p - q]).T
        if abs(np.linalg.det(mat)) < 1e-14:
            continue
        t, s = np.linalg.solve(mat, p)
        if t > 0 and -1e-12 <= s <= 1 + 1e-12 and (best is None or t < best[0]):
            e = q - p
            normal = np.array([e[1], -e[0]]) / np.linalg.norm(e)
            if normal @ d < 0:
                normal = -normal
            best = (t, normal)
    return best


def pad_layout(brace: Brace, shape: TorsoShape, params: FEParams):
    """Pads (18): ring index k (0..2 = B, C, D), centre in {A} (3,), outward normal (3,)."""
    pads = []
    for k in range(3):
        y = float(brace.ring_origins[k][1])
        for deg in params.pad_angles_deg:
            phi = np.deg2rad(deg)
            r, nrm = _surface_radius(shape, phi)
            surf = np.array([shape.centre_x + r * np.cos(phi), y, shape.centre_z + r * np.sin(phi)])
            normal = np.array([nrm[0], 0.0, nrm[1]])
            pads.append((k, surf + (0.5 * params.pad_thickness + params.pad_clearance) * normal, normal))
    return pads


def _pad_xml(brace, pads, params):
    """{ring body index: MJCF of its pads} (box local x = the outward normal)."""
    out = {1: [], 2: [], 3: []}
    hx = 0.5 * params.pad_thickness
    hy, hz = 0.5 * params.pad_size[0], 0.5 * params.pad_size[1]
    for p, (k, centre, normal) in enumerate(pads):
        local = centre - np.asarray(brace.ring_origins[k])
        yaxis = np.array([0.0, 1.0, 0.0])
        tang = np.cross(yaxis, normal)
        # Columns: box x = normal, box y = tangent (width), box z = spine axis (height).
        rot = np.stack([normal, tang, yaxis], axis=1)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, rot.reshape(-1))
        out[k + 1].append(
            f'<geom name="pad{p}" type="box" size="{hx:.17g} {hy:.17g} {hz:.17g}" '
            f'pos="{local[0]:.17g} {local[1]:.17g} {local[2]:.17g}" '
            f'quat="{quat[0]:.17g} {quat[1]:.17g} {quat[2]:.17g} {quat[3]:.17g}" '
            f'contype="1" conaffinity="1" condim="3" density="0" rgba="0.9 0.2 0.2 1"/>'
        )
    return {k: "\n      ".join(v) for k, v in out.items()}


def fe_model(brace: Brace, shape: TorsoShape = TorsoShape(), params: FEParams = FEParams(),
             actuator: str = "position"):
    """(MjModel, info dict) of brace + flex torso + pads.

    actuator: "position" (ctrl = leg length, the PD drive of `params.kp`, `params.kv`) or
    "motor" (ctrl = leg force, N: the closed loop of `jb.FEPlant`).

    info: points, tets, mass (kg), volume (m^3), pads (list of (ring, centre, normal)),
    pad_geoms (18,) geom ids, flex_bodies (ids of the unpinned vertex bodies).
    """
    pts, tets = torso_mesh(shape)
    volume = mesh_volume(pts, tets)
    mass = DENSITY * volume
    pinned = np.nonzero(pts[:, 1] < shape.pinned_height)[0]
    pads = pad_layout(brace, shape, params)
    sr = " ".join(f"{x:.17g}" for x in params.solref)
    si = " ".join(f"{x:.17g}" for x in params.solimp)
    flex = f'''<flexcomp name="torso" type="direct" dim="3" radius="{FLEX_RADIUS:.17g}" mass="{mass:.17g}"
        point="{" ".join(f"{x:.17g}" for x in pts.ravel())}"
        element="{" ".join(str(int(i)) for i in tets.ravel())}" rgba="0.9 0.75 0.6 0.5">
      <elasticity young="{params.young:.17g}" poisson="{POISSON:.17g}" damping="{params.flex_damping:.17g}"/>
      <contact contype="1" conaffinity="1" condim="3" solref="{sr}" solimp="{si}" selfcollide="none"/>
      <pin id="{" ".join(str(int(i)) for i in pinned)}"/>
    </flexcomp>'''
    xml = brace_mjcf(
        brace, timestep=params.timestep, integrator=params.integrator, extra_worldbody=flex,
        extra_body=_pad_xml(brace, pads, params), contact=True,
        actuator=actuator, position_gains=(params.kp, params.kv),
    )
    model = mujoco.MjModel.from_xml_string(xml)
    flex_bodies = np.unique(model.flex_vertbodyid[model.flex_vertbodyid > 0])
    pad_geoms = np.array([model.geom(f"pad{p}").id for p in range(len(pads))])
    info = dict(points=pts, tets=tets, mass=mass, volume=volume, pads=pads,
                pad_geoms=pad_geoms, flex_bodies=flex_bodies, n_pinned=len(pinned))
    return model, info


def _pad_contacts(model, data, pad_geoms):
    """The contacts in `data` that touch a pad, in the order MuJoCo lists them: (contact
    indices (m,), their pad (m,), the sign (m,) that turns MuJoCo's contact force into the
    force of the torso on the pad)."""
    pad_of = np.full(model.ngeom, -1)
    pad_of[np.asarray(pad_geoms, dtype=int)] = np.arange(len(pad_geoms))
    geoms = np.asarray(data.contact.geom).reshape(-1, 2)
    on_first = pad_of[geoms[:, 0]] >= 0
    pad = np.where(on_first, pad_of[geoms[:, 0]], pad_of[geoms[:, 1]])
    touching = np.nonzero(pad >= 0)[0]
    # MuJoCo's force acts on geom2 (the frame's normal points from geom1 to geom2): on a pad
    # that is geom1 it is the opposite.
    return touching, pad[touching], np.where(on_first[touching], -1.0, 1.0)


def pad_contact_distances(model, data, pad_geoms):
    """(n,) `contact.dist` (m, < 0 = penetration) of every pad-torso contact in `data`."""
    touching, _, _ = _pad_contacts(model, data, pad_geoms)
    return np.asarray(data.contact.dist).reshape(-1)[touching]


def pad_contact_forces(model, data, pad_geoms):
    """(n_pads, 3) world force that the torso exerts on each pad (sum over its contacts, in
    the order MuJoCo lists them)."""
    touching, pad, sign = _pad_contacts(model, data, pad_geoms)
    local = np.zeros((len(touching), 6))  # [normal, two tangential, three torsional] per contact
    for row, i in enumerate(touching):  # one call per pad contact (a few dozen)
        mujoco.mj_contactForce(model, data, int(i), local[row])
    frames = np.asarray(data.contact.frame).reshape(-1, 3, 3)[touching]  # rows: the frame's axes
    world = np.matmul(np.swapaxes(frames, 1, 2), local[:, :3, None])[..., 0]
    out = np.zeros((len(pad_geoms), 3))
    np.add.at(out, pad, sign[:, None] * world)  # in contact order
    return out


def run_fe_experiment(brace: Brace, shape: TorsoShape = TorsoShape(), params: FEParams = FEParams(),
                      record_every: int = 3):
    """Drive every ring `params.displacement` in x along the cubic; record the interaction.

    Returns a dict of arrays sampled every `record_every` steps: t (T,), q (T, 18) measured
    ring poses, q_des (T, 18), tau (T, 18) actuator forces (N, + pushes the ends apart),
    pad_force (T, 18, 3) force of the torso on each pad ({A}, N), ring_contact (T, 3, 6)
    generalised constraint force on each ring's free joint ([force in {A}, torque in the
    body frame]), home_dist (n,) contact.dist of the pad contacts at t = 0, plus `info`
    of `fe_model`.
    """
    import jax.numpy as jnp

    from .._trajectory import cubic_trajectory
    from .simulate import get_state

    model, info = fe_model(brace, shape, params)
    data = mujoco.MjData(model)
    # Weightless torso: cancel gravity on each free vertex body.
    for b in info["flex_bodies"]:
        data.xfrc_applied[b, :3] = -model.body_mass[b] * model.opt.gravity
    target = np.zeros(18)
    for k in params.moving_rings:
        if k not in (0, 1, 2):
            raise ValueError(f"moving_rings must be in (0, 1, 2), got {params.moving_rings}")
        target[6 * k] = params.displacement
    target = jnp.asarray(target)
    n_steps = int(round((params.move_duration + params.hold) / params.timestep))
    times = np.arange(n_steps + 1) * params.timestep
    q_des_all = np.asarray(cubic_trajectory(target, params.move_duration, jnp.asarray(times))[0])
    lengths = np.asarray(jax_vmap_lengths(brace, q_des_all))
    rows = dict(t=[], q=[], q_des=[], tau=[], pad_force=[], ring_contact=[])
    dof = [model.jnt_dofadr[model.joint(f"free{k + 1}").id] for k in range(3)]
    for i in range(n_steps + 1):
        data.ctrl[:] = lengths[i]  # the target at the current time (recorded tau consistent)
        if i % record_every == 0:
            mujoco.mj_forward(model, data)
            if i == 0:
                home_dist = pad_contact_distances(model, data, info["pad_geoms"])
            q, _ = get_state(brace, data)
            rows["t"].append(data.time)
            rows["q"].append(q)
            rows["q_des"].append(q_des_all[i])
            rows["tau"].append(data.actuator_force.copy())
            rows["pad_force"].append(pad_contact_forces(model, data, info["pad_geoms"]))
            rows["ring_contact"].append(np.stack([data.qfrc_constraint[a:a + 6] for a in dof]))
        if i < n_steps:
            mujoco.mj_step(model, data)
            if data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0 or not np.all(np.isfinite(data.qpos)):
                raise FloatingPointError(f"FE run diverged at t = {data.time:.4f} s")
    out = {k: np.asarray(v) for k, v in rows.items()}
    out["info"] = info
    out["move_duration"] = params.move_duration
    out["home_dist"] = home_dist  # contact.dist of the pad contacts at t = 0 (m)
    return out


def jax_vmap_lengths(brace, qs):
    """(T, 18) poses -> (T, 18) leg lengths (m)."""
    import jax

    from .._kinematics import leg_lengths

    return jax.jit(jax.vmap(lambda q: leg_lengths(brace, q)))(qs)


# The name the first version used (kept for callers such as a MuJoCo + FE plant).
