"""Quasi-static linear FE of the torso: an independent check of the MuJoCo flex (`fe_torso`).

The same body as `fe_torso` (elliptic cylinder, linear tetrahedra, E = 10 kPa, nu = 0.394,
weightless, the nodes below `pinned_height` fixed), solved as linear elasticity (small
strain) with numpy and scipy.sparse: no inertia, no damping, no MuJoCo. Used for the mesh
convergence study that the flex is too slow for (issue 13).

Pads are rigid flat punches. Over a pad's 2 x 3 cm footprint on the torso surface the
displacement is tied to the pad's: the normal component only ("frictionless", tangential
free) or all three ("bonded", no slip). The tie is a penalty alpha * int_footprint
|Pi (u - d_pad)|^2 dA (alpha = `penalty` E / a, a = the pad's equivalent radius; Pi = n n^T
or I), integrated by sub-sampling the surface triangles, so the footprint need not coincide
with mesh facets (it does on the graded meshes up to the square-to-disc map). The pads
touch at home and can only push: a pad is in contact while its normal force presses
(unilateral contact per pad, an active-set iteration; not per node). The stiffness of a
ring is (x force of its pads on the torso) / (its x move); with a fixed contact set it is
exactly linear in the move and in E.

Meshes: `structured_torso_mesh` is `fe_torso.torso_mesh` with arbitrary 1-D node
coordinates (identical for uniform ones); `graded_torso_mesh` clusters them around the pads
in the cross-section and around the ring heights along the spine (locally refined, still
conforming: a tensor grid of hexahedra, each split into the same 6 tetrahedra); with
half=True only the half z >= centre_z, solved with `static_torso(mirror_z=centre_z)` (the
torso, the pads and an x load are mirror-symmetric: half the unknowns, the same answer).
Units: m, N, Pa.
"""

from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .fe_torso import POISSON, YOUNG, TorsoShape, _square_to_disc, signed_volumes, structured_torso_mesh

# The Kuhn split of a hexahedron: the 6 monotone paths from corner 000 to 111 (as fe_torso).


class Pad(NamedTuple):
    """A rigid flat pad: ring index (0..2 = B, C, D), face centre on the torso surface
    (3,) m, outward torso normal (3,), tangential axis (3,) (width), vertical axis = y."""

    ring: int
    centre: np.ndarray
    normal: np.ndarray
    tangent: np.ndarray


# ---------------------------------------------------------------------------- meshes

def graded_coordinates(lo, hi, bands, fixed, h_fine, h_coarse, growth=0.3, scale=1.0):
    """Increasing 1-D node coordinates on [lo, hi] with target cell size (physical, m)
    h(s) = min(h_coarse, h_fine + growth * distance to the nearest band), where bands are
    (start, end) intervals and scale converts a coordinate step to metres. Every value of
    `fixed` inside [lo, hi] is a node. No bands: uniform cells of at most h_coarse."""
    if not 0 < h_fine <= h_coarse:
        raise ValueError(f"need 0 < h_fine <= h_coarse, got {h_fine}, {h_coarse}")
    grid = np.linspace(lo, hi, 40001)
    if bands:
        dist = np.min([np.maximum(np.maximum(b0 - grid, grid - b1), 0.0) for b0, b1 in bands], axis=0)
        h = np.minimum(h_coarse, h_fine + growth * scale * dist)
    else:
        h = np.full_like(grid, h_coarse)
    density = scale / h  # cells per coordinate unit
    cum = np.concatenate([[0.0], np.cumsum(0.5 * (density[1:] + density[:-1]) * np.diff(grid))])
    # Fixed nodes closer than h_fine / 4 are merged (no sliver layers).
    stops = [lo]
    for f in sorted(float(f) for f in fixed if lo < f < hi):
        if (f - stops[-1]) * scale > 0.25 * h_fine and (hi - f) * scale > 0.25 * h_fine:
            stops.append(f)
    stops.append(hi)
    nodes = [lo]
    for a, b in zip(stops[:-1], stops[1:]):
        na, nb = np.interp([a, b], grid, cum)
        cells = max(1, int(np.ceil(nb - na - 1e-6)))
        nodes += list(np.interp(np.linspace(na, nb, cells + 1)[1:], cum, grid))
        nodes[-1] = b
    return np.asarray(nodes)


