"""Loading and validating the TOML configs in `configs/`.

Every check raises `ConfigError` (a ValueError) that names the file, the field and
what was expected. Nothing is defaulted silently: a field is either present or has a
default written in this module's schema.
"""

import difflib
import importlib.resources
import math
import tomllib
import warnings
from pathlib import Path

import numpy as np



def _packaged_config_dir() -> Path:
    """The default TOML files: `jaxbrace/configs/` in an installed wheel (the top-level
    `configs/` folder, shipped by hatchling's force-include), `configs/` in a checkout."""
    packaged = Path(str(importlib.resources.files("jaxbrace"))) / "configs"
    return packaged if packaged.is_dir() else Path(__file__).resolve().parent.parent / "configs"


CONFIG_DIR = _packaged_config_dir()
DEFAULT_BRACE = CONFIG_DIR / "brace.toml"
DEFAULT_TORSO = CONFIG_DIR / "torso.toml"
DEFAULT_SCENARIO = CONFIG_DIR / "scenario.toml"
# The files a `--config DIR` folder may hold (tuning.toml is read by `tuning`).
CONFIG_NAMES = ("brace", "torso", "controller", "scenario", "sensors", "safety", "tuning")


def config_paths(config_dir=None) -> dict:
    """name -> TOML path for each of CONFIG_NAMES: `<config_dir>/<name>.toml` where that file
    exists, else None (the packaged default). Unknown .toml files in the folder are an error
    (a misspelt file name would otherwise be ignored silently)."""
    out = dict.fromkeys(CONFIG_NAMES)
    if config_dir is None:
        return out
    folder = Path(config_dir)
    if not folder.is_dir():
        raise ConfigError(f"{folder}: --config: not a folder (expected a folder of TOML files "
                          f"named {', '.join(n + '.toml' for n in CONFIG_NAMES)})")
    for path in sorted(folder.glob("*.toml")):
        if path.stem not in CONFIG_NAMES:
            close = difflib.get_close_matches(path.stem, CONFIG_NAMES, n=1)
            hint = f"; did you mean {close[0]}.toml?" if close else ""
            raise ConfigError(f"{path}: unknown config file (known: "
                              f"{', '.join(n + '.toml' for n in CONFIG_NAMES)}){hint}")
        out[path.stem] = path
    return out

MM = 1e-3  # the unit of every config key ending in _mm
MIN_DT = 1e-5  # s
MAX_STEPS = 2_000_000
MAX_MOVE_MM, MAX_MOVE_RAD = 100.0, 0.5  # largest move a scenario may ask for
# Legs outside this range are not a brace's (usually a units mistake).
MIN_LEG_LENGTH, MAX_LEG_LENGTH = 0.01, 2.0  # m
# Platform Jacobians (dimensionless, see platform_condition_numbers) worse than this
# are rejected as (near-)singular geometry. The paper's repaired geometry gives ~20-60.
MAX_PLATFORM_CONDITION = 1e4


class ConfigError(ValueError):
    """A config file is malformed; the message names the file and the field."""


class ConfigWarning(UserWarning):
    """A config value is allowed but far outside the range of real braces or patients
    (often a units mistake); the message names the file, the field and the range."""


def _has_bool(value) -> bool:
    if isinstance(value, bool):
        return True
    return isinstance(value, list) and any(_has_bool(v) for v in value)


