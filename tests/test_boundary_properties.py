"""Property-based tests of the input boundary (hypothesis): a mutated config file or a
mutated command line either loads / parses, or is refused with a ConfigError / usage
error naming the problem; never another exception, never a NaN or infinite number in
what loaded."""

import tomllib

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jaxbrace as jb
from jaxbrace._config import (DEFAULT_BRACE, DEFAULT_CONTROLLER, DEFAULT_SAFETY, DEFAULT_SCENARIO, DEFAULT_SENSORS,
                              DEFAULT_TORSO)
from jaxbrace.experiments.cli import build_parser
from jaxbrace.experiments.reliability import dump_toml  # the probes' TOML writer: one copy
from tuning import config as tuning_config

LOADERS = {
    "brace": (jb.load_config, DEFAULT_BRACE),
    "torso": (jb.load_torso, DEFAULT_TORSO),
    "scenario": (jb.load_scenario_dict, DEFAULT_SCENARIO),
    "controller": (jb.load_controller, DEFAULT_CONTROLLER),
    "sensors": (jb.load_sensors, DEFAULT_SENSORS),
    "safety": (jb.load_safety, DEFAULT_SAFETY),
    "tuning": (tuning_config.load, tuning_config.CONFIG_PATH),
}
SETTINGS = settings(max_examples=25, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])




scalars = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**12, 10**12), st.booleans(),
    st.sampled_from(["", "mm", "m", "rk4", "model", "adam", "true", "1e3"]),
    st.sampled_from([0, 0.0, -1.0, 1e-12, 1e12, 2.5, -0.0]))
values = st.one_of(scalars, st.lists(scalars, max_size=7),
                   st.lists(st.lists(st.floats(-1e4, 1e4), min_size=6, max_size=6), min_size=3, max_size=3),
                   st.dictionaries(st.sampled_from(["x", "y"]), scalars, max_size=2))


@st.composite
def mutated(draw, name):
    """A config dict with one or two random edits: a value replaced, a key dropped or added."""
    data = tomllib.loads(LOADERS[name][1].read_text())
    for _ in range(draw(st.integers(1, 2))):
        section = draw(st.sampled_from(sorted(data)))
        table = data[section]
        kind = draw(st.sampled_from(["replace", "replace", "drop", "add", "section"]))
        if kind == "section":
            data[draw(st.sampled_from(["extra", section + "s"]))] = {"k": draw(scalars)}
        elif kind == "add" or not table:
            table[draw(st.sampled_from(["colour", "mass", "k1 ", "seed2"]))] = draw(values)
        elif kind == "drop":
            del table[draw(st.sampled_from(sorted(table)))]
        else:
            table[draw(st.sampled_from(sorted(table)))] = draw(values)
    return data


def _all_finite(obj) -> bool:
    leaves = jax.tree.leaves(obj)
    return all(np.all(np.isfinite(np.asarray(x, dtype=float))) for x in leaves
               if isinstance(x, (np.ndarray, jax.Array, float, int)) and not isinstance(x, bool))


@pytest.mark.parametrize("name", list(LOADERS))
def test_a_mutated_config_loads_or_is_refused_by_field(name, tmp_path):
    loader, _ = LOADERS[name]
    path = tmp_path / f"{name}.toml"

    @SETTINGS
    @given(mutated(name))
    def check(data):
        path.write_text(dump_toml(data))
        try:
            out = loader(path)
        except jb.ConfigError as err:
            assert str(err).startswith(f"{path}: "), err
            return
        loaded = out.params if name in ("controller", "sensors") else out
        assert _all_finite(loaded), "loaded a non-finite value"

    check()


OPTIONS = st.sampled_from(["--out", "--config", "--devices", "--seed", "--patients", "--quick",
                           "--resume", "--nope", "-x"])
WORDS = st.sampled_from(["0", "-5", "2.5", "1", "1000", "nan", "", "results", "/", "README.md",
                         "tune", "mc", "all", "bogus"])


@SETTINGS
@given(st.sampled_from(["reproduce", "hold", "twin", "closed-loop", "tune", "bench", "nope"]),
       st.lists(st.one_of(OPTIONS, WORDS), max_size=5))
def test_a_mutated_command_line_parses_or_is_a_usage_error(command, words):
    parser = build_parser()
    try:
        args = parser.parse_args([command, *words])
    except SystemExit as exit_:
        assert exit_.code == 2  # argparse's usage error: one line naming the argument
        return
    for key in ("devices", "patients"):
        value = getattr(args, key, None)
        assert value is None or value >= 1
    assert getattr(args, "seed", None) is None or args.seed >= 0
