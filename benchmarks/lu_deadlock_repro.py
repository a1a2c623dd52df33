"""Repro of the batched-LU deadlock described in jaxbrace/_linalg.py: two independent batched
jnp.linalg.solve calls in one jitted computation inside a scan, on CPU (one XLA device).

    timeout 150 python benchmarks/lu_deadlock_repro.py 40

Prints one line per run and "no deadlock" at the end; a hang (exit 124 under timeout) is
the deadlock. 2026-12-14, 2 cores: jax 0.10.2 hung at run 8; jax 0.12.1 (Python 3.12
venv) finished 40 runs. jax >= 0.11 needs Python >= 3.12, so the project stays on 0.10."""
import os, sys, time
os.environ.setdefault("XLA_FLAGS", "")
import jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
import numpy as np
print("jax", jax.__version__, "devices", jax.devices(), flush=True)
rng = np.random.default_rng(0)
B = 125
a1 = jnp.asarray(rng.normal(size=(B, 18, 18)) + 18 * np.eye(18))
a2 = jnp.asarray(rng.normal(size=(B, 18, 18)) + 18 * np.eye(18))
b = jnp.asarray(rng.normal(size=(B, 18)))

@jax.jit
def run(a1, a2, b):
    def body(x, _):
        y1 = jnp.linalg.solve(a1 + 1e-3 * x[:, :, None], x[..., None])[..., 0]
        y2 = jnp.linalg.solve(a2 - 1e-3 * x[:, None, :], x[..., None])[..., 0]
        return 0.5 * (y1 + y2) + b, None
    return jax.lax.scan(body, b, None, length=200)[0]

for i in range(int(sys.argv[1]) if len(sys.argv) > 1 else 20):
    t = time.perf_counter()
    jax.block_until_ready(run(a1, a2, b + i))
    print("run", i, f"{time.perf_counter() - t:.2f} s", flush=True)
print("no deadlock")
