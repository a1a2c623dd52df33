"""Before/after check of closed-loop rollouts: save every record of a set of runs, or compare.

    python benchmarks/rollout_regression.py save  /tmp/ref.npz
    python benchmarks/rollout_regression.py compare /tmp/ref.npz

Runs PIC, NPIC gain set 1 and 2 and IDC with semi-implicit Euler, and NPIC set 1 and IDC
with RK4, on the default configs over the full horizon with `record_full`, and writes (or
compares against) every trajectory field and metric. `compare` prints the largest
relative difference max|a - b| / max|b| per run and field (above 1e-12); used to check that
a performance change leaves the numbers unchanged (issue 11: 1e-9 relative).
"""

import sys

import jax
import numpy as np

import jaxbrace as jb

RUNS = (
    ("pic", "npic", 0.0, "semi_implicit_euler"),
    ("npic_set1", "npic", "set1", "semi_implicit_euler"),
    ("npic_set2", "npic", "set2", "semi_implicit_euler"),
    ("idc", "idc", 0.0, "semi_implicit_euler"),
    ("npic_set1_rk4", "npic", "set1", "rk4"),
    ("idc_rk4", "idc", 0.0, "rk4"),
)


def run_all():
    base = jb.load_params()
    _, sets, _ = jb.load_controller()
    out = {}
    for name, controller, gains, integrator in RUNS:
        k = sets[gains] if isinstance(gains, str) else gains
        params = base._replace(controller=jb.with_npic_gains(base.controller, k))
        sc = jb.load_scenario(controller=controller)._replace(integrator=integrator, record_full=True)
        traj, metrics = jb.simulate(params, sc)
        leaves = jax.tree_util.tree_leaves_with_path((traj, metrics))
        for path, leaf in leaves:
            out[name + "/" + jax.tree_util.keystr(path)] = np.asarray(leaf)
        print(name, "status", int(np.asarray(metrics.status).max()), flush=True)
    return out


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    mode, path = argv
    print("jaxbrace from", jb.__file__, flush=True)
    out = run_all()
    if mode == "save":
        np.savez(path, **out)
        return
    ref = np.load(path)
    worst = 0.0
    for key in ref.files:
        a, b = out[key].astype(float), ref[key].astype(float)
        # Percentages (errors of a 12 mm move) are compared against 1e-3 % at least: IDC's
        # final error is ~1e-8 % of the move (1e-15 m, rounding), whose own relative
        # change says nothing.
        floor = 1e-3 if key.endswith(("_pct", "_mpe")) else 1e-300
        scale = max(np.max(np.abs(b)) if b.size else 0.0, floor)
        both_nan = np.isnan(a) & np.isnan(b)
        d = np.where(both_nan, 0.0, np.abs(a - b))
        rel = float(np.max(d) / scale) if d.size else 0.0
        worst = max(worst, rel)
        if rel > 1e-12:
            print(f"{key}: {rel:.3g}")
    print(f"max relative difference over all runs and fields: {worst:.3g}")


if __name__ == "__main__":
    main()
