"""Building the model pytrees from validated configs."""

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._config import (
    MAX_PLATFORM_CONDITION,
    ConfigError,
    config_paths,
    load_brace_arrays,
    load_controller_dict,
    load_safety_dict,
    load_scenario_dict,
    load_sensors_dict,
    load_torso_arrays,
)
from ._control import ControllerParams
from ._rls import RLSParams
from ._safety import DEFAULT_MAX_PRESSURE_KPA, SafetyParams, default_safety
from ._sensors import ChannelParams, SensorLayout, SensorParams, lowpass_alpha
from ._simulate import Scenario, SimParams
from ._trajectory import Reference, make_reference
from ._kinematics import platform_condition_numbers
from ._types import Brace, Torso


# jitted: evaluated eagerly, each of the Jacobian's operations would be compiled and
# dispatched on its own (5.4 s on the first `load_config` of a process, against ~1 s).
_home_condition_numbers = jax.jit(lambda brace: platform_condition_numbers(brace, jnp.zeros(18)))


def load_config(path=None) -> Brace:
    """The brace model from a TOML config; `None` is the paper's brace, `configs/brace.toml`.

    Raises ConfigError (a ValueError) naming the file and field for malformed input,
    including a platform whose home-pose Jacobian is ill-conditioned.
    """
    arrays = load_brace_arrays(path)
    path = arrays.pop("path")
    brace = Brace(**{k: jnp.asarray(v, dtype=jnp.float64) for k, v in arrays.items()})
    conds = np.asarray(_home_condition_numbers(brace))
    for k, c in enumerate(conds):
        if not c < MAX_PLATFORM_CONDITION:
            raise ConfigError(
                f"{path}: [geometry].a{k + 1}/b{k + 1}: SGP {k + 1} Jacobian at the home pose has "
                f"condition number {c:.3g} (expected < {MAX_PLATFORM_CONDITION:g}): "
                "singular or near-singular platform geometry"
            )
    return brace


def load_torso(path=None) -> Torso:
    """The torso impedance model; `None` is `configs/torso.toml`."""
    arrays = load_torso_arrays(path)
    return Torso(**{k: jnp.asarray(v, dtype=jnp.float64) for k, v in arrays.items()})


class Sensors(NamedTuple):
    """What `configs/sensors.toml` holds, read once."""

    params: SensorParams  # array leaves (SimParams.sensors)
    layout: SensorLayout  # static (Scenario.sensors)
    seed: int  # SimParams.seed


def load_sensors(path=None, dt=1e-3) -> Sensors:
    """Sensor models from TOML (`None` is `configs/sensors.toml`); dt (s) sets the low-pass
    coefficients from the cutoffs."""
    cfg = load_sensors_dict(path)
    f64 = partial(jnp.asarray, dtype=jnp.float64)
    chans = {}
    for name, c in cfg["channels"].items():
        chans[name] = ChannelParams(
            noise_std=f64(c["noise_std"]), bias=f64(c["bias"]), quantum=f64(c["quantum"]),
            saturation=f64(np.where(c["saturation"] > 0, c["saturation"], np.inf)),
            dropout=f64(c["dropout"]), filter_alpha=f64(lowpass_alpha(c["cutoff_hz"], dt)))
    layout = SensorLayout(latency=tuple(cfg["channels"][n]["latency"] for n in ("pose", "velocity", "wrench")),
                          exact_state=cfg["exact_state"])
    return Sensors(SensorParams(**chans), layout, cfg["seed"])


class ControllerOptions(NamedTuple):
    """The controller config's options that are not gains."""

    acceleration_source: str  # e'' in the regressor, "model" or "difference" (static: Scenario)


class ControllerConfig(NamedTuple):
    """Everything `configs/controller.toml` holds, read once."""

    params: ControllerParams  # gains, desired impedance, RLS, measurement (array leaves)
    gain_sets: dict  # name -> (3,) K1 = K2 = K3 per ring (the paper's sets)
    options: ControllerOptions


class Setup(NamedTuple):
    """The four configs of a run, each read once (`load_setup`)."""

    params: SimParams  # data: brace, torso, controller, reference, seed, sensors
    scenario: Scenario  # structure (static)
    controller: ControllerConfig  # the gain sets and options beside params.controller