def ellipse_pads(shape: TorsoShape, ring_y, angles_deg):
    """Pads on the exact ellipse (no mesh facets): per ring height y (3,) and angle (deg
    around the axis, 0 = +x), the surface point in that direction, its outward normal and
    tangent. Ring-major order, as `fe_torso.pad_layout`."""
    a, b = shape.half_width, shape.half_depth
    pads = []
    for k, y in enumerate(ring_y):
        for deg in angles_deg:
            phi = np.deg2rad(deg)
            r = 1.0 / np.sqrt(np.cos(phi) ** 2 / a**2 + np.sin(phi) ** 2 / b**2)
            x, z = r * np.cos(phi), r * np.sin(phi)
            nrm = np.array([x / a**2, 0.0, z / b**2])
            nrm /= np.linalg.norm(nrm)
            pads.append(Pad(k, np.array([shape.centre_x + x, float(y), shape.centre_z + z]), nrm,
                            np.cross([0.0, 1.0, 0.0], nrm)))
    return pads


def pads_from_layout(layout, pad_thickness, pad_clearance):
    """`fe_torso.pad_layout` (box centres, offset off the faceted surface) -> face `Pad`s."""
    out = []
    for k, centre, normal in layout:
        normal = np.asarray(normal, float)
        face = np.asarray(centre, float) - (0.5 * pad_thickness + pad_clearance) * normal
        out.append(Pad(int(k), face, normal, np.cross([0.0, 1.0, 0.0], normal)))
    return out


def graded_torso_mesh(shape: TorsoShape, pads, pad_size=(0.02, 0.03), h_fine=0.005, h_coarse=0.04,
                      growth=0.3, margin=0.005, half=False):
    """Locally refined structured mesh: cells of about h_fine (m) over each pad's footprint
    (+ margin on every side) and through the surface layer under it, growing by `growth`
    per metre of distance to h_coarse elsewhere. The footprint edges, the axis planes and
    the pinned height are node planes. pads: `ellipse_pads` (their position only).
    half: only the half z >= shape.centre_z (uz on [0, 1]; for `static_torso(mirror_z=...)`).
    Returns (points, tets, (ux, yh, uz))."""
    half_w, half_h = 0.5 * pad_size[0] + margin, 0.5 * pad_size[1] + margin
    a, b, height = shape.half_width, shape.half_depth, shape.height
    # The boundary of the square, finely sampled, mapped onto the ellipse (exactly on it).
    s = np.linspace(0.0, 4.0, 16001)[:-1]
    edge = np.floor(s).astype(int)
    t = 2 * (s - edge) - 1
    sx = np.select([edge == 0, edge == 1, edge == 2, edge == 3], [np.ones_like(t), -t, -np.ones_like(t), t])
    sz = np.select([edge == 0, edge == 1, edge == 2, edge == 3], [t, np.ones_like(t), -t, -np.ones_like(t)])
    xd, zd = _square_to_disc(sx, sz)
    px, pz = a * xd, b * zd
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(px), np.diff(pz)))])
    perimeter = arc[-1] + np.hypot(px[0] - px[-1], pz[0] - pz[-1])
    bands_x, bands_z, fixed_x, fixed_z = [], [], [-1.0, 0.0, 1.0], [-1.0, 0.0, 1.0]
    for pad in pads:
        cx, cz = pad.centre[0] - shape.centre_x, pad.centre[2] - shape.centre_z
        c = int(np.argmin(np.hypot(px - cx, pz - cz)))
        d = np.abs(arc - arc[c])
        d = np.minimum(d, perimeter - d)
        for w, bx, bz, fx, fz in ((half_w, bands_x, bands_z, None, None), (half_w - margin, None, None, fixed_x, fixed_z)):
            sel = d <= w
            if bx is not None:
                bx.append((sx[sel].min(), sx[sel].max()))
                bz.append((sz[sel].min(), sz[sel].max()))
            else:  # the footprint's own edges as node lines (on the face the pad sits on)
                for arr, vals in ((fx, sx[sel]), (fz, sz[sel])):
                    for v in (vals.min(), vals.max()):
                        if abs(abs(v) - 1) > 1e-9:
                            arr.append(v)
    ring_y = sorted({float(p.centre[1]) for p in pads})
    bands_y = [((y - half_h) / height, (y + half_h) / height) for y in ring_y]
    fixed_y = [shape.pinned_height / height] + [(y + sgn * 0.5 * pad_size[1]) / height
                                                for y in ring_y for sgn in (-1, 1)]
    ux = graded_coordinates(-1.0, 1.0, bands_x, fixed_x, h_fine, h_coarse, growth, scale=a)
    uz = graded_coordinates(0.0 if half else -1.0, 1.0, bands_z, fixed_z, h_fine, h_coarse, growth, scale=b)
    yh = graded_coordinates(0.0, 1.0, bands_y, fixed_y, h_fine, h_coarse, growth, scale=height)
    pts, tets = structured_torso_mesh(shape, ux, yh, uz, half=half)
    return pts, tets, (ux, yh, uz)


