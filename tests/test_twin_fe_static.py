"""The quasi-static linear FE of the torso (twin/fe_static.py): the element, the meshes,
the pads as rigid punches."""

import numpy as np
import pytest

import jaxbrace as jb
from jaxbrace.twin import fe_static as fs
from jaxbrace.twin import fe_torso as fe

SHAPE = fe.TorsoShape()
COORDS = (np.array([-1.0, -0.3, 0.4, 1.0]), np.array([0.0, 0.2, 0.55, 1.0]), np.array([-1.0, 0.1, 1.0]))


@pytest.fixture(scope="module")
def ring_pads():
    """Pad layout inputs from the brace config (loaded once: the first load compiles)."""
    brace = jb.load_config()
    return brace, [float(brace.ring_origins[k][1]) for k in range(3)]


@pytest.fixture(scope="module")
def tiny():
    pts, tets = fs.structured_torso_mesh(SHAPE, *COORDS)
    return pts, tets, fs.stiffness_matrix(pts, tets).toarray()


def _rigid_modes(pts):
    modes = []
    for axis in range(3):
        t = np.zeros_like(pts)
        t[:, axis] = 1.0
        modes.append(t.ravel())
        w = np.zeros(3)
        w[axis] = 1.0
        modes.append(np.cross(w, pts - pts.mean(axis=0)).ravel())
    return np.stack(modes, axis=1)


def test_stiffness_is_symmetric_psd_with_the_six_rigid_modes_as_null_space(tiny):
    pts, _, k = tiny
    assert np.allclose(k, k.T, rtol=0, atol=1e-12 * np.abs(k).max())
    eig = np.linalg.eigvalsh(k)
    assert eig[0] > -1e-9 * eig[-1]
    assert np.all(eig[:6] < 1e-9 * eig[-1]) and eig[6] > 1e-6 * eig[-1]  # exactly 6 zero modes
    assert np.abs(k @ _rigid_modes(pts)).max() < 1e-10 * np.abs(k).max()


def test_patch_test_uniform_strain_is_reproduced_exactly(tiny):
    """An affine displacement u = A X + c: zero residual at every interior node (equilibrium
    without load), and the strain energy is V (lam tr(e)^2 / 2 + mu e:e)."""
    pts, tets, k = tiny
    rng = np.random.default_rng(0)
    a = 1e-3 * rng.normal(size=(3, 3))
    u = (pts @ a.T + 1e-3 * rng.normal(size=3)).ravel()
    tri = fs.surface_triangles(tets, pts)
    interior = np.setdiff1d(np.arange(len(pts)), tri.ravel())
    assert len(interior) > 0
    r = (k @ u).reshape(-1, 3)
    assert np.abs(r[interior]).max() < 1e-12 * np.abs(k).max() * np.abs(u).max()
    # Solving for the interior with the affine field on the boundary gives it back.
    free = (3 * interior[:, None] + np.arange(3)).ravel()
    fixed = np.setdiff1d(np.arange(3 * len(pts)), free)
    sol = np.linalg.solve(k[np.ix_(free, free)], -k[np.ix_(free, fixed)] @ u[fixed])
    np.testing.assert_allclose(sol, u[free], rtol=0, atol=1e-12)
    e = 0.5 * (a + a.T)
    lam = fe.YOUNG * fe.POISSON / ((1 + fe.POISSON) * (1 - 2 * fe.POISSON))
    mu = fe.YOUNG / (2 * (1 + fe.POISSON))
    vol = fs.signed_volumes(pts, tets).sum()
    np.testing.assert_allclose(0.5 * u @ k @ u, vol * (0.5 * lam * np.trace(e) ** 2 + mu * np.sum(e * e)), rtol=1e-10)


def test_uniform_coordinates_give_fe_torso_mesh():
    shape = fe.TorsoShape(n_cross=3, n_height=4)
    u = np.linspace(-1, 1, 4)
    pts, tets = fs.structured_torso_mesh(shape, u, np.linspace(0, 1, 5), u)
    ref_pts, ref_tets = fe.torso_mesh(shape)
    assert np.array_equal(pts, ref_pts) and np.array_equal(tets, ref_tets)


