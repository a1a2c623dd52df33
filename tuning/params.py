"""Which controller leaves are tuned, their allowed ranges, and the map between the
normalised vector u in [0, 1]^n that the optimisers see and the ControllerParams.

A spec is a tuple of leaf names of ControllerParams ("k1", "desired_stiffness",
"idc_kp", "rls.forgetting", ...). The special name "k_tied" is one (3,) leaf written
to k1, k2 and k3 at once (the paper's K1 = K2 = K3 per ring).

Per-DOF gains: the core's impedance loop acts on x of each ring only (three DOFs),
so per-ring K1-K3 *are* the per-DOF gains; gains for the other 15 DOFs would need an
impedance loop on them in the core (see the report).
"""

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

import jaxbrace as jb

DEFAULT_SPEC = ("k1", "k2", "k3")  # 9 parameters


class Spec(NamedTuple):
    names: tuple  # leaf names
    sizes: tuple  # entries per leaf
    lower: np.ndarray  # (n,) physical lower bounds
    upper: np.ndarray  # (n,)


def _get_leaf(ctrl: jb.ControllerParams, name: str):
    if name == "k_tied":
        return ctrl.k1
    if name.startswith("rls."):
        return getattr(ctrl.rls, name[4:])
    if name not in ctrl._fields:
        raise ValueError(f"tuned leaf {name!r}: not a ControllerParams field "
                         f"(one of {ctrl._fields}, 'rls.<field>' or 'k_tied')")
    return getattr(ctrl, name)


def make_spec(ctrl: jb.ControllerParams, names=DEFAULT_SPEC, ranges: dict | None = None) -> Spec:
    ranges = ranges or {}
    sizes, lo, hi = [], [], []
    for name in names:
        leaf = jnp.atleast_1d(_get_leaf(ctrl, name))
        key = "k1" if name == "k_tied" else name
        if key not in ranges:
            raise ValueError(f"tuned leaf {name!r} has no allowed range in [ranges]")
        a, b = ranges[key]
        if not a < b:
            raise ValueError(f"[ranges].{key}: lower {a} must be below upper {b}")
        sizes.append(leaf.size)
        lo += [a] * leaf.size
        hi += [b] * leaf.size
    return Spec(tuple(names), tuple(sizes), np.asarray(lo, float), np.asarray(hi, float))


def to_physical(spec: Spec, u):
    return jnp.asarray(spec.lower) + u * jnp.asarray(spec.upper - spec.lower)


def to_unit(spec: Spec, x):
    return (jnp.asarray(x) - spec.lower) / (spec.upper - spec.lower)


def get(spec: Spec, ctrl: jb.ControllerParams):
    """Physical vector (n,) of the tuned leaves of ctrl."""
    return jnp.concatenate([jnp.ravel(_get_leaf(ctrl, n)) for n in spec.names])


def set_(spec: Spec, ctrl: jb.ControllerParams, x) -> jb.ControllerParams:
    """ctrl with the tuned leaves replaced by the physical vector x (n,)."""
    i = 0
    for name, size in zip(spec.names, spec.sizes):
        old = _get_leaf(ctrl, name)
        val = jnp.reshape(x[i:i + size], jnp.shape(old))
        i += size
        if name == "k_tied":
            ctrl = ctrl._replace(k1=val, k2=val, k3=val)
        elif name.startswith("rls."):
            ctrl = ctrl._replace(rls=ctrl.rls._replace(**{name[4:]: val}))
        else:
            ctrl = ctrl._replace(**{name: val})
    return ctrl


def labels(spec: Spec) -> list:
    out = []
    for name, size in zip(spec.names, spec.sizes):
        rings = "BCD" if size == 3 else [str(j) for j in range(size)]
        out += [f"{name}_{r}" if size > 1 else name for r in rings[:size]]
    return out


def with_gain_set(ctrl: jb.ControllerParams, k) -> jb.ControllerParams:
    """ctrl with K1 = K2 = K3 = k per ring (the paper's gain sets)."""
    return jb.with_npic_gains(ctrl, k)
