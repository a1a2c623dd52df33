"""Building the model pytrees from validated configs."""

from functools import partial

import jax.numpy as jnp
import numpy as np

from ._config import (
    MAX_PLATFORM_CONDITION,
    ConfigError,
    load_brace_arrays,
    load_controller_dict,
    load_scenario_dict,
    load_torso_arrays,
)
from ._control import ControllerParams
from ._rls import RLSParams
from ._simulate import Scenario, SimParams
from ._kinematics import platform_condition_numbers
from ._types import Brace, Torso


def load_config(path=None) -> Brace:
    """The brace model from a TOML config; `None` is the paper's brace, `configs/brace.toml`.

    Raises ConfigError (a ValueError) naming the file and field for malformed input,
    including a platform whose home-pose Jacobian is ill-conditioned.
    """
    arrays = load_brace_arrays(path)
    path = arrays.pop("path")
    brace = Brace(**{k: jnp.asarray(v, dtype=jnp.float64) for k, v in arrays.items()})
    conds = np.asarray(platform_condition_numbers(brace, jnp.zeros(18)))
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


def _filter_alpha(cutoff_hz, dt):
    """First-order low-pass coefficient for a cutoff (Hz) at sample time dt; 0 Hz = off (1.0)."""
    if cutoff_hz <= 0:
        return 1.0
    tau = 1.0 / (2 * np.pi * cutoff_hz)
    return dt / (dt + tau)


def load_controller(path=None, dt=1e-3):
    """Controller parameters from a TOML config; `None` is `configs/controller.toml`.

    Returns (ControllerParams, gain_sets dict name -> (3,) array, options dict with
    `acceleration_source` and `seed`). dt (s) sets the measurement filter coefficient.
    """
    cfg = load_controller_dict(path)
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
        force_noise_std=f64(p["noise_std"]),
        force_filter_alpha=f64(_filter_alpha(p["filter_cutoff_hz"], dt)),
    )
    options = dict(acceleration_source=cfg["acceleration_source"], seed=cfg["seed"])
    return params, {k: f64(v) for k, v in cfg["gain_sets"].items()}, options


def load_scenario(path=None, controller="npic", controller_path=None, record_full=False):
    """A static Scenario from `configs/scenario.toml` (and the controller config's options)."""
    _, _, sc = load_scenario_dict(path)
    options = load_controller_dict(controller_path)
    return Scenario(
        controller=controller,
        n_steps=sc["n_steps"],
        dt=sc["dt"],
        integrator=sc["integrator"],
        displacement=tuple(float(x) for x in sc["displacement"]),
        move_duration=sc["move_duration"],
        acceleration_source=options["acceleration_source"],
        seed=options["seed"],
        record_full=record_full,
    )


def load_params(brace_path=None, torso_path=None, controller_path=None, dt=1e-3):
    """SimParams (brace, torso, controller) from the three configs; None = the defaults."""
    controller, _, _ = load_controller(controller_path, dt)
    return SimParams(load_config(brace_path), load_torso(torso_path), controller)
