"""Data is data, structure is static: a new seed, move or torso reuses the compiled rollout."""

import logging

import jax
import jax.numpy as jnp
import numpy as np

import jaxbrace as jb

# test_closed_loop.py's PIC scenario: its rollout may be compiled already (then 0 compiles here)
SHORT = jb.Scenario(controller="pic", n_steps=2000, dt=1e-3, integrator="semi_implicit_euler")


class _CompileLog(logging.Handler):
    """Counts jax's 'Compiling <name> ...' records (jax.log_compiles) for one function name."""

    def __init__(self, name):
        super().__init__(level=logging.DEBUG)
        self.name, self.hits = name, 0

    def emit(self, record):
        msg = record.getMessage()
        if msg.startswith("Compiling") and self.name in msg:
            self.hits += 1


def test_new_seed_move_or_torso_does_not_recompile():
    # (a Python float leaf, jnp.asarray(1.0), is weakly typed and would recompile: give dtypes)
    params = jb.load_params()
    handler = _CompileLog("simulate_trajectory")
    root = logging.getLogger("jax")
    root.addHandler(handler)
    try:
        with jax.log_compiles():
            first = jb.simulate_trajectory(params, SHORT)
            compiled_once = handler.hits
            wrench = params.sensors.wrench._replace(noise_std=jnp.full(18, 1.0, dtype=jnp.float64))
            noisy = params._replace(sensors=params.sensors._replace(wrench=wrench))
            a = jb.simulate_trajectory(noisy, SHORT)
            b = jb.simulate_trajectory(noisy._replace(seed=jnp.asarray(7, dtype=jnp.uint32)), SHORT)
            moved = params._replace(reference=jb.make_reference(
                jnp.zeros(18).at[0].set(-0.004), 0.5, jnp.zeros(18).at[6].set(1e-3)))
            c = jb.simulate_trajectory(moved, SHORT)
            soft = params._replace(torso=params.torso._replace(stiffness=params.torso.stiffness * 0.5))
            d = jb.simulate_trajectory(soft, SHORT)
    finally:
        root.removeHandler(handler)
    assert compiled_once <= 1
    assert handler.hits == compiled_once, "a new seed, move or torso recompiled the rollout"
    # and the values did change, so the leaves reached the computation
    assert not np.array_equal(np.asarray(a.force), np.asarray(b.force))
    assert not np.allclose(np.asarray(c.x_desired), np.asarray(first.x_desired))
    assert np.asarray(c.x)[0, 1] == 1e-3  # ring C starts at the offset
    assert not np.allclose(np.asarray(d.force), np.asarray(first.force))
