"""Running a batch of rollouts on every CPU core.

XLA runs one jit-compiled rollout on one thread: its operations are small (18 x 18
matrices per patient), so the intra-op thread pool has nothing to split. Splitting the
host into several XLA CPU devices, one per core, and the patient batch across them
(`batch_sharding`) runs the shards in parallel. Measured on 2 cores (NPIC, 250 patients,
500 steps): 17 300 patient-steps/s on one device, 55 000 on two
(results/tuning/benchmark.json has the current numbers).

`use_cpu_devices` must run before JAX starts its backend (before the first array is
created); the command-line entry points call it first thing.

Several processes (one per host, or several on one host) join one JAX job with
`init_distributed` (jax.distributed: a coordinator, gloo collectives on CPU); then
`jax.devices()` are the devices of every process, `batch_sharding` splits a batch over
all of them, `shard_batch` builds the global array from data every process holds, and
`gather` brings a sharded result back to every process as numpy.
"""

import os
import warnings

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec


def use_cpu_devices(n: int | None = None) -> int:
    """Ask for n XLA CPU devices (default: one per core); returns the number in use.

    Has no effect (with a warning) once the backend is running, e.g. in a session that
    has already computed something; then the devices already there are used.
    """
    n = int(n or os.cpu_count() or 1)
    if n < 1:
        raise ValueError(f"use_cpu_devices: n must be >= 1, got {n}")
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:
        if len(jax.devices("cpu")) != n:
            warnings.warn(f"use_cpu_devices({n}): the JAX backend is already running with "
                          f"{len(jax.devices('cpu'))} CPU device(s); call it before any JAX "
                          "computation to split the host", stacklevel=2)
    return len(jax.devices())


# XLA's CPU backend emits its loop fusions with the MLIR "fusion emitters" by default; its
# older elemental emitter compiles this project's programs in less time at nearly the same
# run time (2026-12-18, jaxlib 0.10.2, 2 cores, fresh processes alternately: lower + compile
# of the 2,000-step NPIC rollout 5.3-5.6 -> 3.7-4.2 s, of its checkpointed gradient
# 15.7-16.2 -> 11.7-13.4 s; the gradient runs 1.02-1.03x as long, the rollout and 100
# vmapped patients within the machine's noise; `jaxbrace bench` measures both, and its
# per-pair medians put the older emitter's run time at 1.06x (rollout) and 1.08x
# (gradient) on a loaded machine). Its
# round-off differs (positions by ~1e-15 m), which the ill-conditioned results amplify (the
# reproduction's high-K3 cells by up to 9 %, the open-loop hold by 1e-7), so the command
# line keeps XLA's default and the committed results stay bit for bit; the test suite,
# which compiles far more than it runs, uses the older emitter. The flag is XLA's, so it is
# set only with the jaxlib it was measured on (XLA aborts on an unknown flag in XLA_FLAGS).
FAST_COMPILE_FLAG = "xla_cpu_use_fusion_emitters"
FAST_COMPILE_ENV = "JAXBRACE_FAST_COMPILE"  # "on": the older emitter for the command line too
_FAST_COMPILE_JAXLIB = ((0, 10),)  # jaxlib (major, minor) versions that have the flag


def _jaxlib_version() -> tuple[int, int]:
    """jaxlib's (major, minor) version: XLA's flags and options are measured per version."""
    import jaxlib

    return tuple(int(v) for v in jaxlib.__version__.split(".")[:2])