def uniform_torso_mesh(shape: TorsoShape, n_cross, n_height, pinned_plane=True):
    """n_cross x n_height x n_cross uniform mesh; pinned_plane adds a node plane at the
    pinned height (so that the fixation does not depend on the mesh)."""
    yh = np.linspace(0.0, 1.0, n_height + 1)
    if pinned_plane:
        yh = np.unique(np.concatenate([yh, [shape.pinned_height / shape.height]]))
        gaps = np.diff(yh)
        if gaps.min() < 0.25 * gaps.max():  # merge a sliver layer into its neighbour
            j = int(np.argmin(gaps))
            drop = j + 1 if np.isclose(yh[j], shape.pinned_height / shape.height) else j
            yh = np.delete(yh, drop)
    u = np.linspace(-1.0, 1.0, n_cross + 1)
    return structured_torso_mesh(shape, u, yh, u)


# ---------------------------------------------------------------------------- elasticity

def tet_gradients(pts, tets):
    """(E, 4, 3) gradients of the 4 linear shape functions (1/m) and (E,) volumes (m^3)."""
    x = pts[tets]  # (E, 4, 3)
    jac = np.transpose(x[:, 1:] - x[:, :1], (0, 2, 1))  # columns: edges from vertex 0
    inv = np.linalg.inv(jac)  # rows: gradients of N1..N3
    grads = np.concatenate([-inv.sum(axis=1, keepdims=True), inv], axis=1)
    return grads, np.linalg.det(jac) / 6.0


def stiffness_matrix(pts, tets, young=YOUNG, poisson=POISSON):
    """(3V, 3V) CSR stiffness of linear elasticity on linear tetrahedra (N/m), DOF 3 i + c
    = displacement of node i along axis c. Symmetric positive semi-definite; its null space
    is the 6 rigid-body modes (nothing is fixed here)."""
    grads, vol = tet_gradients(pts, tets)
    if np.any(vol <= 0):
        raise ValueError(f"{int(np.sum(vol <= 0))} tetrahedra have non-positive volume")
    lam = young * poisson / ((1 + poisson) * (1 - 2 * poisson))
    mu = young / (2 * (1 + poisson))
    # K[a i, b j] = V (lam g_ai g_bj + mu g_aj g_bi + mu delta_ij g_a . g_b)
    ke = (lam * np.einsum("eai,ebj->eaibj", grads, grads) + mu * np.einsum("eaj,ebi->eaibj", grads, grads)
          + mu * np.einsum("eak,ebk,ij->eaibj", grads, grads, np.eye(3)))
    ke *= vol[:, None, None, None, None]
    dof = 3 * tets[:, :, None] + np.arange(3)  # (E, 4, 3)
    rows = np.broadcast_to(dof[:, :, :, None, None], ke.shape).ravel()
    cols = np.broadcast_to(dof[:, None, None, :, :], ke.shape).ravel()
    n = 3 * len(pts)
    return sp.coo_matrix((ke.ravel(), (rows, cols)), shape=(n, n)).tocsr()