def test_graded_mesh_is_conforming_with_positive_volumes_and_node_planes(ring_pads):
    _, ring_y = ring_pads
    pads = fs.ellipse_pads(SHAPE, ring_y, fe.FEParams().pad_angles_deg)
    pts, tets, (ux, yh, uz) = fs.graded_torso_mesh(SHAPE, pads, h_fine=0.025, h_coarse=0.08)
    assert np.all(fs.signed_volumes(pts, tets) > 0)
    # Conforming: every face is shared by two tetrahedra or lies on the surface, and the
    # surface is closed (each of its edges in exactly two surface triangles).
    faces = np.sort(np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 3, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 1]]]), axis=1)
    n = len(pts)
    _, count = np.unique((faces[:, 0].astype(np.int64) * n + faces[:, 1]) * n + faces[:, 2], return_counts=True)
    assert set(count) == {1, 2}
    tri = fs.surface_triangles(tets, pts)
    edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    assert set(np.unique(edges[:, 0].astype(np.int64) * n + edges[:, 1], return_counts=True)[1]) == {2}
    # Local refinement: finer under the pads than elsewhere; node planes where promised.
    dy = np.diff(yh) * SHAPE.height
    near = np.abs(0.5 * (yh[1:] + yh[:-1]) * SHAPE.height - ring_y[0]) < 0.015
    assert dy[near].max() < 0.5 * dy.max()
    assert np.isclose(yh * SHAPE.height, SHAPE.pinned_height).any()
    assert 0.9 * np.pi * SHAPE.half_width * SHAPE.half_depth * SHAPE.height < fs.signed_volumes(pts, tets).sum()


@pytest.fixture(scope="module")
def coarse_model(ring_pads):
    brace, _ = ring_pads
    shape, params = fe.TorsoShape(n_cross=3, n_height=6), fe.FEParams()
    pts, tets = fe.torso_mesh(shape)
    pads = fs.pads_from_layout(fe.pad_layout(brace, shape, params), params.pad_thickness, params.pad_clearance)
    return shape, pts, tets, pads


def _ring_b_force(model, move):
    moves = np.zeros((3, 3))
    moves[0, 0] = move
    res = fs.solve_contact(model, moves)
    return res["forces"], res


def test_pad_force_is_linear_in_the_move_and_exact_in_young(coarse_model):
    """The contact set does not change with the size of the move (small strain), so the
    pad forces are proportional to it, and to E; the torso pushed along -x resists."""
    shape, pts, tets, pads = coarse_model
    model = fs.static_torso(pts, tets, pads, shape.pinned_height, resolution=2e-3)
    f12, res = _ring_b_force(model, -12e-3)
    f3, _ = _ring_b_force(model, -3e-3)
    np.testing.assert_allclose(f3, f12 / 4, rtol=1e-9, atol=1e-12)
    stiff = fs.static_torso(pts, tets, pads, shape.pinned_height, young=3 * fe.YOUNG, resolution=2e-3)
    np.testing.assert_allclose(_ring_b_force(stiff, -12e-3)[0], 3 * f12, rtol=1e-8, atol=1e-12)
    fx = f12[:, 0].reshape(3, 6).sum(axis=1)
    assert fx[0] < 0 and fx[0] / -12e-3 > 300  # N/m
    # Only pressing pads carry load: every footprint point in contact is compressed.
    normals = np.array([p.normal for p in pads])
    assert np.all(np.einsum("pi,pi->p", f12, normals) <= 1e-12)
    assert np.abs(model.areas - 6e-4).max() < 0.1 * 6e-4  # footprints cover the pad area


def test_bonded_pads_are_stiffer_than_frictionless(coarse_model):
    shape, pts, tets, pads = coarse_model
    free = fs.static_torso(pts, tets, pads, shape.pinned_height, resolution=2e-3)
    bonded = fs.static_torso(pts, tets, pads, shape.pinned_height, tangential="bonded", resolution=2e-3)
    assert _ring_b_force(bonded, -12e-3)[0][:6, 0].sum() < _ring_b_force(free, -12e-3)[0][:6, 0].sum() < 0
    with pytest.raises(ValueError, match="tangential"):
        fs.static_torso(pts, tets, pads, shape.pinned_height, tangential="glued")