def use_fast_compile(on: bool | None = None) -> bool:
    """Make XLA compile with its older CPU loop emitter (a quarter to a third less compile
    time here, 1.0-1.08x the run time, different round-off); returns whether it is in effect.

    on: None reads $JAXBRACE_FAST_COMPILE (unset or "off", "0", "none": off, as the
    command line runs; any other value, e.g. "on": on). Like `use_cpu_devices`, it must run before JAX starts its backend,
    and it leaves an XLA_FLAGS that already sets the flag as it is. One program compiles
    with the default emitters anyway by
    `jax.jit(f).lower(x).compile(compiler_options={"xla_cpu_use_fusion_emitters": True})`.
    """
    if on is None:
        on = not _means_off(os.environ.get(FAST_COMPILE_ENV, "off"))
    flags = os.environ.get("XLA_FLAGS", "")
    if FAST_COMPILE_FLAG in flags:  # the user's choice
        return f"--{FAST_COMPILE_FLAG}=false" in flags
    if not on:
        return False
    import jaxlib
    from jax._src import xla_bridge

    if _jaxlib_version() not in _FAST_COMPILE_JAXLIB:
        warnings.warn(f"use_fast_compile: not measured with jaxlib {jaxlib.__version__}; "
                      "compiling with XLA's default emitters", stacklevel=2)
        return False
    if xla_bridge.backends_are_initialized():
        warnings.warn("use_fast_compile: the JAX backend is already running; call it before "
                      "any JAX computation", stacklevel=2)
        return False
    os.environ["XLA_FLAGS"] = f"{flags} --{FAST_COMPILE_FLAG}=false".strip()
    return True


# XLA CPU's optimisation presets (`xla_cpu_opt_preset`). For the one-rollout program its
# FAST_COMPILE preset fuses less: more, smaller kernels (the NPIC scan body 168.9 -> 218.9
# XLA operations per step, 2,000 steps) that no longer recompute a cheap producer inside
# every consumer (1,150 -> 708 multiplies in the fused computations), and the step runs in
# 0.71-0.82x the time (2026-12-21, jaxlib 0.10.2, 2 cores, the two programs alternating in
# one process; compile time the same or a little less). Its values are the default's bit
# for bit for the forward rollouts checked (one rollout, jax.vmap and vmap_minor batches:
# the same hashes), but not for a reverse-mode gradient through it (different round-off),
# and a batch of patients gains nothing (vmap_minor's program is the same 250 operations).
# So only the rollout's own program, `jb.simulate` called on arrays, compiles with it;
# inside another jit (a gradient, a batch) the outer program's options apply, as always in
# JAX (which takes compiler options from the outermost jit only).
# $JAXBRACE_ROLLOUT_PRESET chooses the program of `jb.simulate` called on arrays:
# "one_kernel" (the default) keeps the preset and compiles each step of the rollout's loop as
# one function (`jaxbrace/_one_kernel.py`: a single rollout ~1.5-1.8x faster, its compile the
# same, other round-off, ~1e-15 relative on the pose); "fast_compile" a kernel per operation
# with the preset (the program of results/ before 2026-12-21, its values bit for bit);
# "default" a kernel per operation with XLA's default pipeline. `jb.simulate` reads the
# preset's compiler options when jaxbrace is imported, and whether to compile one kernel at
# each call on arrays (`rollout_one_kernel`).
ROLLOUT_PRESET_ENV = "JAXBRACE_ROLLOUT_PRESET"
_ROLLOUT_PRESETS = {"fast_compile": "CPU_OPT_PRESET_FAST_COMPILE", "default": "CPU_OPT_PRESET_DEFAULT",
                    "one_kernel": "CPU_OPT_PRESET_FAST_COMPILE"}
_OPT_PRESET_JAXLIB = ((0, 10),)  # jaxlib (major, minor) versions measured with the option
# XLA CPU hands some reductions of a batched rollout (jax.vmap over torsos: the legs' sums
# over (B, 2, 6, 4, 3, 3) blocks) to YNNPACK as custom fusions, which the older IR emitter of
# a one-kernel call cannot emit: the compile fails with "UNIMPLEMENTED: Fusion kind not
# implemented on CPU" (2026-12-21, jaxlib 0.10.2). With none, such a batch compiles and
# agrees with the per-kernel program to 9e-14; the single rollout has none to lose (its
# records the same bit for bit).
_NO_YNN_FUSIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}


