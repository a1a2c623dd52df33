"""Batched torso sweeps: a grid of torso x stiffness x damping (same on every ring),
evaluated by one vmapped rollout function (in fixed-size chunks of the evaluator) for
a given controller."""

import numpy as np

import jaxbrace as jb

from .objective import broadcast


def torso_grid(torso: jb.Torso, stiffness: np.ndarray, damping: np.ndarray) -> jb.Torso:
    """Torso batch of len(stiffness) * len(damping), stiffness-major ([i, j] -> i * nd + j)."""
    ks, cs = np.meshgrid(stiffness, damping, indexing="ij")
    n = ks.size
    batch = broadcast(torso, n)
    return batch._replace(
        stiffness=batch.stiffness.at[:, :, 0].set(np.repeat(ks.ravel()[:, None], 3, 1)),
        damping=batch.damping.at[:, :, 0].set(np.repeat(cs.ravel()[:, None], 3, 1)))


def sweep(evaluator, base: jb.SimParams, stiffness, damping, ctrl=None) -> dict:
    """Grids (n_stiffness, n_damping) of ring-mean metrics and status for one controller."""
    torsos = torso_grid(base.torso, np.asarray(stiffness), np.asarray(damping))
    n = torsos.stiffness.shape[0]
    batch = broadcast(base, n)._replace(
        torso=torsos, controller=broadcast(base.controller if ctrl is None else ctrl, n))
    loss, terms, m = evaluator(batch)
    shape = (len(stiffness), len(damping))
    imp = (np.asarray(m.mass_mpe) + np.asarray(m.damping_mpe) + np.asarray(m.stiffness_mpe)) / 3
    g = lambda a: np.asarray(a).reshape(shape + np.shape(a)[1:])
    return dict(stiffness=np.asarray(stiffness), damping=np.asarray(damping),
                position_mpe=g(np.mean(m.position_mpe, -1)),
                position_final_error_pct=g(np.mean(m.position_final_error_pct, -1)),
                stiffness_mpe=g(np.mean(m.stiffness_mpe, -1)),
                impedance_mpe=g(np.mean(imp, -1)),
                peak_pressure_kpa=g(np.max(m.peak_pressure_kpa, -1)),
                status=g(m.status), loss=g(loss))
