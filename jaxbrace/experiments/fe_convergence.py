"""Mesh convergence of the FE torso: its own job (fine meshes take minutes per run).

`python -m jaxbrace.experiments.fe_convergence [--out results] [--levels 3 4 5 6 7 8]`
writes `<out>/mujoco/fe_convergence.csv` after each level (partial results survive), and
`jaxbrace twin` quotes that file. Per level n: an n x n x 2n mesh, one ring at a time
pushed along the paper's cubic (the local stiffness of each level, the diagonal of the
level-stiffness matrix), k = least-squares slope over the run and the static secant at the
end of the hold.
"""

import csv
import os
import time

import jaxbrace as jb
from jaxbrace.twin import fe_torso as fe

from .fe_analysis import convergence_level
from .files import write_csv

COLUMNS = ("mesh", "n_vertices", "n_tets", "k_fit_T11", "k_fit_T7", "k_fit_T4",
           "k_static_T11", "k_static_T7", "k_static_T4", "runtime_s")


def run_convergence(out_root="results", levels=(3, 4, 5, 6, 7, 8), config_dir=None, log=print):
    """Run the levels in order, rewriting the CSV after each; returns the rows."""
    out_dir = os.path.join(out_root, "mujoco")
    os.makedirs(out_dir, exist_ok=True)
    brace = jb.load_config(jb.config_paths(config_dir)["brace"])
    path = os.path.join(out_dir, "fe_convergence.csv")
    rows = []
    if os.path.exists(path):  # keep the levels of earlier runs that this one does not redo
        with open(path) as f:
            redo = {f"{n}x{n}x{2 * n}" for n in levels}
            rows = [{k: (v if k == "mesh" else float(v)) for k, v in r.items()} for r in csv.DictReader(f)
                    if r["mesh"] not in redo]
    for n in levels:
        t0 = time.perf_counter()
        row = convergence_level(brace, fe.TorsoShape(n_cross=n, n_height=2 * n), fe.FEParams())
        row["runtime_s"] = time.perf_counter() - t0
        rows.append(row)
        rows.sort(key=lambda r: r["n_vertices"])
        write_csv(path, rows, columns=COLUMNS)  # atomic: a killed run keeps the last complete file
        log(f"mesh {row['mesh']}: k_fit {row['k_fit_T11']:.0f} {row['k_fit_T7']:.0f} {row['k_fit_T4']:.0f} N/m "
            f"({row['runtime_s']:.0f} s)")
    return rows


def main(argv=None):
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results")
    parser.add_argument("--config", default=None)
    parser.add_argument("--levels", type=int, nargs="+", default=[3, 4, 5, 6, 7, 8])
    args = parser.parse_args(argv)
    run_convergence(args.out, tuple(args.levels), args.config, log=lambda m: print(m, flush=True))


if __name__ == "__main__":
    main()
