"""Building the model pytrees from validated configs."""

import jax.numpy as jnp
import numpy as np

from ._config import MAX_PLATFORM_CONDITION, ConfigError, load_brace_arrays, load_torso_arrays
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
