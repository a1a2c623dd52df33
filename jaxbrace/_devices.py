"""Running a batch of rollouts on every CPU core.

XLA runs one jit-compiled rollout on one thread: its operations are small (18 x 18
matrices per patient), so the intra-op thread pool has nothing to split. Splitting the
host into several XLA CPU devices, one per core, and the patient batch across them
(`batch_sharding`) runs the shards in parallel. Measured on 2 cores (NPIC, 250 patients,
500 steps): 17 300 patient-steps/s on one device, 55 000 on two
(results/tuning/benchmark.json has the current numbers).

`use_cpu_devices` must run before JAX starts its backend (before the first array is
created); the command-line entry points call it first thing.
"""

import os
import warnings

import jax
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


def batch_sharding(batch_size: int) -> NamedSharding | None:
    """Sharding that splits a leading batch axis over all devices, or None when there is
    one device or batch_size is not a multiple of the device count."""
    devices = jax.devices()
    if len(devices) == 1 or batch_size % len(devices):
        return None
    mesh = jax.make_mesh((len(devices),), ("batch",), axis_types=(jax.sharding.AxisType.Auto,))
    return NamedSharding(mesh, PartitionSpec("batch"))


def shard_batch(tree):
    """Place a pytree whose leaves share a leading batch axis across the devices
    (unchanged on one device)."""
    size = jax.tree.leaves(tree)[0].shape[0]
    sharding = batch_sharding(size)
    return tree if sharding is None else jax.device_put(tree, sharding)