def _controller_config(cfg) -> ControllerConfig:
    p = cfg["params"]
    f64 = partial(jnp.asarray, dtype=jnp.float64)
    params = ControllerParams(
        desired_mass=f64(p["desired_mass"]),
        desired_damping=f64(p["desired_damping"]),
        desired_stiffness=f64(p["desired_stiffness"]),
        k1=f64(p["k1"]), k2=f64(p["k2"]), k3=f64(p["k3"]),
        idc_kp=f64(p["idc_kp"]), idc_kd=f64(p["idc_kd"]),
        force_reference=f64(p["force_reference"]),
        rls=RLSParams(
            forgetting=f64(p["rls_forgetting"]),
            theta0=f64(p["rls_theta0"]),
            covariance0=f64(p["rls_covariance0"]),
            covariance_max_trace=f64(p["rls_covariance_max_trace"]),
        ),
    )
    options = ControllerOptions(acceleration_source=cfg["acceleration_source"])
    return ControllerConfig(params, {k: f64(v) for k, v in cfg["gain_sets"].items()}, options)


def load_controller(path=None) -> ControllerConfig:
    """Controller config from TOML (`None` is `configs/controller.toml`), the file read once.

    Returns ControllerConfig(params, gain_sets, options).
    """
    return _controller_config(load_controller_dict(path))


def _reference(sc) -> Reference:
    return make_reference(sc["displacement"], sc["move_duration"])


def _scenario(sc, controller, options: ControllerOptions, layout: SensorLayout, record_full) -> Scenario:
    return Scenario(controller=controller, n_steps=sc["n_steps"], dt=sc["dt"],
                    integrator=sc["integrator"], acceleration_source=options.acceleration_source,
                    record_full=record_full, sensors=layout)


def load_scenario(path=None, controller="npic", controller_config: ControllerConfig | None = None,
                  sensors: Sensors | None = None, record_full=False) -> Scenario:
    """The static Scenario from `configs/scenario.toml`; the e'' source from controller_config
    and the sensor layout from sensors (`None`: the packaged configs). The move is data:
    `load_params(...).reference`."""
    _, _, sc = load_scenario_dict(path)
    cc = load_controller(None) if controller_config is None else controller_config
    sensors = load_sensors(None, sc["dt"]) if sensors is None else sensors
    return _scenario(sc, controller, cc.options, sensors.layout, record_full)


def _sim_params(brace, torso, cc: ControllerConfig, sensors: Sensors, sc) -> SimParams:
    return SimParams(brace, torso, cc.params, _reference(sc), jnp.asarray(sensors.seed, dtype=jnp.uint32),
                     sensors.params)


def load_params(brace_path=None, torso_path=None, controller_path=None, scenario_path=None,
                sensors_path=None) -> SimParams:
    """SimParams (brace, torso, controller, reference, seed, sensors) from the five configs,
    each read once; None = the packaged default. The scenario's dt sets the low-pass
    coefficients. The controller's model is left None (perfect brace model)."""
    _, _, sc = load_scenario_dict(scenario_path)
    cc = load_controller(controller_path)
    return _sim_params(load_config(brace_path), load_torso(torso_path), cc,
                       load_sensors(sensors_path, sc["dt"]), sc)


def load_safety(path=None, brace: Brace | None = None, reference: Reference | None = None) -> SafetyParams | None:
    """The safety monitor of `configs/safety.toml` (`None`: the packaged file) for a brace (its
    force and stroke limits; None = the packaged brace) releasing to the start of `reference`.

    None when the monitor is off and the pressure limit is the default 112 kPa (then the
    loop runs without the monitor's code path; runs are flagged at 112 kPa). With the monitor
    off and another limit, SafetyParams with monitor = 0: flags only, no force changed."""
    cfg = load_safety_dict(path)
    if not cfg["enabled"] and cfg["max_pressure_kpa"] == DEFAULT_MAX_PRESSURE_KPA:
        return None
    brace = load_config(None) if brace is None else brace
    return default_safety(brace, reference, max_pressure_kpa=cfg["max_pressure_kpa"],
                          max_wrench_jump=cfg["max_wrench_jump_n"], stale_periods=cfg["stale_periods"],
                          max_tracking_error=cfg["max_tracking_error"], release_time=cfg["release_time_s"],
                          hold_kp=cfg["hold_kp"], hold_kd=cfg["hold_kd"], monitor=cfg["enabled"])


def load_setup(config_dir=None, controller="npic", record_full=False) -> Setup:
    """Setup(params, scenario, controller config) from a `--config` folder (`jb.config_paths`;
    None = the packaged configs), each of brace, torso, controller, scenario, sensors, safety
    read once (`load_safety`: None = no monitor)."""
    paths = config_paths(config_dir)
    _, _, sc = load_scenario_dict(paths["scenario"])
    cc = load_controller(paths["controller"])
    sensors = load_sensors(paths["sensors"], sc["dt"])
    params = _sim_params(load_config(paths["brace"]), load_torso(paths["torso"]), cc, sensors, sc)
    params = params._replace(safety=load_safety(paths["safety"], params.brace, params.reference))
    return Setup(params, _scenario(sc, controller, cc.options, sensors.layout, record_full), cc)
