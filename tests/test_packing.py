"""`jaxbrace._packing`: a pytree as one float64 vector, exactly, on the host and in a program."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxbrace._packing import packing_of


def _tree():
    return {"pose": jnp.arange(6.0).reshape(3, 2) / 7.0, "ok": jnp.asarray(True),
            "steps": jnp.asarray([3, 2**52 + 1, -5], dtype=jnp.int64),
            "seed": jnp.asarray(4294967295, dtype=jnp.uint32), "none": None}


def test_the_round_trip_is_exact_for_floats_bools_integers_and_seeds():
    tree = _tree()
    packing = packing_of(tree)
    for flat in (packing.pack(tree), packing.pack(tree, xp=np), jax.jit(packing.pack)(tree)):
        assert flat.shape == (packing.size,) == (11,) and flat.dtype == np.float64
        back = packing.unpack(flat)
        assert jax.tree.structure(back) == jax.tree.structure(tree)
        for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(tree)):
            assert a.dtype == b.dtype and a.shape == b.shape
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_rows_of_packed_vectors_unpack_with_their_leading_axes():
    tree = _tree()
    packing = packing_of(tree)
    rows = np.stack([packing.pack(tree, xp=np)] * 4)
    back = packing.unpack(rows)
    assert back["pose"].shape == (4, 3, 2) and back["seed"].shape == (4,)
    assert back["seed"].dtype == np.uint32 and int(back["seed"][2]) == 4294967295


def test_a_packing_is_a_static_argument_and_recompiles_only_for_a_new_structure():
    tree = _tree()
    packing = packing_of(tree)
    def scaled(s):
        return {**tree, "pose": tree["pose"] * s}

    assert packing == packing_of(scaled(2.0)) and hash(packing) == hash(packing_of(scaled(2.0)))
    assert packing != packing_of({**tree, "pose": jnp.zeros((2, 3))})
    traces = []

    def total(flat, packing):
        traces.append(1)
        return jnp.sum(packing.unpack(flat)["pose"])

    f = jax.jit(total, static_argnames="packing")
    for scale in (1.0, 2.0):
        f(packing.pack(scaled(scale)), packing=packing)
    assert len(traces) == 1
