"""MJCF of the brace, generated from a `Brace` (and optionally a `Torso`): no hand-kept XML.

Model (one body per ring, legs as massless spatial tendons):

* ring A is the world body (MuJoCo body 0); rings B, C, D are free bodies (bodies 1-3) whose frames
  start at `brace.ring_origins` with axes parallel to {A}; each has its Table 2 mass and
  inertia (`brace.ring_inertia`, about the frame origin in ring axes) as an explicit
  `<inertial>`, so that the visual geoms (contype = conaffinity = 0) carry no mass;
* a site at every joint: `a{k}_{i}` = `brace.lower_points[k, i]` on body k and
  `b{k}_{i}` = `brace.upper_points[k, i]` on body k+1 (k = 0, 1, 2 is SGP k+1);
* 18 spatial tendons `leg{k}_{i}` between the two sites of each leg and 18 `motor`
  actuators on them (gear 1, no control limit): MuJoCo applies the generalised force
  (d length / dq)^T ctrl, so a positive control pushes the leg's ends apart, as tau does;
* gravity `brace.gravity`, contacts disabled (nothing collides in the rigid twin);
* the torso is NOT in the XML: it enters as an external wrench per ring each step or each
  integrator stage (see `convert.torso_xfrc` and `simulate`). Its mass M_T can be added as
  `dof_armature` (`build_model(..., torso=...)`), see `build_model`.

Left out (the JAX core has them): the limb masses and inertias (cylinders and pistons).
Tendon legs are massless, so the exact cross-check uses a brace whose limb masses are zero
(`massless_limbs`); the difference that the real limbs make is measured in `report`.
"""

import numpy as np

import mujoco

from .._types import Brace, Torso

RING_NAMES = ("ringA", "ringB", "ringC", "ringD")
N_RINGS = 3
N_LEGS = 18


def _f(x) -> str:
    """Float to text without loss (17 significant digits round-trip a float64)."""
    return f"{float(x):.17g}"


def _vec(v) -> str:
    return " ".join(_f(x) for x in np.ravel(v))


def massless_limbs(brace: Brace) -> Brace:
    """The brace with zero cylinder and piston masses and inertias (what tendon legs model)."""
    zero = np.zeros(N_LEGS)
    return brace._replace(
        cylinder_mass=zero, piston_mass=zero, cylinder_inertia=zero, piston_inertia=zero
    )