def test_condensed_solve_equals_the_full_solve(coarse_model):
    """Condensing onto the footprint DOFs (one factorisation for every contact set) gives
    the full penalty solve's pad forces and contact set, frictionless and bonded."""
    shape, pts, tets, pads = coarse_model
    model = fs.static_torso(pts, tets, pads, shape.pinned_height, resolution=2e-3)
    full_f, full = _ring_b_force(model, -12e-3)
    moves = np.zeros((3, 3))
    moves[0, 0] = -12e-3
    cond = fs.condensed_contact(model, fs.condense(model), moves)
    assert np.array_equal(cond["active"], full["active"])
    np.testing.assert_allclose(cond["forces"], full_f, rtol=0, atol=1e-9 * np.abs(full_f).max())
    pad_moves = np.array([moves[p.ring] for p in pads])
    bonded_full = fs.solve_tied(model, pad_moves, full["active"], bonded=True)[1]
    bonded = fs.condensed_contact(model, fs.condense(model, bonded=True), moves, active=full["active"])["forces"]
    np.testing.assert_allclose(bonded, bonded_full, rtol=0, atol=1e-9 * np.abs(bonded_full).max())


def _mirrored(pts, tets, z0):
    """The full mesh from a half (z >= z0) one: reflected about z = z0, plane nodes merged."""
    on = np.abs(pts[:, 2] - z0) <= 1e-9
    image = np.where(on, np.arange(len(pts)), len(pts) + np.cumsum(~on) - 1)
    refl = pts[~on] * [1.0, 1.0, -1.0] + [0.0, 0.0, 2 * z0]
    return np.concatenate([pts, refl]), np.concatenate([tets, image[tets][:, [0, 1, 3, 2]]])


def test_half_model_equals_the_mirror_symmetric_full_model(ring_pads):
    """The half mesh (z >= centre_z, u_z = 0 on the plane, ring forces doubled) gives the
    ring forces of the full mesh made by mirroring it, frictionless and bonded (every ring
    pushed, so every pad is in play): torso, pads and the x load are symmetric, and the
    solution of a convex problem is too."""
    _, ring_y = ring_pads
    pads = fs.ellipse_pads(SHAPE, ring_y, fe.FEParams().pad_angles_deg)
    pts, tets, (_, _, uz) = fs.graded_torso_mesh(SHAPE, pads, h_fine=0.04, h_coarse=0.12, half=True)
    assert uz[0] == 0.0 and np.all(fs.signed_volumes(pts, tets) > 0)
    z0 = SHAPE.centre_z
    half = fs.static_torso(pts, tets, pads, SHAPE.pinned_height, pin_rule="plane", resolution=4e-3, mirror_z=z0)
    assert half.mirrored and len(half.pads) == 12  # 0 and 180 deg on the plane, 35 and 145 above
    full_pts, full_tets = _mirrored(pts, tets, z0)
    assert np.all(fs.signed_volumes(full_pts, full_tets) > 0)
    full = fs.static_torso(full_pts, full_tets, pads, SHAPE.pinned_height, pin_rule="plane", resolution=4e-3)
    moves = np.zeros((3, 3))
    moves[:, 0] = -12e-3

    def ring_fx(model):  # (2, 3): frictionless, bonded on its contact set
        ring_of = np.array([p.ring for p in model.pads])
        res = fs.condensed_contact(model, fs.condense(model), moves)
        bonded = fs.condensed_contact(model, fs.condense(model, bonded=True), moves, active=res["active"])
        return np.array([[r["forces"][ring_of == k, 0].sum() for k in range(3)] for r in (res, bonded)])

    f = ring_fx(full)
    np.testing.assert_allclose(2 * ring_fx(half), f, rtol=1e-8, atol=1e-8 * np.abs(f).max())
    k_all = fs.level_stiffness(half)["k_all"]  # the doubling reaches level_stiffness
    np.testing.assert_allclose(k_all, f[0] / -12e-3, rtol=1e-8)
    with pytest.raises(ValueError, match="mirror_z"):
        fs.static_torso(full_pts, full_tets, pads, SHAPE.pinned_height, pin_rule="plane", mirror_z=z0)