def surface_triangles(tets, pts):
    """(F, 3) boundary faces of the mesh, ordered so that their normal points outward."""
    faces = np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 3, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 1]]])
    opposite = np.concatenate([tets[:, 0], tets[:, 1], tets[:, 2], tets[:, 3]])
    key = np.sort(faces, axis=1).astype(np.int64)
    n = int(tets.max()) + 1
    _, first, count = np.unique((key[:, 0] * n + key[:, 1]) * n + key[:, 2], return_index=True, return_counts=True)
    sel = first[count == 1]
    tri, opp = faces[sel], opposite[sel]
    a, b, c = (pts[tri[:, r]] for r in range(3))
    inward = np.einsum("ij,ij->i", np.cross(b - a, c - a), pts[opp] - a) > 0
    tri[inward, 1], tri[inward, 2] = tri[inward, 2].copy(), tri[inward, 1].copy()
    return tri


def _subtriangle_points(n_sub):
    """Barycentric centroids (Q, 3) of the n_sub^2 congruent sub-triangles (equal weights)."""
    i, j = np.meshgrid(np.arange(n_sub), np.arange(n_sub), indexing="ij")
    up = (i + j) <= n_sub - 1
    down = (i + j) <= n_sub - 2
    l1 = np.concatenate([(i[up] + 1 / 3), (i[down] + 2 / 3)]) / n_sub
    l2 = np.concatenate([(j[up] + 1 / 3), (j[down] + 2 / 3)]) / n_sub
    return np.stack([1 - l1 - l2, l1, l2], axis=1)


def footprint_quadrature(pts, tris, pad: Pad, pad_size, resolution=None):
    """Quadrature of a pad's footprint on the torso surface: (nodes (Q, 3) int, shape
    values (Q, 3), weights (Q,) m^2). Points on the outward-facing surface triangles whose
    projection along the pad normal falls inside the pad rectangle (width along
    pad.tangent, height along y). resolution: sub-triangle size (default pad width / 20)."""
    width, height = pad_size
    res = resolution or width / 20
    a, b, c = (pts[tris[:, r]] for r in range(3))
    normal = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(normal, axis=1)
    facing = normal @ pad.normal > 0.3 * 2 * area
    centroid = (a + b + c) / 3
    size = np.max([np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1), np.linalg.norm(a - c, axis=1)], axis=0)
    near = np.linalg.norm(centroid - pad.centre, axis=1) < size + np.hypot(width, height)
    nodes, shapes, weights = [], [], []
    for f in np.nonzero(facing & near)[0]:
        n_sub = int(min(400, max(2, np.ceil(size[f] / res))))
        bary = _subtriangle_points(n_sub)
        q = bary @ pts[tris[f]]
        rel = q - pad.centre
        inside = ((np.abs(rel @ pad.tangent) <= 0.5 * width) & (np.abs(rel[:, 1]) <= 0.5 * height)
                  & (np.abs(rel @ pad.normal) < 0.02))
        if np.any(inside):
            nodes.append(np.broadcast_to(tris[f], (int(inside.sum()), 3)))
            shapes.append(bary[inside])
            weights.append(np.full(int(inside.sum()), area[f] / n_sub**2))
    if not nodes:
        raise ValueError(f"pad at {pad.centre} covers no surface triangle")
    return np.concatenate(nodes), np.concatenate(shapes), np.concatenate(weights)


class StaticTorso(NamedTuple):
    """Assembled static FE model (`static_torso`)."""

    points: np.ndarray  # (V, 3) m
    tets: np.ndarray  # (E, 4)
    stiffness: sp.csr_matrix  # (3V, 3V) N/m, before pinning
    free: np.ndarray  # (n_free,) DOF indices not pinned
    pads: list  # Pad
    quad_pad: np.ndarray  # (Q,) pad index of each footprint quadrature point
    quad_nodes: np.ndarray  # (Q, 3) surface-triangle nodes of the point
    quad_shape: np.ndarray  # (Q, 3) shape-function values there
    quad_weight: np.ndarray  # (Q,) m^2
    areas: np.ndarray  # (P,) footprint area covered by the quadrature, m^2
    alpha: float  # penalty, N/m^3
    bonded: bool  # tangential displacement tied too (no slip) where in contact
    young: float
    mirrored: bool = False  # half model (`static_torso(mirror_z=...)`): ring forces count twice


