"""The tuning config is validated when read: one ConfigError naming file, field and rule."""

import copy

import pytest

import jaxbrace as jb
from tuning import config as C

VALID = C.load()


def _set(section, key, value):
    def mutate(cfg):
        cfg.setdefault(section, {})[key] = value
    return mutate


def _drop(section, key):
    def mutate(cfg):
        del cfg[section][key]
    return mutate


BAD = [
    ("misspelt loss term", _set("loss", "positon_mpe", 1.0), "did you mean 'position_mpe'"),
    ("zero pressure limit", _set("limits", "pressure_kpa", 0), "[limits].pressure_kpa"),
    ("negative stiffness std", _set("patients", "stiffness_std", -1.0), "stiffness_std"),
    ("negative damping cv", _set("patients", "damping_cv", -0.2), "damping_cv"),
    ("cvar alpha above 1", _set("robust", "cvar_alpha", 1.5), "cvar_alpha"),
    ("NaN divergence weight", _set("loss", "divergence", float("nan")), "finite"),
    ("fractional steps", _set("scenario", "n_steps", 2.5), "whole number"),
    ("zero iterations", _set("tuner", "max_iters", 0), "max_iters"),
    ("boolean as a number", _set("cma", "popsize", True), "expected a number"),
    ("reversed range", _set("ranges", "k1", [1.0, -1.0]), "[ranges].k1"),
    ("unknown range leaf", _set("ranges", "k4", [0.0, 1.0]), "[ranges].k4"),
    ("unknown section", _set("tunr", "max_iters", 3), "did you mean [tuner]"),
    ("missing required key", _drop("limits", "pressure_kpa"), "missing"),
    ("unknown optimizer", _set("tuner", "optimizer", "lbfgs"), "optimizer"),
    ("pareto weight outside [0, 1]", _set("pareto", "weights", [0.5, 2.0]), "weights"),
    ("zero device batch", _set("monte_carlo", "device_batch", 0), "[monte_carlo].device_batch"),
    ("fractional evaluate chunk", _set("evaluate", "chunk", 12.5), "[evaluate].chunk"),
]


@pytest.mark.parametrize("name, mutate, needle", BAD, ids=[b[0] for b in BAD])
def test_malformed_tuning_config_is_rejected_by_field(name, mutate, needle):
    cfg = copy.deepcopy(VALID)
    mutate(cfg)
    with pytest.raises(jb.ConfigError) as err:
        C.validate(cfg, "tuning.toml")
    assert str(err.value).startswith("tuning.toml: ") and needle in str(err.value)


def test_all_zero_loss_weights_are_rejected():
    cfg = copy.deepcopy(VALID)
    cfg["loss"] = {k: 0.0 for k in cfg["loss"]}
    with pytest.raises(jb.ConfigError, match="nothing to tune"):
        C.validate(cfg, "tuning.toml")


def test_the_packaged_config_is_valid_and_complete():
    assert C.validate(copy.deepcopy(VALID), "x") == VALID
    assert VALID["sweep"]["n"] == 20 and VALID["tuner"]["optimizer"] == "adam"


def test_monte_carlo_and_the_other_jobs_batch_by_their_own_sections():
    """The Monte Carlo calls device_batch patients per device (wide: hundreds of patients);
    every other job's evaluator calls [evaluate] chunk rows (small grids and single points)."""
    import jax

    from tuning import monte_carlo
    from tuning import objective as O

    cfg = C.with_overrides(VALID, monte_carlo=dict(device_batch=7), evaluate=dict(chunk=5))
    n_dev = len(jax.devices())
    assert monte_carlo.call_size(cfg) == 7 * n_dev
    assert O.BatchEvaluator(jb.load_scenario(), cfg).chunk == -(-5 // n_dev) * n_dev
    assert VALID["monte_carlo"]["chunk"] % VALID["monte_carlo"]["device_batch"] == 0


def test_unreadable_toml_names_the_file(tmp_path):
    path = tmp_path / "tuning.toml"
    path.write_text("[loss\nposition_mpe = 1")
    with pytest.raises(jb.ConfigError, match="not valid TOML"):
        C.load(path)
