"""Binary max-flow on the image grid, thesis section 2.3.3.

The thesis writes the solution of the 2-label energy (2.70)

    E(L) = sum_p D_p(L_p) + sum_{(p, q) in N} V_pq(L_p, L_q)

as ``C = maxflow(D', nu)`` (eq. (2.71)) with the data term (eq. (2.72))

    D_p(L_p) = D'_p       for p in S  (C_p = 1),
    D_p(L_p) = 1 - D'_p   for p in T  (C_p = 0),

and a uniform Potts interaction ``V_pq = nu [L_p != L_q]`` on the
4-neighbourhood of the pixel grid. A higher ``D'_p`` therefore means a
higher probability of ``C_p = 0``.

Graph construction (Boykov-Kolmogorov, PyMaxflow): a node that ends on the
source side S pays the capacity of its t-link to the sink (that edge is
cut), a node on the sink side T pays its t-link from the source. Hence
``cap_sink = D'`` (cost of C = 1) and ``cap_source = 1 - D'`` (cost of
C = 0). ``get_grid_segments`` returns True for the sink side, so
``C = ~segments``.
"""

from __future__ import annotations

import maxflow
import numpy as np

__all__ = ["binary_maxflow"]

_RIGHT = np.array([[0, 0, 0], [0, 0, 1], [0, 0, 0]])
_DOWN = np.array([[0, 0, 0], [0, 0, 0], [0, 1, 0]])


def binary_maxflow(penalty, smoothness, *, mask=None):
    """Minimum cut ``C = maxflow(D', nu)`` of eqs. (2.71)-(2.72).

    Parameters
    ----------
    penalty : (H, W) array_like of float
        ``D'`` in ``[0, 1]``; the cost of ``C_p = 1`` is ``D'_p`` and the
        cost of ``C_p = 0`` is ``1 - D'_p`` (eq. (2.72)).
    smoothness : float
        ``nu >= 0``, the cost of every 4-neighbour pair with different labels.
    mask : (H, W) array_like of bool, optional
        Pixels that take part. Pixels outside the mask get ``C = False`` and
        have no interaction edges (they neither pull nor push their
        neighbours). Default: all pixels.

    Returns
    -------
    C : (H, W) ndarray of bool
        True for the source side S (``C_p = 1``), False for T (``C_p = 0``).
    """
    penalty = np.asarray(penalty, dtype=np.float64)
    if penalty.ndim != 2 or penalty.size == 0:
        raise ValueError(f"penalty must be a non-empty (H, W) array, got shape {penalty.shape}")
    if not np.all(np.isfinite(penalty)):
        raise ValueError("penalty must be finite")
    if penalty.min() < 0.0 or penalty.max() > 1.0:
        raise ValueError(
            f"penalty must lie in [0, 1] (eq. (2.72)), got [{penalty.min()}, {penalty.max()}]"
        )
    smoothness = float(smoothness)
    if not np.isfinite(smoothness) or smoothness < 0:
        raise ValueError(f"smoothness must be finite and >= 0, got {smoothness}")
    if mask is None:
        keep = np.ones(penalty.shape, dtype=bool)
    else:
        keep = np.asarray(mask, dtype=bool)
        if keep.shape != penalty.shape:
            raise ValueError(f"mask must have shape {penalty.shape}, got {keep.shape}")

    h, w = penalty.shape
    # room for every node and arc reserved up front: growing BK's arrays (copying and re-linking
    # the arcs) took a third of the graph building; the graph itself is the same
    g = maxflow.Graph[float](h * w, 2 * (h * (w - 1) + (h - 1) * w))
    ids = g.add_grid_nodes(penalty.shape)
    if smoothness > 0:
        # Potts term nu [L_p != L_q] on every 4-neighbour edge with both ends kept.
        # The weight of the edge p -> right/down neighbour is taken at p (edges leaving the grid
        # are not added, so without a mask the uniform weight is passed as a scalar).
        if mask is None:
            right = down = smoothness
        else:
            right = np.zeros(penalty.shape)
            right[:, :-1] = smoothness * (keep[:, :-1] & keep[:, 1:])
            down = np.zeros(penalty.shape)
            down[:-1, :] = smoothness * (keep[:-1, :] & keep[1:, :])
        g.add_grid_edges(ids, weights=right, structure=_RIGHT, symmetric=True)
        g.add_grid_edges(ids, weights=down, structure=_DOWN, symmetric=True)
    # eq. (2.72): p in S (C = 1) cuts its sink t-link -> pays D'_p;
    #             p in T (C = 0) cuts its source t-link -> pays 1 - D'_p.
    if mask is None:
        cap_sink, cap_source = penalty, 1.0 - penalty
    else:
        cap_sink = np.where(keep, penalty, 0.0)
        cap_source = np.where(keep, 1.0 - penalty, 0.0)
    g.add_grid_tedges(ids, cap_source, cap_sink)
    g.maxflow()
    sink_side = g.get_grid_segments(ids)
    return ~sink_side & keep
