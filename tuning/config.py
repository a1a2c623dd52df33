"""Loading and validating `tuning/config.toml` and building the scenario the tuning jobs share.

Every section and key is checked when read (type, range, cross-field rules; unknown keys
rejected with a "did you mean"); an error is one `ConfigError` line naming file, field
and rule. Nothing is defaulted silently: optional keys have their default here.
"""

import copy
import difflib
import math
import tomllib
from pathlib import Path

import jaxbrace as jb

CONFIG_PATH = Path(__file__).with_name("config.toml")
_LOSS_TERMS = ("position_mpe", "position_rms", "mass_mpe", "damping_mpe", "stiffness_mpe",
               "pressure", "actuator_force", "stroke", "divergence")


def _number(lo=None, hi=None, *, lo_open=False, integer=False, default=None):
    """A rule for one number: bounds (inclusive unless lo_open), whole number, default."""
    def check(value):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return f"expected a number, got {value!r}"
        if not math.isfinite(value):
            return "must be finite"
        if integer and value != int(value):
            return f"expected a whole number, got {value}"
        if lo is not None and (value <= lo if lo_open else value < lo):
            return f"must be {'>' if lo_open else '>='} {lo}, got {value}"
        if hi is not None and value > hi:
            return f"must be <= {hi}, got {value}"
        return None
    check.default = default
    return check


def _choice(*options, default=None):
    def check(value):
        return None if value in options else f"expected one of {options}, got {value!r}"
    check.default = default
    return check


def _pair(default=None):
    def check(value):
        if (not isinstance(value, list) or len(value) != 2
                or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value)):
            return f"expected [lower, upper], got {value!r}"
        if not all(math.isfinite(v) for v in value) or not value[0] < value[1]:
            return f"expected finite lower < upper, got {value!r}"
        return None
    check.default = default
    return check


def _numbers(lo=None, hi=None, default=None):
    def check(value):
        if not isinstance(value, list) or not value:
            return f"expected a non-empty list of numbers, got {value!r}"
        for v in value:
            problem = _number(lo, hi)(v)
            if problem:
                return f"entry {v!r}: {problem}"
        return None
    check.default = default
    return check


REQUIRED = object()
SCHEMA = {
    "scenario": {"integrator": _choice("rk4", "semi_implicit_euler", default=REQUIRED),
                 "n_steps": _number(1, 10**6, integer=True, default=REQUIRED)},
    "loss": {k: _number(0.0, default=0.0) for k in _LOSS_TERMS},
    "limits": {"pressure_kpa": _number(0.0, 1e4, lo_open=True, default=REQUIRED)},
    "tuner": {"optimizer": _choice("adam", "sgd", "adabelief", default="adam"),
              "learning_rate": _number(0.0, 10.0, lo_open=True, default=REQUIRED),
              "clip_norm": _number(0.0, lo_open=True, default=1.0),
              "max_iters": _number(1, 10**5, integer=True, default=REQUIRED),
              "patience": _number(1, 10**5, integer=True, default=8),
              "rel_tol": _number(0.0, 1.0, default=1e-4),
              "backoff": _number(0.0, 1.0, lo_open=True, default=0.5),
              "grad_mode": _choice("rev", "fwd", default="rev")},
    "ranges": None,  # leaf name -> [lower, upper]; checked against the tuned leaves in params.make_spec
    "patients": {"stiffness_mean": _number(0.0, 1e6, lo_open=True, default=REQUIRED),
                 "stiffness_std": _number(0.0, 1e6, default=REQUIRED),
                 "damping_cv": _number(0.0, 10.0, default=REQUIRED),
                 "mass_cv": _number(0.0, 10.0, default=REQUIRED),
                 "seed": _number(0, 2**32 - 1, integer=True, default=0),
                 "heldout_seed": _number(0, 2**32 - 1, integer=True, default=1)},
    "monte_carlo": {"n_patients": _number(1, 10**7, integer=True, default=1000),
                    "device_batch": _number(1, 10**5, integer=True, default=100),
                    "chunk": _number(1, 10**6, integer=True, default=200)},
    "evaluate": {"chunk": _number(1, 10**5, integer=True, default=50)},
    "cma": {"sigma0": _number(0.0, 1.0, lo_open=True, default=0.15),
            "popsize": _number(2, 10**4, integer=True, default=10),
            "seed": _number(0, 2**32 - 1, integer=True, default=1),
            "max_rollouts": _number(1, 10**7, integer=True, default=200)},
    "robust": {"n_train": _number(1, 10**5, integer=True, default=16),
               "n_heldout": _number(1, 10**6, integer=True, default=200),
               "max_iters": _number(1, 10**5, integer=True, default=12),
               "learning_rate": _number(0.0, 10.0, lo_open=True, default=0.01),
               "cvar_alpha": _number(0.0, 1.0, default=0.9)},
    "pareto": {"weights": _numbers(0.0, 1.0, default=[0.02, 0.1, 0.5, 0.9, 0.98]),
               "max_iters": _number(1, 10**5, integer=True, default=12)},
    "sweep": {"n": _number(2, 1000, integer=True, default=20)},
    "landscape": {"tied_n": _number(2, 1001, integer=True, default=41),
                  "pairs_n": _number(2, 101, integer=True, default=13),
                  "kd_n": _number(2, 1001, integer=True, default=16)},
}
_RANGE_LEAVES = ("k1", "k2", "k3", "desired_stiffness", "desired_damping", "desired_mass",
                 "idc_kp", "idc_kd", "rls.forgetting")