def static_torso(pts, tets, pads, pinned_height, pad_size=(0.02, 0.03), young=YOUNG, poisson=POISSON,
                 tangential="frictionless", penalty=1e4, pin_rule="below", resolution=None, mirror_z=None):
    """Assemble the model. tangential: "frictionless" (normal displacement tied) or
    "bonded" (all three, where in contact). pin_rule: "below" (y < pinned_height, as
    fe_torso's MuJoCo model) or "plane" (y <= pinned_height + 1e-9, for meshes with a node
    plane there). penalty: alpha = penalty E / a (a = sqrt(pad area / pi)); the tie's
    own compliance is then ~1/penalty of the punch's.
    mirror_z (m): pts is the half z >= mirror_z of a body whose shape, pads and load are
    mirror-symmetric about that plane (loads along x and y only): u_z = 0 on the plane,
    the pads below it are dropped (their images are the kept ones), the footprints that
    straddle it are cut by the mesh, and `level_stiffness` counts the ring forces twice.
    The problem is strictly convex, so its solution is symmetric and the half is exact."""
    if tangential not in ("frictionless", "bonded"):
        raise ValueError(f"tangential must be 'frictionless' or 'bonded', got {tangential!r}")
    if pin_rule not in ("below", "plane"):
        raise ValueError(f"pin_rule must be 'below' or 'plane', got {pin_rule!r}")
    k = stiffness_matrix(pts, tets, young, poisson)
    pinned = pts[:, 1] < pinned_height if pin_rule == "below" else pts[:, 1] <= pinned_height + 1e-9
    if not np.any(pinned):
        raise ValueError(f"no node below pinned_height = {pinned_height} m")
    fixed = np.repeat(pinned[:, None], 3, axis=1)
    if mirror_z is not None:
        if pts[:, 2].min() < mirror_z - 1e-9:
            raise ValueError(f"mirror_z = {mirror_z} m: the mesh reaches below it (z min {pts[:, 2].min():.6g} m)")
        on_plane = np.abs(pts[:, 2] - mirror_z) <= 1e-9
        if not np.any(on_plane):
            raise ValueError(f"mirror_z = {mirror_z} m: no mesh node on the symmetry plane")
        fixed[on_plane, 2] = True
        pads = [p for p in pads if p.centre[2] >= mirror_z - 1e-9]
    free = np.nonzero(~fixed.ravel())[0]
    tris = surface_triangles(tets, pts)
    quads = [footprint_quadrature(pts, tris, pad, pad_size, resolution) for pad in pads]
    a_eq = np.sqrt(pad_size[0] * pad_size[1] / np.pi)
    return StaticTorso(pts, tets, k, free, list(pads),
                       np.concatenate([np.full(len(q[2]), p) for p, q in enumerate(quads)]),
                       np.concatenate([q[0] for q in quads]), np.concatenate([q[1] for q in quads]),
                       np.concatenate([q[2] for q in quads]), np.array([q[2].sum() for q in quads]),
                       penalty * young / a_eq, tangential == "bonded", young, mirror_z is not None)


def _point_values(model, u):
    """(Q, 3) displacement at the footprint quadrature points."""
    return np.einsum("qa,qai->qi", model.quad_shape, u[model.quad_nodes])


DIRECT_LIMIT = 15000  # free DOFs up to which solve_tied factorises (SuperLU); above: CG


def _linear_solve(a, b, x0=None, rtol=1e-9):
    """Solve the SPD system a x = b: SuperLU for small systems, else conjugate gradients
    with a Jacobi preconditioner (warm start x0). Raises if CG does not converge."""
    if a.shape[0] <= DIRECT_LIMIT:
        return spla.splu(sp.csc_matrix(a), permc_spec="MMD_AT_PLUS_A").solve(b)
    dinv = 1.0 / a.diagonal()
    pre = spla.LinearOperator(a.shape, matvec=lambda v: dinv * v)
    x, info = spla.cg(a, b, x0=x0, rtol=rtol, atol=0.0, maxiter=20 * a.shape[0], M=pre)
    if info != 0:
        raise RuntimeError(f"CG did not converge (info {info}, {a.shape[0]} DOFs)")
    return x


