"""Depth-map quality against exact ground truth (for tests, benchmarks and reports)."""

from __future__ import annotations

import numpy as np

__all__ = ["depth_quality"]


def depth_quality(depth, visible, gt_depth, *, within=0.01, floater=0.05):
    """Relative depth errors of one depth map against the true z-depths.

    Parameters
    ----------
    depth : (H, W) array_like
        Estimated z-depths (0 where none).
    visible : (H, W) array_like of bool
        Pixels that carry a surface (``v >= 1``).
    gt_depth : (H, W) array_like
        True z-depths, 0 where no surface.
    within : float
        Relative error counted as accurate (1%).
    floater : float
        Relative error counted as a floater (5%).

    Returns
    -------
    dict
        ``pixels`` compared (visible, with depth, on the true surface),
        ``median`` relative error, ``within`` share below ``within``,
        ``floaters`` share above ``floater``, ``coverage`` share of the true
        surface with a surface within ``floater`` of it, ``invented`` pixels
        with a surface where there is none.
    """
    depth = np.asarray(depth, dtype=np.float64)
    gt = np.asarray(gt_depth, dtype=np.float64)
    visible = np.asarray(visible, dtype=bool)
    if depth.shape != gt.shape or visible.shape != gt.shape:
        raise ValueError(f"depth, visible and gt_depth must have one shape, got {depth.shape}, {visible.shape}, {gt.shape}")
    surface = visible & (depth > 0)
    both = surface & (gt > 0)
    rel = np.abs(depth[both] - gt[both]) / gt[both]
    close = np.zeros(gt.shape, bool)
    close[both] = rel < floater
    n_true = max(1, int(np.count_nonzero(gt > 0)))
    return {
        "pixels": int(both.sum()),
        "median": float(np.median(rel)) if rel.size else float("nan"),
        "within": float(np.mean(rel < within)) if rel.size else float("nan"),
        "floaters": float(np.mean(rel > floater)) if rel.size else float("nan"),
        "coverage": float(np.count_nonzero(close)) / n_true,
        "invented": int(np.count_nonzero(surface & (gt <= 0))),
    }
