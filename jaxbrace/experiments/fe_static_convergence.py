"""Mesh convergence of the torso stiffness on the quasi-static linear FE (`twin.fe_static`).

`python -m jaxbrace.experiments.fe_static_convergence [--out results] [--uniform 3 4 ...]
[--graded 20 14 10 ...] [--half 20 14 ... 3.5]` writes `<out>/mujoco/fe_static_convergence.csv` after each level
(partial results survive; levels of earlier runs that this one does not redo are kept) and `fe_static_convergence.png`; `jaxbrace twin` quotes the CSV
in section 3.1 of its report. Two sequences:

- "uniform": fe_torso's own n x n x 2n meshes, pads and pinning (y < pinned_height), the
  meshes of the MuJoCo flex study (`fe_convergence.csv`), for the comparison;
- "graded": locally refined meshes (`fe_static.graded_torso_mesh`), cells of h_fine (mm,
  the level's name) over the pads and the surface under them growing to h_coarse, a node
  plane at the pinned height (pinned y <= pinned_height: the same fixation on every level);
- "half": the same graded meshes of the half z >= centre_z only (`graded_torso_mesh(half=True)`,
  `static_torso(mirror_z=...)`): torso, pads (angles +-35, 0, 180, 145/215 deg) and the x
  load are mirror-symmetric about that plane, so u_z = 0 there and the ring forces count
  twice. Half the unknowns, so one level finer (3.5 mm) fits; this is the converged sequence.

Per level: the static level-stiffness matrix (one ring pushed -12 mm at a time, the others
held), frictionless pads (tangential free) and bonded (no slip on the same contact set),
(up to BONDED_MAX_VERTICES) and the all-rings stiffness. Linear: k is exactly
proportional to E.
"""

import os
import time

import numpy as np

import jaxbrace as jb
from jaxbrace.twin import fe_static as fs
from jaxbrace.twin import fe_torso as fe

from .files import write_csv

NAMES = ("T11", "T7", "T4")
# (h_fine, h_coarse) in m per graded level, named by h_fine in mm.
GRADED = {20: (0.020, 0.06), 14: (0.014, 0.05), 10: (0.010, 0.04), 7: (0.007, 0.035), 5: (0.005, 0.03),
          3.5: (0.0035, 0.025)}
SEQUENCES = ("uniform", "graded", "half")
GROWTH = 0.3  # cell-size growth per metre from the pads (graded_torso_mesh's default)


BONDED_MAX_VERTICES = 12000  # the bonded variant triples the condensed solves: coarser levels only


def level_row(sequence, mesh, model, runtime_build, extra):
    t0 = time.perf_counter()
    bonded = len(model.points) <= BONDED_MAX_VERTICES
    res = fs.level_stiffness(model, bonded_too=bonded)
    if not bonded:
        res["K_bonded"], res["k_all_bonded"] = np.full((3, 3), np.nan), np.full(3, np.nan)
    row = dict(sequence=sequence, mesh=mesh, **extra, n_vertices=len(model.points), n_tets=len(model.tets))
    for i, n in enumerate(NAMES):
        row[f"k_{n}"] = float(res["K"][i, i])
    for i, n in enumerate(NAMES):
        row[f"k_bonded_{n}"] = float(res["K_bonded"][i, i])
    for i, n in enumerate(NAMES):
        row[f"k_all_{n}"] = float(res["k_all"][i])
    for i, n in enumerate(NAMES):
        for j, m in enumerate(NAMES):
            if i != j:
                row[f"K_{n}_{m}"] = float(res["K"][i, j])
    n_full = len(model.pads)  # per pad of the full torso: in a half model a pad on the plane is cut in
    if model.mirrored:  # two, one above it stands for itself and its image
        on_plane = np.array([abs(p.centre[2] - model.points[:, 2].min()) <= 1e-9 for p in model.pads])
        n_full = int(2 * (~on_plane).sum() + on_plane.sum())
    row["footprint_area_cm2_mean"] = float(1e4 * (2 if model.mirrored else 1) * model.areas.sum() / n_full)
    row["contact_iterations_max"] = max(c["iterations"] for c in res["one_ring"] + [res["all_rings"]])
    row["runtime_s"] = runtime_build + time.perf_counter() - t0
    return row


def run_uniform(brace, n, params=fe.FEParams()):
    t0 = time.perf_counter()
    shape = fe.TorsoShape(n_cross=n, n_height=2 * n)
    pts, tets = fe.torso_mesh(shape)
    pads = fs.pads_from_layout(fe.pad_layout(brace, shape, params), params.pad_thickness, params.pad_clearance)
    model = fs.static_torso(pts, tets, pads, shape.pinned_height, params.pad_size, pin_rule="below")
    return level_row("uniform", f"{n}x{n}x{2 * n}", model, time.perf_counter() - t0,
                     dict(h_fine_mm=1e3 * shape.height / (2 * n), h_coarse_mm=1e3 * shape.height / (2 * n)))


def sequence_name(half, growth=GROWTH):
    return ("half" if half else "graded") + ("" if growth == GROWTH else f" growth {growth:g}")


def level_name(sequence, h_mm):
    return f"{sequence.replace(' growth ', ' g')} {h_mm:g} mm"


