"""A pytree of arrays as one float64 vector, and back.

A compiled program's inputs and outputs cost its caller per buffer (a control period's
~90 leaves took ~300 us per call, its computation ~100 us), and a loop's carry costs a
select or a copy per leaf: packed, each is one buffer. The round trip is exact for
float64, bool and integer leaves below 2^53.
"""

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Packing(NamedTuple):
    """Where each leaf of a pytree sits in its packed vector; static and hashable (a jit's
    static argument), so one compiled program serves every tree of the same structure."""

    treedef: Any  # jax.tree_util.PyTreeDef
    leaves: tuple  # ((shape, dtype), ...) of each leaf, in order

    @property
    def size(self) -> int:
        """Length of the packed vector."""
        return int(sum(np.prod(shape, dtype=int) for shape, _ in self.leaves))

    def pack(self, tree, xp=jnp):
        """The leaves of `tree` (this structure), raveled in order, as one float64 vector.
        xp: jax.numpy (inside a program) or numpy (on the host, no device operations)."""
        return xp.concatenate([xp.ravel(x).astype(xp.float64) for x in jax.tree.leaves(tree)])

    def unpack(self, flat):
        """The tree of a packed vector (..., size); leading axes stay (rows of records):
        jax or numpy arrays, as `flat` is."""
        out, start = [], 0
        for shape, dtype in self.leaves:
            stop = start + int(np.prod(shape, dtype=int))
            out.append(flat[..., start:stop].reshape(flat.shape[:-1] + tuple(shape)).astype(dtype))
            start = stop
        return jax.tree.unflatten(self.treedef, out)


def packing_of(tree) -> Packing:
    """The Packing of a pytree of arrays (or of jax.ShapeDtypeStruct leaves)."""
    leaves, treedef = jax.tree.flatten(tree)
    return Packing(treedef, tuple((tuple(np.shape(x)), x.dtype if hasattr(x, "dtype") else jnp.result_type(x))
                               for x in leaves))
