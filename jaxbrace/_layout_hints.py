"""Hints to `vmap_minor` about how a value is read, which change no value anywhere.

`reread(x)` is the identity. It marks x as read several times per output element by its
consumer (a picked row that the next elimination step reads at three positions), so that
`vmap_minor`, whose kernels are large enough for it to matter, computes x in a kernel of
its own: XLA's fusion copies a cheap producer (multiply-adds) into each read. Elsewhere
(one rollout, `jax.vmap`, derivatives) it is a call that XLA inlines: the same program.
"""

import jax


@jax.jit
def reread(x):
    """x, unchanged (see the module docstring)."""
    return x


REREAD = reread.__name__  # the name of the call, which `vmap_minor` recognises
