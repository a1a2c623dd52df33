"""Pareto front of position-tracking error against impedance-tracking error.

Points are every evaluated gain set (landscape grids, gain sets, tuned gains); the
front is their non-dominated subset, and the weighted sums w * position + (1 - w) *
impedance, swept over w in [0, 1], pick the points on the front's convex hull (the
part of the front that sweeping loss weights can reach).
"""

import numpy as np


def nondominated(x, y) -> np.ndarray:
    """Indices of the points not dominated in (x, y), both minimised, sorted by x."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    order = np.lexsort((y, x))
    front, best_y = [], np.inf
    for i in order:
        if np.isfinite(x[i]) and np.isfinite(y[i]) and y[i] < best_y:
            front.append(i)
            best_y = y[i]
    return np.asarray(front, int)


def weight_sweep(x, y, weights) -> list:
    """For each w, the index minimising w * x + (1 - w) * y (each axis scaled by its range)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = np.isfinite(x) & np.isfinite(y)
    sx, sy = np.ptp(x[ok]) or 1.0, np.ptp(y[ok]) or 1.0
    out = []
    for w in weights:
        score = np.where(ok, w * x / sx + (1 - w) * y / sy, np.inf)
        out.append(int(np.argmin(score)))
    return out
