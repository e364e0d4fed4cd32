"""Mesh simplification: quadric edge-collapse decimation with vertex colours carried along.

The thesis lists "output mesh optimisation" as future work (chapter 5): the
per-camera grid meshes of 3.8.3 have one vertex per pixel, also where the
surface is flat. Quadric decimation (Garland and Heckbert 1997) collapses the
edge whose merged vertex is closest, in the sum of squared distances, to the
planes of the original triangles around it; on a planar region that error is
zero, so planar regions are thinned first and curved or creased ones keep
their vertices. The decimation is done by ``fast_simplification`` (pyvista's
wrapper of Sven Forstmann's Fast-Quadric-Mesh-Simplification), which also
returns the collapse history; :func:`fast_simplification.replay_simplification`
turns that into the map from each original vertex to the vertex it was merged
into, and a simplified vertex gets the mean colour of the original vertices
merged into it.

Arrays in, arrays out. ``fast_simplification`` keeps the mesh being
simplified in a process-global C++ object, so calls are serialised by a lock
(threads of one process cannot run two decimations at once).
"""

from __future__ import annotations

import logging
import threading

import numpy as np

from .mesh import check_mesh

log = logging.getLogger(__name__)

__all__ = ["simplify_mesh"]

_LOCK = threading.Lock()


def _mean_colours(colours, mapping, n_out, vertices_out, vertices_in):
    """Mean colour of the original vertices mapped to each output vertex (nearest original where none)."""
    ok = (mapping >= 0) & (mapping < n_out)
    count = np.bincount(mapping[ok], minlength=n_out).astype(np.float64)
    out = np.empty((n_out, 3), dtype=np.uint8)
    for k in range(3):
        s = np.bincount(mapping[ok], weights=colours[ok, k].astype(np.float64), minlength=n_out)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[:, k] = np.clip(np.rint(s / np.maximum(count, 1)), 0, 255).astype(np.uint8)
    empty = np.flatnonzero(count == 0)
    if empty.size:
        from scipy.spatial import cKDTree

        _, nearest = cKDTree(vertices_in).query(vertices_out[empty])
        out[empty] = colours[nearest]
    return out


def simplify_mesh(vertices, faces, colours, *, ratio=0.5, aggressiveness=7.0, preserve_border=True):
    """Decimate a coloured triangle mesh to about ``ratio`` of its triangles.

    Quadric edge collapse (see the module docstring): planar regions lose
    their vertices first. Vertex positions of the result are the quadric
    optimum of each merged cluster (not a subset of the input); colours are
    the rounded mean colour of the input vertices merged into each output
    vertex (the nearest input vertex's colour if the collapse history does
    not cover it). Vertices that belong to no triangle are dropped.

    Parameters
    ----------
    vertices : (M, 3) array_like, float
    faces : (F, 3) array_like, int
        Triangles indexing ``vertices``.
    colours : (M, 3) array_like, uint8
        RGB per vertex.
    ratio : float
        Target fraction of triangles kept, 0 < ratio <= 1 (the result has
        ``round(ratio * F)`` triangles or, when the decimation runs out of
        valid collapses, somewhat more). 1 returns the input unchanged.
    aggressiveness : float
        ``fast_simplification``'s ``agg`` (default 7): higher is faster and
        coarser, lower keeps the shape better but may stop above the target.
    preserve_border : bool
        Never collapse an edge touching an open border (default True). The
        depth-map meshes are full of open borders (holes, silhouettes,
        discontinuities); collapsing along them lets borders fold and
        shrink: on the templeRing demo mesh at ratio 0.1 the largest
        distance of an original vertex to the simplified surface was 75 grid
        spacings without, 3.4 with it, for 8% more triangles kept.

    Returns
    -------
    vertices : (M', 3) ndarray, float64
    faces : (F', 3) ndarray, int64
    colours : (M', 3) ndarray, uint8
    """
    v, f, c = check_mesh(vertices, faces, colours)
    if not (np.isfinite(ratio) and 0.0 < ratio <= 1.0):
        raise ValueError(f"ratio must be in (0, 1], got {ratio!r}")
    if not (np.isfinite(aggressiveness) and aggressiveness >= 0):
        raise ValueError(f"aggressiveness must be a number >= 0, got {aggressiveness!r}")
    target = max(1, int(round(ratio * len(f))))
    if ratio == 1.0 or len(f) == 0 or target >= len(f):
        return v.copy(), f.copy(), c.copy()
    import fast_simplification as fs

    with _LOCK:
        points, tris, collapses = fs.simplify(
            v, f, target_count=target, agg=float(aggressiveness), return_collapses=True, preserve_border=bool(preserve_border)
        )
        tris = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        mapping = None
        if len(collapses):
            _, replay_tris, mapping = fs.replay_simplification(v, f, collapses)
            if np.asarray(replay_tris).shape != tris.shape or not np.array_equal(replay_tris, tris):
                log.warning("replayed collapses do not reproduce the decimation; colours from nearest vertices")
                mapping = None
    if mapping is None:
        mapping = np.full(len(v), -1, dtype=np.int64)
        if len(collapses) == 0 and len(points) == len(v):
            mapping = np.arange(len(v), dtype=np.int64)
    colours_out = _mean_colours(c, np.asarray(mapping, dtype=np.int64), len(points), points, v)
    log.debug("simplified %d -> %d triangles (target %d)", len(f), len(tris), target)
    return points, tris, colours_out