def _rollout_preset() -> str:
    """$JAXBRACE_ROLLOUT_PRESET, checked (default "one_kernel")."""
    name = os.environ.get(ROLLOUT_PRESET_ENV, "one_kernel").strip().lower()
    if name not in _ROLLOUT_PRESETS:
        raise ValueError(f"${ROLLOUT_PRESET_ENV}: must be one of {sorted(_ROLLOUT_PRESETS)}, got {name!r}")
    return name


def rollout_compiler_options(one_kernel: bool | None = None) -> dict:
    """XLA compiler options of the one-rollout program (`jax.jit(..., compiler_options=)`):
    the FAST_COMPILE preset (see the comment above), or $JAXBRACE_ROLLOUT_PRESET's; {} with
    a jaxlib it was not measured on.

    one_kernel: None, the program the variable chooses (`rollout_one_kernel`); True, a
    one-kernel rollout's options (the FAST_COMPILE preset whatever the variable says: with
    XLA's default pipeline the whole loop as one kernel ran 2x as long; and no YNNPACK
    fusions, which the one function cannot hold); False, a per-kernel rollout's (the
    variable's preset, FAST_COMPILE when it says "one_kernel"). To compile your own jit of a
    rollout as `jb.simulate` does: `jax.jit(lambda p: jb.simulate(p, scenario,
    one_kernel=jb.rollout_one_kernel()), compiler_options=jb.rollout_compiler_options())`;
    a `jax.vmap` of `jb.simulate(..., one_kernel=True)` fails to compile without them."""
    if one_kernel is None:
        one_kernel = rollout_one_kernel()
    preset = _rollout_preset()
    name = "one_kernel" if one_kernel else ("fast_compile" if preset == "one_kernel" else preset)
    if _jaxlib_version() not in _OPT_PRESET_JAXLIB or name == "default":
        return {}
    options = {"xla_cpu_opt_preset": _ROLLOUT_PRESETS[name]}
    if name == "one_kernel":  # no YNNPACK fusions: the one function cannot hold them
        options.update(_NO_YNN_FUSIONS)
    return options


def rollout_one_kernel() -> bool:
    """Whether `jb.simulate` on arrays compiles each step of its loop as one XLA CPU
    function: $JAXBRACE_ROLLOUT_PRESET is "one_kernel" (its default) and jaxlib is a version
    it was measured on (with another: the per-kernel program, and a warning if the variable
    asked for it)."""
    if _rollout_preset() != "one_kernel":
        return False
    if _jaxlib_version() not in _OPT_PRESET_JAXLIB:
        if ROLLOUT_PRESET_ENV in os.environ:
            import jaxlib

            warnings.warn(f"${ROLLOUT_PRESET_ENV}=one_kernel: not measured with jaxlib {jaxlib.__version__}; "
                          "the rollout compiles a kernel per operation", stacklevel=2)
        return False
    return True


COMPILE_CACHE_ENV = "JAXBRACE_COMPILE_CACHE"  # a folder, or "off"


def _means_off(text) -> bool:
    """Whether a setting means off ("off", "none", "0" or empty)."""
    return str(text).strip().lower() in ("", "off", "0", "none")


def default_compile_cache() -> str | None:
    """The folder `use_compile_cache` uses when given none: $JAXBRACE_COMPILE_CACHE ("off":
    none), else $XDG_CACHE_HOME/jaxbrace/xla (~/.cache/jaxbrace/xla)."""
    env = os.environ.get(COMPILE_CACHE_ENV)
    if env is not None:
        return None if _means_off(env) else env
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxbrace", "xla")


def use_compile_cache(path: str | None = None) -> str | None:
    """Keep compiled programs on disk (JAX's persistent compilation cache) so that a later
    process running the same computation loads it instead of compiling it again (a rollout
    takes seconds to compile, see results/bench). Returns the folder in use, or None.

    path: the folder (made if missing); None: `default_compile_cache()`; "off": no cache.
    The cache is keyed by the program, the JAX version, the devices and the XLA flags, so a
    stale entry is never used. Call it before the first compilation of the process.
    """
    path = default_compile_cache() if path is None else path
    if path is None or _means_off(path):
        return None
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as err:
        warnings.warn(f"use_compile_cache: cannot use {path} ({err}); compiling without a cache",
                      stacklevel=2)
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)  # only what is worth it
    return str(path)