def solve_tied(model: StaticTorso, pad_moves, active, u0=None, bonded=None):
    """Displacement (V, 3) m and force of each pad on the torso (P, 3) N, with the
    footprint points in `active` (Q,) bool tied to their pad's move pad_moves (P, 3) m
    (normal component; all three if bonded, default model.bonded). u0: warm start.

    Minimises 1/2 u^T K u + alpha/2 sum_active w_q |Pi (u(q) - d)|^2 over the free DOFs;
    the force on the torso is alpha sum_active w_q Pi (d - u(q))."""
    n = 3 * len(model.points)
    q = np.nonzero(active)[0]
    nrm = np.array([p.normal for p in model.pads])[model.quad_pad[q]]  # (q, 3)
    bonded = model.bonded if bonded is None else bonded
    proj = np.broadcast_to(np.eye(3), (len(q), 3, 3)) if bonded else np.einsum("qi,qj->qij", nrm, nrm)
    shp, nodes, w = model.quad_shape[q], model.quad_nodes[q], model.alpha * model.quad_weight[q]
    d = pad_moves[model.quad_pad[q]]  # (q, 3)
    # Penalty matrix blocks [a, r, b, c] = alpha w N_a N_b Pi_rc, and rhs alpha w N_a Pi d.
    vals = w[:, None, None, None, None] * np.einsum("qa,qb,qrc->qarbc", shp, shp, proj)
    dof = 3 * nodes[:, :, None] + np.arange(3)  # (q, a, r)
    rows = np.broadcast_to(dof[:, :, :, None, None], vals.shape).ravel()
    cols = np.broadcast_to(dof[:, None, None, :, :], vals.shape).ravel()
    pen = sp.coo_matrix((vals.ravel(), (rows, cols)), shape=(n, n)).tocsr()
    rhs = np.bincount(dof.ravel(), (w[:, None, None] * shp[:, :, None]
                                    * np.einsum("qrc,qc->qr", proj, d)[:, None, :]).ravel(), minlength=n)
    f = model.free
    u = np.zeros(n)
    u[f] = _linear_solve((model.stiffness + pen)[f][:, f].tocsr(), rhs[f],
                         None if u0 is None else np.asarray(u0).ravel()[f])
    u = u.reshape(-1, 3)
    fq = w[:, None] * np.einsum("qrc,qc->qr", proj, d - _point_values(model, u)[q])
    forces = np.zeros((len(model.pads), 3))
    np.add.at(forces, model.quad_pad[q], fq)
    return u, forces


def solve_contact(model: StaticTorso, ring_moves, max_iter=30):
    """Rings moved rigidly by ring_moves (3, 3) m (row k: ring k's translation); the pads
    press or let go point by point (unilateral contact over each footprint, penalty form):
    a footprint point is in contact where the torso surface would penetrate the pad,
    n . (u(q) - d) > 0. Semi-smooth Newton on that set, from the points of the pads that
    move into the torso and, on the rings that hold, of the pads on the side the others
    push towards. Stops when the set repeats. The contact set is found frictionless;
    if model.bonded, the final solve ties all three components on that set (no slip
    where in contact; the set itself is not iterated with friction).
    Returns dict: u (V, 3), forces (P, 3) on the torso, active (Q,) bool, iterations."""
    ring_moves = np.asarray(ring_moves, float)
    moves = np.array([ring_moves[p.ring] for p in model.pads])
    normals = np.array([p.normal for p in model.pads])
    push = ring_moves.sum(axis=0)
    moving = np.linalg.norm(moves, axis=1) > 0
    pad_on = np.where(moving, np.einsum("pi,pi->p", normals, moves) < 0, normals @ push > 0)
    active = pad_on[model.quad_pad]
    qn = normals[model.quad_pad]
    scale = max(1e-30, float(np.abs(moves).max()))
    seen = []
    for it in range(1, max_iter + 1):
        u, forces = solve_tied(model, moves, active, None if it == 1 else u, bonded=False)
        pen = np.einsum("qi,qi->q", qn, _point_values(model, u) - moves[model.quad_pad])
        new = pen > 1e-9 * scale
        if np.array_equal(new, active) or any(np.array_equal(new, s) for s in seen):  # settled (or cycles)
            if model.bonded:
                u, forces = solve_tied(model, moves, active, u, bonded=True)
            return dict(u=u, forces=forces, active=active, iterations=it)
        seen.append(active)
        active = new
    raise RuntimeError(f"contact set did not settle in {max_iter} iterations")