def run_graded(brace, h_fine, h_coarse, params=fe.FEParams(), half=False, growth=GROWTH):
    t0 = time.perf_counter()
    shape = fe.TorsoShape()
    ring_y = [float(brace.ring_origins[k][1]) for k in range(3)]
    pads = fs.ellipse_pads(shape, ring_y, params.pad_angles_deg)
    pts, tets, _ = fs.graded_torso_mesh(shape, pads, params.pad_size, h_fine, h_coarse, growth, half=half)
    model = fs.static_torso(pts, tets, pads, shape.pinned_height, params.pad_size, pin_rule="plane",
                            mirror_z=shape.centre_z if half else None)
    sequence = sequence_name(half, growth)
    return level_row(sequence, level_name(sequence, 1e3 * h_fine), model, time.perf_counter() - t0,
                     dict(h_fine_mm=1e3 * h_fine, h_coarse_mm=1e3 * h_coarse))


def with_changes(rows):
    """Adds change_<ring>_pct (one-ring, frictionless) against the previous level of the
    same sequence (nan on a sequence's first level). A row read back from the CSV keeps its
    change when its previous level was read back too (computed at full precision when it ran)."""
    out, last = [], {}
    for row in rows:
        r, prev = dict(row), last.get(row["sequence"])
        if "change_T11_pct" not in row or (prev is not None and "change_T11_pct" not in prev):
            for n in NAMES:
                r[f"change_{n}_pct"] = float("nan") if prev is None else 100 * (r[f"k_{n}"] / prev[f"k_{n}"] - 1)
        last[row["sequence"]] = row
        out.append(r)
    return out


def plot(path, rows, mujoco_rows=None):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for k, n in enumerate(NAMES):
        styles = {"uniform": "o-", "graded": "s-", "half": "^--"}
        for seq in dict.fromkeys(r["sequence"] for r in rows):
            style = styles.get(seq, "v:")
            rs = [r for r in rows if r["sequence"] == seq]
            if rs:
                ax.plot([r["n_vertices"] for r in rs], [r[f"k_{n}"] for r in rs], style, color=f"C{k}",
                        label=f"{n} static FE, {seq}")
        if mujoco_rows:
            ax.plot([r["n_vertices"] for r in mujoco_rows], [r[f"k_static_{n}"] for r in mujoco_rows], "x:",
                    color=f"C{k}", label=f"{n} MuJoCo flex (static secant)")
    ax.set_xscale("log")
    ax.set_xlabel("mesh vertices")
    ax.set_ylabel("one-ring stiffness (N/m), E = 10 kPa")
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_static_convergence(out_root="results", uniform=(3, 4, 5, 6, 7, 8, 9, 10, 12), graded=(20, 14, 10, 7, 5),
                           config_dir=None, log=print, half=(20, 14, 10, 7, 5, 3.5), growth=GROWTH):
    """Run the levels (uniform first, then graded, then half), rewriting the CSV after each.
    growth other than GROWTH: the graded and half levels are a sequence of their own
    ("half growth 0.15": cells grow half as fast away from the pads, the transition
    region refined too), a check of what the h_fine sequences do not refine."""
    from .twin_report import read_convergence, read_static_convergence

    out_dir = os.path.join(out_root, "mujoco")
    os.makedirs(out_dir, exist_ok=True)
    brace = jb.load_config(jb.config_paths(config_dir)["brace"])
    path = os.path.join(out_dir, "fe_static_convergence.csv")
    mujoco_rows = read_convergence(os.path.join(out_dir, "fe_convergence.csv"))
    for h in tuple(graded) + tuple(half):
        if h not in GRADED:
            raise ValueError(f"graded level {h} mm not in {sorted(GRADED)}")
    redo = ({f"{n}x{n}x{2 * n}" for n in uniform}
            | {level_name(sequence_name(False, growth), GRADED[h][0] * 1e3) for h in graded}
            | {level_name(sequence_name(True, growth), GRADED[h][0] * 1e3) for h in half})
    rows = [r for r in (read_static_convergence(path) or []) if r["mesh"] not in redo]  # earlier runs' levels
    jobs = [(lambda n=n: run_uniform(brace, n)) for n in uniform]
    jobs += [(lambda h=h: run_graded(brace, *GRADED[h], growth=growth)) for h in graded]
    jobs += [(lambda h=h: run_graded(brace, *GRADED[h], half=True, growth=growth)) for h in half]
    for job in jobs:
        row = job()
        rows.append(row)
        rows.sort(key=lambda r: (SEQUENCES.index(r["sequence"]) if r["sequence"] in SEQUENCES else len(SEQUENCES),
                                 r["sequence"], -r["h_fine_mm"]))
        out = with_changes(rows)
        write_csv(path, out)
        plot(os.path.join(out_dir, "fe_static_convergence.png"), out, mujoco_rows)
        log(f"{row['mesh']}: {row['n_vertices']} vertices, k {row['k_T11']:.0f} {row['k_T7']:.0f} "
            f"{row['k_T4']:.0f} N/m ({row['runtime_s']:.0f} s)")
    return with_changes(rows)


def main(argv=None):
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--config", default=None)
    parser.add_argument("--uniform", type=int, nargs="*", default=[3, 4, 5, 6, 7, 8, 9, 10, 12])
    parser.add_argument("--graded", type=float, nargs="*", default=[20, 14, 10, 7, 5])
    parser.add_argument("--half", type=float, nargs="*", default=[20, 14, 10, 7, 5, 3.5])
    parser.add_argument("--growth", type=float, default=GROWTH)
    args = parser.parse_args(argv)
    run_static_convergence(args.out, tuple(args.uniform), tuple(args.graded), args.config,
                           log=lambda m: print(m, flush=True), half=tuple(args.half), growth=args.growth)


if __name__ == "__main__":
    main()
