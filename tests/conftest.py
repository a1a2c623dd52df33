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
# subprocesses inherit it through XLA_FLAGS), set before the backend starts (pytest_configure).
jb.use_fast_compile(True)
# The default suite's XLA flags (read when the backend starts): LLVM optimisation level 0, and
# XLA CPU's FAST_COMPILE preset (the rollout's own, `jb.rollout_compiler_options`, here for every
# program: it fuses less, which XLA compiles in less time).
FAST_SUITE_FLAGS = {"xla_backend_optimization_level": "0",
                    "xla_cpu_opt_preset": "CPU_OPT_PRESET_FAST_COMPILE"}


def pytest_configure(config):
    # The default suite (-m 'not slow') runs short rollouts and compiles hundreds of
    # programs: unoptimised machine code (LLVM -O0) compiles in about 40 % less time and runs
    # ~10x slower: 2 min 41 s against 4 min 20 s for the suite (2026-12-18, 2 cores, loaded).
    # Its round-off differs from -O2's in the last bits (as the older emitter's does), which
    # every test's tolerance covers. The FAST_COMPILE preset takes another ~12 % off the
    # suite's XLA compile time (its backend compiles: 215 -> 188 s of the two workers' time,
    # 2026-12-21). The slow tests run long jobs and keep XLA's defaults. A flag that the
    # user's XLA_FLAGS sets is left as it is.
    flags = os.environ.get("XLA_FLAGS", "")
    if config.option.markexpr == "not slow":
        added = [f"--{name}={value}" for name, value in FAST_SUITE_FLAGS.items() if name not in flags]
        os.environ["XLA_FLAGS"] = " ".join([flags, *added]).strip()
    # Two XLA CPU devices, as the command-line jobs use (one per core on CI), so that the
    # tests run the sharded batch path; unsharded computations stay on device 0. This
    # starts the backend, so it comes after every flag.
    jb.use_cpu_devices(2)


# Tests jit what they evaluate more than trivially: called outside a jit, a JAX function runs
# operation by operation, each operation compiled on first use (~35 ms) and dispatched on its
# own, seconds per model function (2,779 such compiles in the default suite before 2026-12-21).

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


@pytest.fixture
def rollout_at_noise_block(monkeypatch):
    """(params, scenario, most) -> the Trajectory of `jb.simulate_trajectory` traced anew with
    sensor-noise blocks of at most `most` periods (`_simulate.NOISE_BLOCK_MAX`, read when
    tracing; a new function each call, as JAX caches traces per function)."""
    from jaxbrace import _simulate

    def rollout(params, scenario, most):
        monkeypatch.setattr(_simulate, "NOISE_BLOCK_MAX", most)
        return jax.jit(lambda p: _simulate.simulate_trajectory.__wrapped__(p, scenario))(params)
    return rollout
