"""The persistent compilation cache of the command line (`jb.use_compile_cache`,
`--compile-cache`): a second run loads what the first compiled and writes the same files."""

import os
import subprocess
import sys

import pytest

import jaxbrace as jb
from jaxbrace._devices import COMPILE_CACHE_ENV, default_compile_cache


def _hold(out, cache):
    env = {k: v for k, v in os.environ.items() if k != COMPILE_CACHE_ENV}
    subprocess.run([sys.executable, "-m", "jaxbrace", "hold", "--out", str(out), "--compile-cache", str(cache)],
                   check=True, env=env, capture_output=True, text=True)
    return {p.name: p.read_bytes() for p in (out / "hold").iterdir() if p.suffix in (".csv", ".md")}


@pytest.mark.slow  # two `jaxbrace hold` processes (~70 s on 2 cores)
def test_second_run_loads_the_cache_and_gives_the_same_files(tmp_path):
    cache = tmp_path / "cache"
    first = _hold(tmp_path / "a", cache)
    entries = sorted(os.listdir(cache))
    assert entries, "the first run wrote no compiled program"
    second = _hold(tmp_path / "b", cache)
    assert sorted(os.listdir(cache)) == entries  # nothing compiled again
    assert first == second


def test_cache_folder_defaults_and_off(monkeypatch, tmp_path):
    monkeypatch.setenv(COMPILE_CACHE_ENV, "off")
    assert default_compile_cache() is None
    assert jb.use_compile_cache("off") is None
    monkeypatch.delenv(COMPILE_CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_compile_cache() == str(tmp_path / "jaxbrace" / "xla")
    monkeypatch.setenv(COMPILE_CACHE_ENV, str(tmp_path / "elsewhere"))
    assert default_compile_cache() == str(tmp_path / "elsewhere")


_FAST_COMPILE_PROBE = """
import os, warnings
import jaxbrace as jb
before = jb.use_fast_compile()
import jax
jax.numpy.zeros(1).block_until_ready()  # the backend starts with the flags it has now
compiled = jax.jit(lambda x: x + 1).lower(1.0).compile()
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    late = jb.use_fast_compile(True)
print(before, late, len(caught), repr(os.environ.get("XLA_FLAGS", "")))
"""


def _fast_compile_probe(**env_changes):
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", jb._devices.FAST_COMPILE_ENV)}
    env.update(env_changes)
    out = subprocess.run([sys.executable, "-c", _FAST_COMPILE_PROBE], check=True, env=env,
                         capture_output=True, text=True).stdout.split()
    return out[0] == "True", out[1] == "True", int(out[2]), " ".join(out[3:]).strip("'")


@pytest.mark.slow  # three fresh processes, each starting JAX (~10 s on 2 cores)
def test_fast_compile_sets_the_flag_once_and_respects_the_user_s_choice():
    flag = f"--{jb._devices.FAST_COMPILE_FLAG}=false"
    # default (the command line): XLA's default emitters, XLA_FLAGS untouched; asking for the
    # flag once the backend runs warns and changes nothing
    assert _fast_compile_probe() == (False, False, 1, "")
    # $JAXBRACE_FAST_COMPILE=on: set before the backend starts; a later call, once it runs,
    # reports it as in effect (the flag is there) without touching XLA_FLAGS again
    assert _fast_compile_probe(JAXBRACE_FAST_COMPILE="on") == (True, True, 0, flag)
    # the user's own setting of the flag wins either way
    own = f"--{jb._devices.FAST_COMPILE_FLAG}=true"
    assert _fast_compile_probe(XLA_FLAGS=own, JAXBRACE_FAST_COMPILE="on") == (False, False, 0, own)