class Condensed(NamedTuple):
    """The model condensed onto its footprint DOFs (`condense`): the pads' ties only
    touch the footprint nodes and the load is only there, so one factorisation of the
    pinned stiffness and G = V^T K^-1 V serve every contact set and every move."""

    flexibility: np.ndarray  # (m, m) G, m/N: footprint-DOF displacements per unit force
    interp: sp.csr_matrix  # (Q R, m) the tied component r of u at point q: t = interp s
    directions: np.ndarray  # (P, R, 3) the tied directions per pad (R = 1: n; R = 3: x, y, z)
    bonded: bool


def condense(model: StaticTorso, bonded=False, chunk=256):
    """Factorise the pinned stiffness once (SuperLU) and compute the flexibility G of
    the footprint DOFs: per (footprint node, pad) the pad's normal (frictionless) or x,
    y, z (bonded). Cost: one factorisation and m triangular solves."""
    n_pads = len(model.pads)
    normals = np.array([p.normal for p in model.pads])
    dirs = np.broadcast_to(np.eye(3), (n_pads, 3, 3)).copy() if bonded else normals[:, None, :]
    r_dim = dirs.shape[1]
    node_pad = model.quad_nodes * n_pads + model.quad_pad[:, None]  # (Q, 3) keys
    keys, inverse = np.unique(node_pad.ravel(), return_inverse=True)
    inverse = inverse.reshape(node_pad.shape)
    nodes, pads = keys // n_pads, keys % n_pads
    m = len(keys) * r_dim
    n = 3 * len(model.points)
    # V: column c = key k, direction r: dirs[pad, r] at the node's 3 DOFs.
    cols = np.repeat(np.arange(m), 3)
    rows = (3 * np.repeat(nodes, r_dim)[:, None] + np.arange(3)).ravel()
    vals = dirs[np.repeat(pads, r_dim), np.tile(np.arange(r_dim), len(keys))].ravel()
    v = sp.coo_matrix((vals, (rows, cols)), shape=(n, m)).tocsr()[model.free]
    # A footprint node pinned (its x DOF fixed; a mirror plane only fixes z, and a tied z
    # component there stays 0 = its target under x and y moves).
    if not np.all(np.isin(3 * nodes, model.free)):
        raise ValueError("a pad footprint touches a pinned node")
    lu = spla.splu(sp.csc_matrix(model.stiffness[model.free][:, model.free]), permc_spec="MMD_AT_PLUS_A")
    g = np.zeros((m, m))
    vt = v.T.tocsr()
    for c0 in range(0, m, chunk):
        g[:, c0:c0 + chunk] = vt @ lu.solve(v[:, c0:c0 + chunk].toarray())
    g = 0.5 * (g + g.T)
    q = len(model.quad_weight)
    irows = (r_dim * np.arange(q)[:, None, None] + np.arange(r_dim)[None, None, :]) * np.ones((1, 3, 1), int)
    icols = r_dim * inverse[:, :, None] + np.arange(r_dim)[None, None, :]
    ivals = np.broadcast_to(model.quad_shape[:, :, None], irows.shape)
    interp = sp.coo_matrix((ivals.ravel(), (irows.ravel(), icols.ravel())), shape=(q * r_dim, m)).tocsr()
    return Condensed(g, interp, dirs, bonded)


