"""Fingerprints of the programs whose round-off `results/` depends on, to check that a change
(code, XLA flag, compiler option) leaves them bit for bit.

    python benchmarks/bit_identity.py          (XLA_FLAGS and $JAXBRACE_* as the run should see them)

Prints the first 12 hex digits of the sha256 of, on the bench's NPIC case (1000 steps):
  roll   every record of one rollout inside a jit (XLA's default pipeline);
  alone  the same of `jb.simulate` called on arrays (the rollout's own program, the command
         line's: one kernel per step unless $JAXBRACE_ROLLOUT_PRESET says otherwise);
  grad   the checkpointed reverse-mode gradient of the tuning loss wrt K1-K3 (`Scenario.remat`;
         since 2026-12-22 one XLA CPU function per pass, `_one_kernel.one_kernel_checkpoint`);
  gradpk the same per kernel (`one_kernel=False`: a batch's program; `grad` until 2026-12-22);
  vmap   the position MPE of 8 patients through `jax.vmap`;
  minor  the same through `jb.vmap_minor`;
  vgrad  the gradient of each of the 8 patients' loss, vmapped;
and the lower and compile times of the first two. Run it before and after a change: equal
fingerprints mean the tuning, patient and reproduction numbers cannot move; a changed one
means `results/` must be regenerated and compared (issue 11: 1e-9 relative). On jaxlib
0.10.2 with the command line's settings (2026-12-21): roll 7ed88fe163ea, grad ed9013794768,
vmap 1d22906946f7, minor 0ba2a7feec6c, vgrad 8b9721d9644e. The batched three depend on the
machine: on a later 2-core host of the same kind with AVX-512 (same jaxlib, same code) they
were vmap d064f6ef1c01, minor 5a044e79eb44, vgrad 6d83b242614a, the single two the same (the
position MPEs of the batch moved by ~5e-16 relative; with XLA_FLAGS=--xla_cpu_max_isa=AVX2
`minor` moved again, so XLA's instruction set is not the only cause). Compare fingerprints
taken on one machine: run this on a git worktree of the base commit beside the change.
Since the one-kernel step became the default of `jb.simulate` on arrays and of `jb.vmap_minor`
(2026-12-21, eighth session), that AVX-512 host gives alone 63e9ab69a79f and minor
54042facac19, the other four as before. Since a single checkpointed gradient is one-kernel
per pass (2026-12-22), grad is c1e9b55088a7 there and gradpk ed9013794768 (the grad of before).
All seven unchanged there when `_linalg.gauss_jordan` became a loop over its columns (2026-12-25).
"""

import hashlib
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxbrace as jb
from jaxbrace.experiments.bench import _patients, benchmark_case, gain_loss


def fingerprint(value) -> str:
    """First 12 hex digits of the sha256 of an array's bytes."""
    return hashlib.sha256(np.asarray(value).tobytes()).hexdigest()[:12]


def main():
    base, params, scenario = benchmark_case()
    scenario = scenario._replace(n_steps=1000)
    checkpointed = scenario._replace(remat=True)
    gains = jnp.stack([params.controller.k1, params.controller.k2, params.controller.k3])

    t0 = time.perf_counter()
    rollout = jax.jit(lambda p: jb.simulate(p, scenario)[0]).lower(params)
    t1 = time.perf_counter()
    traj = rollout.compile()(params)
    t2 = time.perf_counter()
    roll = fingerprint(jnp.concatenate([jnp.ravel(x).astype(jnp.float64) for x in jax.tree.leaves(traj)]))
    alone = fingerprint(jnp.concatenate([jnp.ravel(x).astype(jnp.float64)
                                         for x in jax.tree.leaves(jb.simulate(params, scenario)[0])]))
    t3 = time.perf_counter()
    gradient = jax.jit(jax.grad(lambda g: gain_loss(params, g, checkpointed))).lower(gains)
    t4 = time.perf_counter()
    grad = fingerprint(gradient.compile()(gains))
    t5 = time.perf_counter()
    gradpk = fingerprint(jax.jit(jax.grad(lambda g: gain_loss(params, g, checkpointed, one_kernel=False)))(gains))

    torsos = _patients(base.torso, 8)
    position_mpe = lambda t: jb.simulate(params._replace(torso=t), scenario)[1].position_mpe  # noqa: E731
    vmap = fingerprint(jax.jit(jax.vmap(position_mpe))(torsos))
    minor = fingerprint(jax.jit(jb.vmap_minor(position_mpe))(torsos))
    vgrad = fingerprint(jax.jit(jax.vmap(jax.grad(lambda g, t: gain_loss(params, g, checkpointed, t)),
                                         in_axes=(None, 0)))(gains, torsos))
    print(f"roll {roll} alone {alone} grad {grad} gradpk {gradpk} vmap {vmap} minor {minor} vgrad {vgrad} | lower roll {t1 - t0:.2f} "
          f"grad {t4 - t3:.2f} s, compile + run roll {t2 - t1:.2f} grad {t5 - t4:.2f} s")


if __name__ == "__main__":
    main()