def _fail(path, field, rule):
    raise jb.ConfigError(f"{path}: {field}: {rule}")


def _unknown(path, where, key, known):
    close = difflib.get_close_matches(key, known, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    _fail(path, f"{where}{key}", f"unknown key (known: {', '.join(known)}){hint}")


def validate(cfg: dict, path="tuning config") -> dict:
    """A checked copy of cfg with every optional key filled in; ConfigError on any problem."""
    out = {}
    for section in cfg:
        if section not in SCHEMA:
            close = difflib.get_close_matches(section, SCHEMA, n=1)
            hint = f"; did you mean [{close[0]}]?" if close else ""
            _fail(path, f"[{section}]", f"unknown section (known: {', '.join(SCHEMA)}){hint}")
    for section, rules in SCHEMA.items():
        table = cfg.get(section, {})
        if not isinstance(table, dict):
            _fail(path, f"[{section}]", "expected a table")
        if rules is None:  # [ranges]
            for key, value in table.items():
                if key not in _RANGE_LEAVES:
                    _unknown(path, "[ranges].", key, _RANGE_LEAVES)
                problem = _pair()(value)
                if problem:
                    _fail(path, f"[ranges].{key}", problem)
            out[section] = dict(table)
            continue
        for key in table:
            if key not in rules:
                _unknown(path, f"[{section}].", key, tuple(rules))
        section_out = {}
        for key, check in rules.items():
            if key not in table:
                if check.default is REQUIRED:
                    _fail(path, f"[{section}].{key}", "missing")
                section_out[key] = copy.deepcopy(check.default)
                continue
            problem = check(table[key])
            if problem:
                _fail(path, f"[{section}].{key}", problem)
            section_out[key] = table[key]
        out[section] = section_out
    if all(out["loss"][k] == 0 for k in _LOSS_TERMS if k != "divergence"):
        _fail(path, "[loss]", "every weight is 0: nothing to tune")
    return out


def load(path=None) -> dict:
    """The validated tuning config (`None` = tuning/config.toml; `--config DIR` gives DIR/tuning.toml)."""
    path = Path(path or CONFIG_PATH)
    try:
        with open(path, "rb") as f:
            cfg = tomllib.load(f)
    except FileNotFoundError:
        raise jb.ConfigError(f"{path}: file not found") from None
    except tomllib.TOMLDecodeError as err:
        raise jb.ConfigError(f"{path}: not valid TOML: {err}") from None
    return validate(cfg, path)


def scenario(cfg: dict, controller: str = "npic", n_steps: int | None = None,
             base: jb.Scenario | None = None) -> jb.Scenario:
    """The scenario of `base` (default: configs/scenario.toml) with the tuning integrator and
    horizon."""
    sc = (base or jb.load_scenario())._replace(controller=controller)
    return sc._replace(integrator=cfg["scenario"]["integrator"],
                       n_steps=int(n_steps or cfg["scenario"]["n_steps"]))


def with_overrides(cfg: dict, **sections) -> dict:
    """A deep copy of cfg with some keys of some sections replaced."""
    out = copy.deepcopy(cfg)
    for sec, kv in sections.items():
        out.setdefault(sec, {}).update(kv)
    return out