def init_distributed(coordinator: str | None = None, num_processes: int | None = None,
                     process_id: int | None = None, cpu_devices: int | None = None) -> tuple[int, int]:
    """Join a multi-process JAX job; returns (process index, process count).

    coordinator "host:port" (process 0's address), num_processes, process_id: all three,
    or none. Unset arguments come from the environment: JAX_COORDINATOR_ADDRESS,
    JAX_NUM_PROCESSES, JAX_PROCESS_ID; with none of them, inside a SLURM step (`srun`,
    SLURM_NTASKS > 1) jax.distributed detects the job itself. Otherwise the process runs
    alone (1 process, nothing started). cpu_devices: XLA CPU devices of this process (as
    `use_cpu_devices`; default one per core). Must run before any JAX computation.
    """
    env = os.environ
    coordinator = coordinator or env.get("JAX_COORDINATOR_ADDRESS")
    num_processes = num_processes if num_processes is not None else env.get("JAX_NUM_PROCESSES")
    process_id = process_id if process_id is not None else env.get("JAX_PROCESS_ID")
    given = dict(coordinator=coordinator, num_processes=num_processes, process_id=process_id)
    jax.config.update("jax_num_cpu_devices", int(cpu_devices or os.cpu_count() or 1))
    if any(v is not None for v in given.values()):
        missing = [k for k, v in given.items() if v is None]
        if missing:
            raise ValueError(f"init_distributed: {', '.join(missing)} missing (give coordinator, "
                             "num_processes and process_id together)")
        num_processes, process_id = int(num_processes), int(process_id)
        if num_processes < 1 or not 0 <= process_id < num_processes:
            raise ValueError(f"init_distributed: process_id must be in [0, {num_processes}), got {process_id}")
        if num_processes > 1:
            jax.distributed.initialize(coordinator, num_processes, process_id)
    elif int(env.get("SLURM_NTASKS", "1")) > 1 and "SLURM_STEP_ID" in env:
        jax.distributed.initialize()  # SLURM: coordinator, count and id from the step
    return jax.process_index(), jax.process_count()


def batch_sharding(batch_size: int) -> NamedSharding | None:
    """Sharding that splits a leading batch axis over all devices, or None when there is
    one device or batch_size is not a multiple of the device count."""
    devices = jax.devices()
    if len(devices) == 1 or batch_size % len(devices):
        return None
    mesh = jax.make_mesh((len(devices),), ("batch",), axis_types=(jax.sharding.AxisType.Auto,))
    return NamedSharding(mesh, PartitionSpec("batch"))


def replicated() -> NamedSharding:
    """The sharding that keeps a whole copy on every device (of every process)."""
    mesh = jax.make_mesh((len(jax.devices()),), ("batch",), axis_types=(jax.sharding.AxisType.Auto,))
    return NamedSharding(mesh, PartitionSpec())


def shard_batch(tree):
    """Place a pytree whose leaves share a leading batch axis across the devices
    (unchanged on one device, or when the batch does not divide by the device count).

    With several processes the devices are those of every process: each process must
    hold the same tree (e.g. drawn from the same seed) and keeps only its own rows."""
    size = jax.tree.leaves(tree)[0].shape[0]
    sharding = batch_sharding(size)
    if sharding is None:
        return tree
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)
    return jax.tree.map(lambda a: jax.make_array_from_callback(
        np.shape(a), sharding, lambda index: np.asarray(a)[index]), tree)


def gather(tree):
    """A pytree of (possibly sharded over processes) arrays as numpy, on every process."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def broadcast_from_first(tree):
    """Process 0's value of a pytree of numpy arrays, on every process (unchanged alone)."""
    if jax.process_count() == 1:
        return tree
    from jax.experimental import multihost_utils

    return multihost_utils.broadcast_one_to_all(tree)