def condensed_contact(model: StaticTorso, cond: Condensed, ring_moves, active=None, max_iter=30):
    """`solve_contact` on the condensed model (the same equations, no displacement field
    returned): forces (P, 3) on the torso, active (Q,), iterations. With `active` given
    the set is used as is (one solve), else found by the semi-smooth Newton iteration."""
    ring_moves = np.asarray(ring_moves, float)
    moves = np.array([ring_moves[p.ring] for p in model.pads])
    normals = np.array([p.normal for p in model.pads])
    r_dim = cond.directions.shape[1]
    qp = model.quad_pad
    delta = np.einsum("qri,qi->qr", cond.directions[qp], moves[qp])  # (Q, R) targets
    ncomp = np.einsum("qri,qi->qr", cond.directions[qp], normals[qp])  # normal part of each component
    w = model.alpha * model.quad_weight
    scale = max(1e-30, float(np.abs(moves).max()))
    fixed = active is not None
    if active is None:
        push = ring_moves.sum(axis=0)
        moving = np.linalg.norm(moves, axis=1) > 0
        active = np.where(moving, np.einsum("pi,pi->p", normals, moves) < 0, normals @ push > 0)[qp]
    seen = []
    for it in range(1, max_iter + 1):
        wa = np.repeat(np.where(active, w, 0.0), r_dim)
        h = cond.interp.T @ sp.diags(wa) @ cond.interp
        rhs = cond.flexibility @ (cond.interp.T @ (wa * delta.ravel()))
        s = np.linalg.solve(np.eye(len(rhs)) + cond.flexibility @ h.toarray(), rhs)
        t = (cond.interp @ s).reshape(-1, r_dim)
        fq = (np.where(active, w, 0.0)[:, None] * (delta - t))  # (Q, R) along the directions
        forces = np.zeros((len(model.pads), 3))
        np.add.at(forces, qp, np.einsum("qr,qri->qi", fq, cond.directions[qp]))
        pen = np.einsum("qr,qr->q", ncomp, t - delta)
        new = pen > 1e-9 * scale
        if fixed or np.array_equal(new, active) or any(np.array_equal(new, x) for x in seen):
            return dict(forces=forces, active=active, iterations=it)
        seen.append(active)
        active = new
    raise RuntimeError(f"contact set did not settle in {max_iter} iterations")


def level_stiffness(model: StaticTorso, move=-12e-3, bonded_too=False):
    """Static level-stiffness matrix K (3, 3) N/m: K[i, j] = x force of ring i's pads on the
    torso / x move of ring j, ring j alone moved by `move` along x (the others held home),
    and the all-rings stiffness k_all (3,) (every ring moved; force / move), which equals
    the row sums of K only where the contact set is the same. Frictionless pads (the
    model's tangential setting is not used here); bonded_too: also K_bonded, k_all_bonded
    (no slip, on the frictionless contact sets). Runs: one_ring (3,), all_rings (dicts of
    `condensed_contact`). Solved on the condensed model (`condense`). A mirrored model
    (half, `static_torso(mirror_z=...)`) counts its ring forces twice (one_ring and
    all_rings keep the half model's own pad forces)."""
    ring_of = np.array([p.ring for p in model.pads])
    factor = 2.0 if model.mirrored else 1.0
    per_ring = lambda f: np.array([factor * f[ring_of == i, 0].sum() / move for i in range(3)])
    cond = condense(model)
    cond_b = condense(model, bonded=True) if bonded_too else None
    cases = []
    for j in range(4):
        moves = np.zeros((3, 3))
        if j < 3:
            moves[j, 0] = move
        else:
            moves[:, 0] = move
        res = condensed_contact(model, cond, moves)
        if bonded_too:
            res["forces_bonded"] = condensed_contact(model, cond_b, moves, active=res["active"])["forces"]
        cases.append(res)
    out = dict(K=np.stack([per_ring(c["forces"]) for c in cases[:3]], axis=1), k_all=per_ring(cases[3]["forces"]),
               one_ring=cases[:3], all_rings=cases[3])
    if bonded_too:
        out["K_bonded"] = np.stack([per_ring(c["forces_bonded"]) for c in cases[:3]], axis=1)
        out["k_all_bonded"] = per_ring(cases[3]["forces_bonded"])
    return out


def flat_punch_stiffness(pad_area=6e-4, young=YOUNG, poisson=POISSON):
    """Rigid circular flat punch on an elastic half-space, k = 2 a E / (1 - nu^2) with a
    = sqrt(area / pi) (N/m): the bound per pad."""
    return 2 * np.sqrt(pad_area / np.pi) * young / (1 - poisson**2)