class _Reader:
    """Typed access to one TOML table, recording which keys were used."""

    def __init__(self, path, data, section):
        self.path, self.section = path, section
        if section not in data:
            self.fail(None, "missing section")
        self.table = data[section]
        if not isinstance(self.table, dict):
            self.fail(None, "expected a table")
        self.used = set()

    def fail(self, key, message):
        field = f"[{self.section}]" if key is None else f"[{self.section}].{key}"
        raise ConfigError(f"{self.path}: {field}: {message}")

    def array(self, key, shape, *, positive=False, nonnegative=False, default=None):
        self.used.add(key)
        if key not in self.table:
            if default is None:
                close = difflib.get_close_matches(key, [k for k in self.table if k not in self.used], n=1)
                hint = f"; is {close[0]!r} a misspelling of it?" if close else ""
                self.fail(key, f"missing (expected an array of shape {shape}){hint}")
            value = default
        else:
            value = self.table[key]
        if _has_bool(value):  # numpy reads true as 1.0
            self.fail(key, f"expected numbers, got a boolean in {value!r}")
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            self.fail(key, f"expected numbers of shape {shape}, got {value!r}")
        if arr.shape != tuple(shape):
            self.fail(key, f"expected shape {tuple(shape)}, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            self.fail(key, "contains NaN or infinity")
        if positive and not np.all(arr > 0):
            self.fail(key, "every entry must be > 0")
        if nonnegative and not np.all(arr >= 0):
            self.fail(key, "every entry must be >= 0")
        return arr

    def number(self, key, *, positive=False, nonnegative=False, default=None, maximum=None):
        arr = self.array(key, (), positive=positive, nonnegative=nonnegative, default=default)
        if maximum is not None and arr > maximum:
            self.fail(key, f"must be <= {maximum}")
        return float(arr)

    def plausible(self, key, arr, lo, hi, unit, what):
        """Warn (ConfigWarning) where entries of arr lie outside [lo, hi] (a units check)."""
        bad = np.asarray(arr)[(np.asarray(arr) < lo) | (np.asarray(arr) > hi)]
        if bad.size:
            warnings.warn(f"{self.path}: [{self.section}].{key}: {bad.ravel()[0]:g} {unit} is outside "
                          f"{lo:g}-{hi:g} {unit}, the plausible range for {what} (check the units)",
                          ConfigWarning, stacklevel=3)

    def string(self, key, choices, default=None):
        self.used.add(key)
        value = self.table.get(key, default)
        if value is None:
            self.fail(key, f"missing (expected one of {choices})")
        if value not in choices:
            self.fail(key, f"expected one of {choices}, got {value!r}")
        return value

    def done(self):
        unknown = sorted(set(self.table) - self.used)
        if unknown:
            close = difflib.get_close_matches(unknown[0], sorted(self.used), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            self.fail(unknown[0], f"unknown key (known keys: {sorted(self.used)}){hint}")


def _read_toml(path):
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return path, tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from None


def _check_sections(path, data, known):
    unknown = sorted(set(data) - set(known))
    if unknown:
        close = difflib.get_close_matches(unknown[0], sorted(known), n=1)
        hint = f"; did you mean [{close[0]}]?" if close else ""
        raise ConfigError(f"{path}: [{unknown[0]}]: unknown section (known: {sorted(known)}){hint}")


def _check_inertia(reader, key, diag):
    """Principal moments must be positive and satisfy the triangle inequality."""
    diag = np.atleast_2d(diag)
    for row in diag:
        a, b, c = row
        if not (a + b >= c and b + c >= a and a + c >= b):
            reader.fail(key, f"principal moments {row.tolist()} violate the triangle inequality "
                             "(not a physical rigid-body inertia)")


def load_brace_arrays(path=None):
    """Read and validate a brace config; returns a dict of float64 numpy arrays in SI units."""
    path, data = _read_toml(DEFAULT_BRACE if path is None else path)
    _check_sections(path, data, ["geometry", "rings", "limbs", "actuators", "environment"])

    geo = _Reader(path, data, "geometry")
    # `units` is the unit of the joint coordinates a1..b3 only; keys ending in _mm are mm.
    scale = 1e-3 if geo.string("units", ["mm", "m"]) == "mm" else 1.0
    geo.string("ring_frame", ["centroid"], default="centroid")
    points = {k: geo.array(k, (3, 6)).T * scale for k in ["a1", "b1", "a2", "b2", "a3", "b3"]}
    geo.done()
    for k, p in points.items():
        if np.linalg.matrix_rank(p - p.mean(0), tol=1e-4) < 2:
            geo.fail(k, "the six joints are (nearly) collinear: singular platform geometry")

    # Body frames at the centroid of the joints each moving ring carries.
    origins = np.stack([
        np.concatenate([points["b1"], points["a2"]]).mean(0),
        np.concatenate([points["b2"], points["a3"]]).mean(0),
        points["b3"].mean(0),
    ])
    lower_world = np.stack([points["a1"], points["a2"], points["a3"]])
    upper_world = np.stack([points["b1"], points["b2"], points["b3"]])
    lower_origins = np.concatenate([np.zeros((1, 3)), origins[:2]])
    lower_points = lower_world - lower_origins[:, None, :]
    upper_points = upper_world - origins[:, None, :]

    lengths = np.linalg.norm(upper_world - lower_world, axis=-1).reshape(18)
    for i, length in enumerate(lengths):
        if not MIN_LEG_LENGTH <= length <= MAX_LEG_LENGTH:
            sgp, leg = divmod(i, 6)
            geo.fail(f"a{sgp + 1}/b{sgp + 1}",
                     f"leg {leg + 1} has length {length * 1e3:.4g} mm (a brace leg is "
                     f"{MIN_LEG_LENGTH * 1e3:g} mm to {MAX_LEG_LENGTH * 1e3:g} mm; check `units`)")

    rings = _Reader(path, data, "rings")
    ring_mass = rings.array("mass_kg", (3,), positive=True)
    ring_diag = rings.array("inertia_diag_kg_m2", (3, 3), positive=True)
    _check_inertia(rings, "inertia_diag_kg_m2", ring_diag)
    rings.done()

    limbs = _Reader(path, data, "limbs")
    cyl_mass = limbs.array("cylinder_mass_kg", (3, 6), positive=True).reshape(18)
    cyl_com = limbs.array("cylinder_com_mm", (3, 6), positive=True).reshape(18) * MM
    pis_mass = limbs.array("piston_mass_kg", (3, 6), positive=True).reshape(18)
    pis_com = limbs.array("piston_com_mm", (3, 6), positive=True).reshape(18) * MM
    cyl_diag = limbs.array("cylinder_inertia_diag_kg_m2", (3,), positive=True)
    pis_diag = limbs.array("piston_inertia_diag_kg_m2", (3,), positive=True)
    _check_inertia(limbs, "cylinder_inertia_diag_kg_m2", cyl_diag)
    _check_inertia(limbs, "piston_inertia_diag_kg_m2", pis_diag)
    for name, diag in [("cylinder", cyl_diag), ("piston", pis_diag)]:
        if not np.isclose(diag[1], diag[2], rtol=1e-9):
            limbs.fail(f"{name}_inertia_diag_kg_m2",
                       "the two transverse moments must be equal (axisymmetric leg body)")
    limbs.done()

    act = _Reader(path, data, "actuators")
    stroke = act.number("stroke_mm", positive=True) * MM
    max_force = act.number("max_force_n", positive=True)
    act.done()
    if stroke >= lengths.min():
        act.fail("stroke_mm", f"stroke {stroke * 1e3:.3g} mm reaches a zero-length leg "
                              f"(shortest leg {lengths.min() * 1e3:.3g} mm)")

    env = _Reader(path, data, "environment")
    gravity = env.array("gravity_m_s2", (3,))
    env.done()

    return dict(
        path=path,
        lower_points=lower_points,
        upper_points=upper_points,
        ring_origins=origins,
        ring_mass=ring_mass,
        ring_inertia=np.stack([np.diag(d) for d in ring_diag]),
        cylinder_mass=cyl_mass,
        cylinder_com=cyl_com,
        cylinder_inertia=np.full(18, cyl_diag[1]),
        piston_mass=pis_mass,
        piston_com=pis_com,
        piston_inertia=np.full(18, pis_diag[1]),
        home_lengths=lengths,
        stroke=np.full(18, stroke),
        max_force=np.full(18, max_force),
        gravity=gravity,
    )


def load_torso_arrays(path=None):
    """Read and validate a torso config; returns a dict of float64 numpy arrays."""
    path, data = _read_toml(DEFAULT_TORSO if path is None else path)
    _check_sections(path, data, ["torso"])
    t = _Reader(path, data, "torso")
    out = dict(
        mass=t.array("mass", (3, 6), nonnegative=True),
        damping=t.array("damping", (3, 6), nonnegative=True),
        stiffness=t.array("stiffness", (3, 6), nonnegative=True),
        rest_pose=t.array("rest_pose", (18,), default=np.zeros(18)),
    )
    t.done()
    # Thoracic x stiffness in vivo is 2758 +/- 361 N/m (paper ref. [13]); a value 1000x off
    # is a units mistake (N/mm), not a patient.
    t.plausible("stiffness", out["stiffness"][:, :3], 100.0, 1e5, "N/m", "a torso's translational stiffness")
    t.plausible("mass", out["mass"][:, :3], 0.0, 30.0, "kg", "the torso mass under one ring")
    t.plausible("damping", out["damping"][:, :3], 0.0, 1e4, "N s/m", "a torso's translational damping")
    return out


def load_scenario_dict(path=None, extra_sections=()):
    """Read and validate the common scenario sections; returns (path, data, dict).

    `extra_sections` lets later layers (controllers) declare sections they read.
    """
    path, data = _read_toml(DEFAULT_SCENARIO if path is None else path)
    _check_sections(path, data, ["simulation", "trajectory", *extra_sections])
    sim = _Reader(path, data, "simulation")
    dt = sim.number("dt_s", positive=True, maximum=0.1)
    if dt < MIN_DT:
        sim.fail("dt_s", f"{dt:g} s is below {MIN_DT:g} s (the 1 kHz control loop needs no finer step)")
    duration = sim.number("duration_s", positive=True)
    integrator = sim.string("integrator", ["rk4", "semi_implicit_euler"], default="rk4")
    sim.done()
    if duration < dt:
        sim.fail("duration_s", f"shorter than one time step dt_s = {dt}")
    n_steps = int(round(duration / dt))
    if not math.isclose(n_steps * dt, duration, rel_tol=1e-9, abs_tol=1e-12):
        sim.fail("duration_s", f"{duration} s is not a whole number of steps of dt_s = {dt}")
    if n_steps > MAX_STEPS:
        sim.fail("duration_s", f"{n_steps} steps of {dt:g} s (more than {MAX_STEPS}: the per-step "
                               "records would not fit in memory)")

    traj = _Reader(path, data, "trajectory")
    disp = traj.array("displacement_mm", (3, 6))
    t_move = traj.number("move_duration_s", positive=True)
    traj.done()
    if np.max(np.abs(disp[:, :3])) > MAX_MOVE_MM or np.max(np.abs(disp[:, 3:])) > MAX_MOVE_RAD:
        traj.fail("displacement_mm", f"a move beyond {MAX_MOVE_MM:g} mm or {MAX_MOVE_RAD:g} rad "
                                     "leaves the brace's workspace")
    small = np.abs(disp[:, 0])
    if np.any((small > 0) & (small < 0.1)):
        traj.plausible("displacement_mm", small[small > 0], 0.1, MAX_MOVE_MM, "mm",
                       "a corrective x move (metres written in a mm field?)")
    if t_move > duration:
        traj.fail("move_duration_s", f"{t_move} s exceeds the simulation duration {duration} s")
    scenario = dict(
        dt=dt,
        n_steps=n_steps,
        integrator=integrator,
        # mm for translations, rad for rotations as written
        displacement=np.concatenate([disp[:, :3] * 1e-3, disp[:, 3:]], axis=1).reshape(18),
        move_duration=t_move,
    )
    return path, data, scenario


DEFAULT_CONTROLLER = CONFIG_DIR / "controller.toml"


def load_controller_dict(path=None):
    """Read and validate a controller config; returns a dict of numpy arrays and options."""
    path, data = _read_toml(DEFAULT_CONTROLLER if path is None else path)
    _check_sections(path, data, ["impedance", "idc", "npic", "gain_sets", "rls",
                                 "force_tracking"])
    imp = _Reader(path, data, "impedance")
    out = dict(
        desired_mass=imp.array("mass_kg", (3,), positive=True),
        desired_damping=imp.array("damping_ns_per_m", (3,), positive=True),
        desired_stiffness=imp.array("stiffness_n_per_m", (3,), positive=True),
    )
    imp.done()
    idc = _Reader(path, data, "idc")
    kp_t, kd_t = idc.number("kp_translational", positive=True), idc.number("kd_translational", positive=True)
    kp_r, kd_r = idc.number("kp_rotational", positive=True), idc.number("kd_rotational", positive=True)
    idc.done()
    per_ring_kp = np.array([kp_t] * 3 + [kp_r] * 3)
    per_ring_kd = np.array([kd_t] * 3 + [kd_r] * 3)
    out.update(idc_kp=np.tile(per_ring_kp, 3), idc_kd=np.tile(per_ring_kd, 3))
    npic = _Reader(path, data, "npic")
    out.update(k1=npic.array("k1", (3,)), k2=npic.array("k2", (3,)), k3=npic.array("k3", (3,)))
    npic.done()
    gs = _Reader(path, data, "gain_sets")
    gain_sets = {name: gs.array(name, (3,)) for name in gs.table}
    gs.done()
    rls = _Reader(path, data, "rls")
    forgetting = rls.number("forgetting", positive=True, maximum=1.0)
    theta0 = rls.array("theta0", (3,))
    cov0 = rls.array("covariance0", (3,), positive=True)
    factor = rls.number("covariance_max_factor", positive=True)
    accel = rls.string("acceleration_source", ["model", "difference"])
    rls.done()
    if factor < 1.0:
        rls.fail("covariance_max_factor", "must be >= 1 (the bound cannot be below P(0))")
    out.update(rls_forgetting=forgetting, rls_theta0=np.tile(theta0, (3, 1)),
               rls_covariance0=np.tile(cov0, (3, 1)),
               rls_covariance_max_trace=np.full(3, factor * cov0.sum()))
    ft = _Reader(path, data, "force_tracking")
    out.update(force_reference=ft.array("reference_force_n", (3,)))
    ft.done()
    return dict(path=path, params=out, gain_sets=gain_sets, acceleration_source=accel)


DEFAULT_SENSORS = CONFIG_DIR / "sensors.toml"
SENSOR_CHANNELS = ("pose", "velocity", "wrench")
# key -> (default, rule); per-coordinate keys take (6,) (every ring) or (3, 6) (per ring)
_CHANNEL_ARRAYS = {"noise_std": "nonnegative", "bias": None, "quantum": "nonnegative",
                   "saturation": "nonnegative"}


def _per_coordinate(reader, key, rule):
    """(18,) from a (6,) or (3, 6) array of the table (zeros when absent)."""
    reader.used.add(key)
    value = reader.table.get(key, [0.0] * 6)
    shape = np.shape(np.asarray(value, dtype=object))
    shape = (3, 6) if shape == (3, 6) else (6,)
    arr = reader.array(key, shape, nonnegative=rule == "nonnegative", default=[0.0] * 6)
    return np.broadcast_to(arr, (3, 6)).reshape(18).copy()


def load_sensors_dict(path=None):
    """Read and validate a sensors config; returns dict(path, seed, exact_state, channels)
    with channels[name] = dict(noise_std, bias, quantum, saturation (18,) each,
    latency (int), cutoff_hz, dropout)."""
    path, data = _read_toml(DEFAULT_SENSORS if path is None else path)
    _check_sections(path, data, ["sensors", *SENSOR_CHANNELS])
    top = _Reader(path, data, "sensors")
    seed = top.number("seed", nonnegative=True)
    if seed != int(seed) or seed >= 2**32:
        top.fail("seed", f"expected an integer in [0, 2^32), got {seed}")
    top.used.add("exact_state")
    exact = top.table.get("exact_state", True)
    if not isinstance(exact, bool):
        top.fail("exact_state", f"expected true or false, got {exact!r}")
    top.done()
    channels = {}
    for name in SENSOR_CHANNELS:
        if name not in data:
            data = dict(data, **{name: {}})
        ch = _Reader(path, data, name)
        out = {key: _per_coordinate(ch, key, rule) for key, rule in _CHANNEL_ARRAYS.items()}
        latency = ch.number("latency_periods", nonnegative=True, default=0.0)
        if latency != int(latency):
            ch.fail("latency_periods", f"expected a whole number of control periods, got {latency}")
        out.update(latency=int(latency),
                   cutoff_hz=ch.number("cutoff_hz", nonnegative=True, default=0.0),
                   dropout=ch.number("dropout_probability", nonnegative=True, default=0.0))
        if out["dropout"] >= 1.0:
            ch.fail("dropout_probability", f"must be < 1 (every sample lost), got {out['dropout']}")
        ch.done()
        if exact and name != "wrench":
            modelled = [k for k in ch.table if k in ch.used]
            if modelled:
                ch.fail(modelled[0], "set [sensors].exact_state = false to model the pose and "
                                     "velocity sensors (with exact_state they pass the plant's values)")
        channels[name] = out
    return dict(path=path, seed=int(seed), exact_state=exact, channels=channels)


DEFAULT_SAFETY = CONFIG_DIR / "safety.toml"
DEFAULT_MAX_PRESSURE_KPA = 112.0  # as jaxbrace._safety


def load_safety_dict(path=None):
    """Read and validate a safety config; returns dict(path, enabled, max_pressure_kpa,
    max_wrench_jump_n, stale_periods, max_tracking_error (m), release_time_s, hold_kp, hold_kd)."""
    path, data = _read_toml(DEFAULT_SAFETY if path is None else path)
    _check_sections(path, data, ["limits", "monitor"])
    data = {"limits": {}, "monitor": {}, **data}
    lim = _Reader(path, data, "limits")
    p_max = lim.number("max_pressure_kpa", positive=True, default=DEFAULT_MAX_PRESSURE_KPA, maximum=1e4)
    lim.done()
    lim.plausible("max_pressure_kpa", p_max, 5.0, 500.0, "kPa", "an in-brace pad pressure limit")
    mon = _Reader(path, data, "monitor")
    mon.used.add("enabled")
    enabled = mon.table.get("enabled", False)
    if not isinstance(enabled, bool):
        mon.fail("enabled", f"expected true or false, got {enabled!r}")
    out = dict(path=path, enabled=enabled, max_pressure_kpa=p_max,
               max_wrench_jump_n=mon.number("max_wrench_jump_n", positive=True, default=20.0),
               stale_periods=mon.number("stale_periods", positive=True, default=25.0),
               max_tracking_error=mon.number("max_tracking_error_mm", positive=True, default=10.0,
                                             maximum=MAX_MOVE_MM) * MM,
               release_time_s=mon.number("release_time_s", positive=True, default=1.0, maximum=60.0),
               hold_kp=mon.number("hold_kp", positive=True, default=400.0),
               hold_kd=mon.number("hold_kd", positive=True, default=40.0))
    if out["stale_periods"] != int(out["stale_periods"]) or out["stale_periods"] < 2:
        mon.fail("stale_periods", f"expected a whole number of periods >= 2, got {out['stale_periods']}")
    mon.done()
    return out
