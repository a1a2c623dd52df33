import os

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)
# Strict dtype promotion (as diffrax tests): mixing e.g. int64 and float64 arrays is an error,
# so an accidental integer or float32 leak into the physics is caught.
jax.config.update("jax_numpy_dtype_promotion", "strict")

import jaxbrace as jb  # noqa: E402

# The suite compiles far more than it runs: XLA's older CPU loop emitter (jb.use_fast_compile;
# subprocesses inherit it through XLA_FLAGS), set before the backend starts (next call).
jb.use_fast_compile(True)
# Two XLA CPU devices, as the command-line jobs use (one per core on CI), so that the
# tests run the sharded batch path; unsharded computations stay on device 0.
jb.use_cpu_devices(2)
# Tests compile afresh and write nothing under ~/.cache (subprocesses inherit this);
# tests/test_compile_cache.py turns the cache on for its own runs.
os.environ.setdefault(jb._devices.COMPILE_CACHE_ENV, "off")


@pytest.fixture(scope="session")
def brace():
    return jb.load_config()


@pytest.fixture(scope="session")
def torso():
    return jb.load_torso()


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)


def random_pose(rng, scale_mm=15.0, scale_rad=0.08):
    """(18,) admissible pose: translations of ~scale_mm, rotations of ~scale_rad per ring."""
    per_ring = np.concatenate([np.full(3, scale_mm * 1e-3), np.full(3, scale_rad)])
    return rng.uniform(-1, 1, size=18) * np.tile(per_ring, 3)
