"""How much a batch-minor layout would buy the batched rollout: one hot kernel, two layouts.

    python benchmarks/batch_minor_probe.py [B ...]      (default 100 200 500 1000)

`jax.vmap` puts the patients on the leading (major) axis of every array, so the model's
kernels loop over axes of 3 or 6 that do not vectorise. This times the hottest part of
`brace_terms`, `_leg_pair_blocks` (the legs' 6 x 6 mass-matrix blocks of one kind, for the
3 platforms), both ways on B random inputs: the library function under `jax.vmap`, and
the same formula written on arrays whose LAST axis is the batch (`pair_blocks_minor`
below, a probe, not library code). Prints ns per patient and the ratio (median of 5
interleaved repeats) and checks the two agree.

2026-12-17 (AMD EPYC, 2 cores, one XLA device): batch-minor 1.65x, 1.75x, 1.51x faster at
B = 100, 200, 500 and 0.58x (slower) at B = 1000, where its (3, 6, 4, 3, 3, B)
temporaries outgrow the cache. So writing the hot path batch-minor is worth ~1.5x on
the ~60 % of a batched step that brace_terms takes, at 100-500 patients per call.
"""

import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxbrace as jb
from jaxbrace._dynamics import _leg_pair_blocks


def _cross(a, b):  # (..., 3, B)
    return jnp.stack([a[..., 1, :] * b[..., 2, :] - a[..., 2, :] * b[..., 1, :],
                      a[..., 2, :] * b[..., 0, :] - a[..., 0, :] * b[..., 2, :],
                      a[..., 0, :] * b[..., 1, :] - a[..., 1, :] * b[..., 0, :]], axis=-2)


def _skew(t):  # (..., 3, B) -> (..., 3, 3, B)
    z = jnp.zeros_like(t[..., 0, :])
    return jnp.stack([jnp.stack([z, -t[..., 2, :], t[..., 1, :]], -2),
                      jnp.stack([t[..., 2, :], z, -t[..., 0, :]], -2),
                      jnp.stack([-t[..., 1, :], t[..., 0, :], z], -2)], -3)


def _mm(a, b):  # (..., n, k, B) @ (..., k, m, B), as k multiply-adds
    out = a[..., :, 0, None, :] * b[..., None, 0, :, :]
    for j in range(1, a.shape[-2]):
        out = out + a[..., :, j, None, :] * b[..., None, j, :, :]
    return out


def _outer(u, v):
    return u[..., :, None, :] * v[..., None, :, :]


def pair_blocks_minor(alpha, beta, arm_x, arm_y, s, jl_x, jl_y):
    """`_leg_pair_blocks` with the batch last: alpha, beta (n, 6, B); arm_x, arm_y, s
    (n, 6, 3, B); jl_x, jl_y (n, 3, 3, B) -> (n, 6, 6, B)."""
    eye = jnp.eye(3)[..., None]
    m_x, m_y = _cross(arm_x, s), _cross(arm_y, s)
    a, b = alpha[..., None, None, :], beta[..., None, None, :]
    dot = jnp.sum(arm_x * arm_y, axis=-2)[..., None, None, :]
    tl = jnp.sum(a * eye + b * _outer(s, s), axis=1)
    tr = jnp.sum(-a * _skew(arm_y) + b * _outer(s, m_y), axis=1)
    bl = jnp.sum(a * _skew(arm_x) + b * _outer(m_x, s), axis=1)
    br = jnp.sum(a * (dot * eye - _outer(arm_y, arm_x)) + b * _outer(m_x, m_y), axis=1)
    jl_x_t = jnp.swapaxes(jl_x, -2, -3)
    return jnp.concatenate([jnp.concatenate([tl, _mm(tr, jl_y)], axis=-2),
                            jnp.concatenate([_mm(jl_x_t, bl), _mm(_mm(jl_x_t, br), jl_y)], axis=-2)],
                           axis=-3)


def _us_per_call(fn, args, calls=200):
    jax.block_until_ready(fn(*args))
    t = time.perf_counter()
    for _ in range(calls):
        out = fn(*args)
    jax.block_until_ready(out)
    return 1e6 * (time.perf_counter() - t) / calls


def main(argv=None):
    sizes = [int(x) for x in (sys.argv[1:] if argv is None else argv)] or [100, 200, 500, 1000]
    jb.use_cpu_devices(1)
    rng = np.random.default_rng(0)
    major, minor = jax.jit(jax.vmap(_leg_pair_blocks)), jax.jit(pair_blocks_minor)
    for b in sizes:
        alpha, beta = rng.normal(size=(2, b, 3, 6))
        arm_x, arm_y, s = rng.normal(size=(3, b, 3, 6, 3))
        jl_x, jl_y = rng.normal(size=(2, b, 3, 3, 3))
        args = [jnp.asarray(x) for x in (alpha, beta, arm_x, arm_y, s, jl_x, jl_y)]
        args_minor = [jnp.moveaxis(x, 0, -1) for x in args]
        ref = np.asarray(major(*args))
        err = np.max(np.abs(ref - np.moveaxis(np.asarray(minor(*args_minor)), -1, 0))) / np.max(np.abs(ref))
        t_major, t_minor = [], []
        for _ in range(5):
            t_major.append(_us_per_call(major, args))
            t_minor.append(_us_per_call(minor, args_minor))
        ratio = np.median(np.asarray(t_major) / np.asarray(t_minor))
        print(f"B {b:5d}: batch-major (vmap) {1e3 * np.median(t_major) / b:7.0f} ns/patient, "
              f"batch-minor {1e3 * np.median(t_minor) / b:7.0f} ns/patient: {ratio:.2f}x; "
              f"agree to {err:.1e}", flush=True)


if __name__ == "__main__":
    main()
