"""The checkpointed NPIC gradient (wrt K1-K3) in its programs, compiled in one process and
run alternately with the per-kernel forward loss: the multiples that `_one_kernel`'s
docstring and the CHANGELOG of 2026-12-22 quote.

    python benchmarks/gradient_programs.py [n_steps=2000] [rounds=9]

per kernel (`one_kernel=False`, a batch's program), `one_kernel=True` (opt-in), the default
(`one_kernel_checkpoint`, linearisations kept) and the default with them recomputed
(`KEEP_LINEARISATION_BYTES = 0`). Prints compile time, XLA temporaries, the largest
difference from the per-kernel gradient and the median (range) of the per-round multiples.
"""

import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxbrace import _one_kernel
from jaxbrace.experiments.bench import benchmark_case, gain_loss


def main(n_steps=2000, rounds=9):
    _, params, scenario = benchmark_case()
    sc = scenario._replace(n_steps=n_steps, remat=True)
    gains = jnp.stack([params.controller.k1, params.controller.k2, params.controller.k3])
    variants = {"per kernel": (False, None), "one_kernel=True": (True, None), "kept (default)": (None, None),
                "recomputed": (None, 0)}
    keep = _one_kernel.KEEP_LINEARISATION_BYTES
    compiled = {}
    for name, (one_kernel, budget) in variants.items():
        _one_kernel.KEEP_LINEARISATION_BYTES = keep if budget is None else budget
        jax.clear_caches()  # a traced rollout is cached by its scenario
        t = time.perf_counter()
        c = jax.jit(jax.grad(lambda g, ok=one_kernel: gain_loss(params, g, sc, one_kernel=ok))).lower(gains).compile()
        compiled[name] = c
        print(f"{name}: compile {time.perf_counter() - t:.1f} s, temporaries "
              f"{c.memory_analysis().temp_size_in_bytes / 2**20:.1f} MiB", flush=True)
    _one_kernel.KEEP_LINEARISATION_BYTES = keep
    forward = jax.jit(lambda g: gain_loss(params, g, sc._replace(remat=False))).lower(gains).compile()
    grads = {k: np.asarray(c(gains)) for k, c in compiled.items()}
    want = grads["per kernel"]
    for k, g in grads.items():
        print(f"{k}: largest difference {np.max(np.abs(g - want)) / np.max(np.abs(want)):.1e}")

    def timed(f):
        t = time.perf_counter()
        jax.block_until_ready(f(gains))
        return time.perf_counter() - t

    timed(forward)
    ratios = {k: [] for k in compiled}
    names = list(compiled)
    for i in range(rounds):
        before = timed(forward)
        times = {k: timed(compiled[k]) for k in (names if i % 2 == 0 else names[::-1])}
        mean_forward = 0.5 * (before + timed(forward))
        for k in compiled:
            ratios[k].append(times[k] / mean_forward)
    for k, r in ratios.items():
        print(f"{k}: {statistics.median(r):.2f}x the forward [{min(r):.2f}-{max(r):.2f}], {rounds} rounds")


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:3]))
