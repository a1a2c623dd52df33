"""The flexcomp torso experiment: mesh, contact-force bookkeeping, Eq. (40), the line fit."""

import numpy as np
import pytest

import jaxbrace as jb
from jaxbrace import twin
from jaxbrace.experiments import fe_analysis as fa
from jaxbrace.twin import fe_torso as fe


def test_torso_mesh_is_valid():
    shape = fe.TorsoShape(n_cross=3, n_height=4)
    pts, tets = fe.torso_mesh(shape)
    a, b, c, d = (pts[tets[:, r]] for r in range(4))
    vol = np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6
    assert np.all(vol > 0)
    ellipse = np.pi * shape.half_width * shape.half_depth * shape.height
    assert 0.8 * ellipse < fe.mesh_volume(pts, tets) <= ellipse
    assert pts[:, 1].min() == 0.0 and np.isclose(pts[:, 1].max(), shape.height)
    with pytest.raises(ValueError, match="n_cross"):
        fe.torso_mesh(shape._replace(n_cross=1))


def test_fit_stiffness():
    x = np.linspace(0, -0.012, 50)
    k, ci, c = fa.fit_stiffness(x, 2000.0 * x + 0.3)
    assert abs(k - 2000.0) < 1e-8 and ci < 1e-6 and abs(c - 0.3) < 1e-10
    assert np.isnan(fa.fit_stiffness(np.zeros(5), np.ones(5))[0])
    with pytest.raises(ValueError):
        fa.fit_stiffness(x, x[:-1])


def test_short_fe_run_forces_and_eq40():
    """Ring B pushed 4 mm in 0.3 s into a coarse torso: the torso resists (force on it along
    -x), the pad forces equal the constraint force on the ring, and Eq. (40) on the
    massless-leg brace recovers that force once the motion is held (during the move the
    recorded explicit actuator forces differ from the implicitly integrated ones)."""
    brace = jb.load_config()
    shape = fe.TorsoShape(n_cross=3, n_height=6)
    params = fe.FEParams(displacement=-4e-3, move_duration=0.3, hold=0.1, moving_rings=(0,), kv=30.0)
    run = fe.run_fe_experiment(brace, shape, params)
    fx = fa.interaction_x(run)
    assert fx[-1, 0] < -0.5  # N: the brace pushes the torso along -x
    contact_b = run["ring_contact"][:, 0, :3]
    pads_b = run["pad_force"].reshape(len(run["t"]), 3, 6, 3).sum(axis=2)[:, 0]
    np.testing.assert_allclose(contact_b, pads_b, atol=1e-9)
    w = fa.eq40_wrench(twin.massless_limbs(brace), run, "desired")
    assert abs(w[-1, 0] - fx[-1, 0]) < 0.05 * abs(fx[-1, 0])


def test_pads_touch_without_preload_at_home():
    """The flex collides with a 2 mm radius: pads on the mesh surface start 2 mm deep
    (a preload); with pad_clearance = FLEX_RADIUS (default) they just touch."""
    import mujoco

    brace = jb.load_config()
    shape = fe.TorsoShape(n_cross=3, n_height=6)
    for clearance, lo, hi in ((0.0, -fe.FLEX_RADIUS - 1e-6, -fe.FLEX_RADIUS + 1e-4), (fe.FLEX_RADIUS, -1e-3, 1e-9)):
        model, info = fe.fe_model(brace, shape, fe.FEParams(pad_clearance=clearance))
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        dist = fe.pad_contact_distances(model, data, info["pad_geoms"])
        assert len(dist) > 0 and lo <= dist.min() and dist.max() <= hi, (clearance, dist.min(), dist.max())
        if clearance == 0.0:
            forces = fe.pad_contact_forces(model, data, info["pad_geoms"])
            assert np.abs(forces).sum() > 1e-2
            np.testing.assert_array_equal(forces, _pad_forces_contact_by_contact(model, data, info["pad_geoms"]))


def _pad_forces_contact_by_contact(model, data, pad_geoms):
    """The pads' forces summed one MuJoCo contact after another (what pad_contact_forces batches)."""
    import mujoco

    out, f6 = np.zeros((len(pad_geoms), 3)), np.zeros(6)
    pads = [int(g) for g in pad_geoms]
    for i in range(data.ncon):
        con = data.contact[i]
        g1, g2 = int(con.geom[0]), int(con.geom[1])
        if g1 in pads or g2 in pads:  # the force acts on geom2, its opposite on geom1
            mujoco.mj_contactForce(model, data, i, f6)
            pad, sign = (pads.index(g1), -1.0) if g1 in pads else (pads.index(g2), 1.0)
            out[pad] += sign * (con.frame.reshape(3, 3).T @ f6[:3])
    return out