def _check_brace(brace: Brace):
    shapes = dict(
        lower_points=(3, 6, 3), upper_points=(3, 6, 3), ring_origins=(3, 3),
        ring_mass=(3,), ring_inertia=(3, 3, 3), gravity=(3,),
    )
    for name, shape in shapes.items():
        arr = np.asarray(getattr(brace, name))
        if arr.shape != shape:
            raise ValueError(f"brace.{name} has shape {arr.shape}, expected {shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"brace.{name} has non-finite entries")
    if np.any(np.asarray(brace.ring_mass) <= 0):
        raise ValueError("brace.ring_mass must be positive (MuJoCo free bodies need mass)")
    for k, inertia in enumerate(np.asarray(brace.ring_inertia)):
        if not np.allclose(inertia, inertia.T) or np.any(np.linalg.eigvalsh(inertia) <= 0):
            raise ValueError(f"brace.ring_inertia[{k}] must be symmetric positive definite")


def brace_mjcf(
    brace: Brace,
    timestep: float = 1e-3,
    integrator: str = "RK4",
    extra_worldbody: str = "",
    extra_body: dict | None = None,
    contact: bool = False,
    gravity=None,
    actuator: str = "motor",
    position_gains=(0.0, 0.0),
    extra_option: str = "",
    extra_xml: str = "",
) -> str:
    """MJCF text of the brace.

    Args:
      brace: the `Brace` (SI units). Only rings, joints and gravity are used.
      timestep: s. integrator: MuJoCo integrator name ("RK4", "Euler", "implicitfast").
      extra_worldbody: MJCF appended inside <worldbody> (the FE torso uses it).
      extra_body: {ring index 0..3: MJCF} appended inside that ring's body (contact pads).
      contact: enable contacts (False for the rigid twin).
      gravity: (3,) overrides brace.gravity (the FE experiment switches it off).
      actuator: "motor" (ctrl = leg force, N) or "position" (ctrl = leg length, m, with
        force kp (ctrl - length) - kv d length/dt; `position_gains` = (kp N/m, kv N s/m)),
        or "none" (passive tendons, e.g. when the legs are rigid bodies with their own motors).
      extra_option: attributes added to <option> (e.g. solver tolerance).
      extra_xml: MJCF sections appended inside <mujoco> (equality, more actuators).
    """
    _check_brace(brace)
    if timestep <= 0:
        raise ValueError(f"timestep must be positive, got {timestep}")
    if actuator not in ("motor", "position", "none"):
        raise ValueError(f"actuator must be 'motor', 'position' or 'none', got {actuator!r}")
    extra_body = extra_body or {}
    lower = np.asarray(brace.lower_points)
    upper = np.asarray(brace.upper_points)
    origins = np.asarray(brace.ring_origins)
    g = np.asarray(brace.gravity if gravity is None else gravity)

    def sites(body):
        out = []
        if body < 3:
            for i in range(6):
                out.append(f'<site name="a{body}_{i}" pos="{_vec(lower[body, i])}" size="0.006" rgba="0.2 0.4 1 1"/>')
        if body > 0:
            for i in range(6):
                out.append(f'<site name="b{body - 1}_{i}" pos="{_vec(upper[body - 1, i])}" size="0.006" rgba="1 0.4 0.2 1"/>')
        return "\n      ".join(out)

    def ring_geoms(body):
        # Visual only: a capsule loop through the joints this ring carries.
        pts = []
        if body < 3:
            pts.append(lower[body])
        if body > 0:
            pts.append(upper[body - 1])
        pts = np.concatenate(pts)
        centre = pts.mean(axis=0)
        ang = np.arctan2(pts[:, 2] - centre[2], pts[:, 0] - centre[0])
        pts = pts[np.argsort(ang)]
        out = []
        for j in range(len(pts)):
            p, r = pts[j], pts[(j + 1) % len(pts)]
            out.append(
                f'<geom type="capsule" fromto="{_vec(p)} {_vec(r)}" size="0.006" '
                f'contype="0" conaffinity="0" density="0" group="1" rgba="0.7 0.7 0.7 0.6"/>'
            )
        return "\n      ".join(out)

    # Ring A is {A} itself: its geoms and sites sit in the world body (MuJoCo body 0), so
    # that rings B, C, D are MuJoCo bodies 1, 2, 3.
    bodies = [
        f'''{ring_geoms(0)}
    {sites(0)}
    {extra_body.get(0, "")}'''
    ]
    for k in range(1, 4):
        inertia = np.asarray(brace.ring_inertia[k - 1])
        full = [inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]]
        # Geom and site positions are in the body frame, whose origin is the ring origin.
        bodies.append(
            f'''<body name="{RING_NAMES[k]}" pos="{_vec(origins[k - 1])}">
      <freejoint name="free{k}"/>
      <inertial pos="0 0 0" mass="{_f(brace.ring_mass[k - 1])}" fullinertia="{_vec(full)}"/>
      {ring_geoms(k)}
      {sites(k)}
      {extra_body.get(k, "")}
    </body>'''
        )
    tendons, actuators = [], []
    kp, kv = position_gains
    for k in range(3):
        for i in range(6):
            name = f"leg{k}_{i}"
            tendons.append(
                f'<spatial name="{name}" width="0.004" rgba="0.1 0.8 0.1 1">'
                f'<site site="a{k}_{i}"/><site site="b{k}_{i}"/></spatial>'
            )
            if actuator == "none":
                pass
            elif actuator == "motor":
                actuators.append(f'<motor name="act{k}_{i}" tendon="{name}" gear="1" ctrllimited="false"/>')
            else:
                actuators.append(
                    f'<position name="act{k}_{i}" tendon="{name}" kp="{_f(kp)}" kv="{_f(kv)}" ctrllimited="false"/>'
                )
    flag = "" if contact else '<flag contact="disable"/>'
    nl = "\n    "
    return f'''<mujoco model="jaxbrace_twin">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{_f(timestep)}" integrator="{integrator}" gravity="{_vec(g)}" {extra_option}>
    {flag}
  </option>
  <worldbody>
    {nl.join(bodies)}
    {extra_worldbody}
  </worldbody>
  <tendon>
    {nl.join(tendons)}
  </tendon>
  <actuator>
    {nl.join(actuators)}
  </actuator>
  {extra_xml}
</mujoco>
'''


def build_model(brace: Brace, torso: Torso | None = None, **mjcf_kwargs) -> mujoco.MjModel:
    """Compiled MjModel of `brace_mjcf(brace, **mjcf_kwargs)`.

    With a `torso`, its mass M_T (3, 6) is added as `dof_armature` of the free joints:
    a constant diagonal mass on the dofs, without gravity and without velocity terms,
    which is exactly how M_T enters our Eq. (1) for the translations (free-joint linear
    dofs are d(position)/dt in {A}). The rotational dofs of a free joint are the angular
    velocity in the body frame, not dtheta/dt: the armature equals our diag(M_T) at
    theta = 0, and for an isotropic rotational M_T (our config) differs from it by
    O(|theta|^2) only (|J_l^-1 w|^2 = |w|^2 + O(|theta|^2 |w|^2)).
    """
    model = mujoco.MjModel.from_xml_string(brace_mjcf(brace, **mjcf_kwargs))
    if torso is not None:
        mass = np.asarray(torso.mass, dtype=float)
        if mass.shape != (3, 6) or np.any(mass < 0):
            raise ValueError(f"torso.mass must be (3, 6) and non-negative, got shape {mass.shape}")
        for k in range(3):
            adr = model.jnt_dofadr[model.joint(f"free{k + 1}").id]
            model.dof_armature[adr : adr + 6] = mass[k]
    return model
