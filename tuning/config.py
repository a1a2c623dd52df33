"""Loading `tuning/config.toml` and building the scenario the tuning jobs share."""

import copy
import tomllib
from pathlib import Path

import jaxbrace as jb

CONFIG_PATH = Path(__file__).with_name("config.toml")


def load(path=None) -> dict:
    """The tuning config as a dict (`None` = tuning/config.toml; `--config DIR` gives DIR/tuning.toml)."""
    with open(path or CONFIG_PATH, "rb") as f:
        cfg = tomllib.load(f)
    for section in ("scenario", "loss", "limits", "tuner", "ranges", "patients"):
        if section not in cfg:
            raise ValueError(f"{path or CONFIG_PATH}: missing section [{section}]")
    return cfg


def scenario(cfg: dict, controller: str = "npic", n_steps: int | None = None) -> jb.Scenario:
    """The paper's move from configs/scenario.toml with the tuning integrator and horizon."""
    sc = jb.load_scenario(controller=controller)
    return sc._replace(integrator=cfg["scenario"]["integrator"],
                       n_steps=int(n_steps or cfg["scenario"]["n_steps"]))


def with_overrides(cfg: dict, **sections) -> dict:
    """A deep copy of cfg with some keys of some sections replaced."""
    out = copy.deepcopy(cfg)
    for sec, kv in sections.items():
        out.setdefault(sec, {}).update(kv)
    return out
