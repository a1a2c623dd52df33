"""Figures of streamed sweeps: one per requested 2-D slice (read from the chunk files)."""

import numpy as np

import jaxbrace as jb

from .stream import slug

METRIC = "metrics.position_mpe"  # ring mean, %


def plot_slices(store, d: dict, pts: np.ndarray) -> list[str]:
    """For each slice [a, b]: on a grid, the ring-mean position MPE over a x b with every
    other parameter at its middle level; on Sobol / LHS, the points of a x b coloured by
    it. Diverged points are drawn grey. Returns the file names (in the store's folder)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(d["parameters"])
    value = store.column(METRIC).mean(-1)
    status = store.column("metrics.status")
    bad = status == jb.STATUS_DIVERGED
    files = []
    for a, b in d["slices"]:
        ia, ib = names.index(a), names.index(b)
        fig, ax = plt.subplots(figsize=(5.0, 4.0))
        fixed = ""
        if d["design"] == "grid":
            levels = [np.unique(pts[:, j]) for j in range(len(names))]
            keep = np.ones(len(pts), bool)
            for j, lv in enumerate(levels):
                if j not in (ia, ib):
                    mid = lv[len(lv) // 2]
                    keep &= pts[:, j] == mid
                    fixed += f", {names[j]}={mid:g}"
            grid = np.full((len(levels[ia]), len(levels[ib])), np.nan)
            for i in np.flatnonzero(keep & ~bad):
                grid[np.searchsorted(levels[ia], pts[i, ia]), np.searchsorted(levels[ib], pts[i, ib])] = value[i]
            mesh = ax.pcolormesh(levels[ib], levels[ia], grid, shading="nearest", cmap="viridis")
        else:
            ax.scatter(pts[bad, ib], pts[bad, ia], c="0.7", s=8, label="diverged")
            mesh = ax.scatter(pts[~bad, ib], pts[~bad, ia], c=value[~bad], s=10, cmap="viridis")
        fig.colorbar(mesh, ax=ax, label="position MPE, ring mean (%)")
        ax.set_xlabel(b)
        ax.set_ylabel(a)
        ax.set_title(f"{d['design']} sweep: {a} x {b}{fixed}", fontsize=8)
        fig.tight_layout()
        name = f"slice_{slug(a)}__{slug(b)}.png"
        fig.savefig(store.folder / name, dpi=90)
        plt.close(fig)
        files.append(name)
    return files
