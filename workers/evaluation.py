"""Depth-map quality against exact ground truth (for tests, benchmarks and reports)."""

from __future__ import annotations

import numpy as np

from .mesh import check_mesh

__all__ = [
    "depth_quality",
    "triangle_areas",
    "sample_surface",
    "point_triangle_distance",
    "surface_distances",
    "scores_from_distances",
    "surface_scores",
    "seen_in_view",
    "rasterize_depth",
    "centre_errors",
]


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


# ---------------------------------------------------------------------------
# surface quality against a ground-truth mesh (Tanks-and-Temples style scores)


def triangle_areas(vertices, faces):
    """Area of every triangle.

    Parameters
    ----------
    vertices : (V, 3) array_like
    faces : (F, 3) array_like of int

    Returns
    -------
    areas : (F,) ndarray
    """
    v, f = check_mesh(vertices, faces, finite=False)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def sample_surface(vertices, faces, *, spacing, seed=0, return_faces=False):
    """Area-uniform random points on a triangle mesh, about one per ``spacing**2`` of area.

    The number of points of each triangle is its share of the expected total
    ``area / spacing**2``, rounded by systematic sampling (one seeded offset,
    so the counts sum to the total and every triangle gets ``floor`` or
    ``ceil`` of its share); inside a triangle the points are uniform
    (barycentric ``(1 - sqrt(r1), sqrt(r1) (1 - r2), sqrt(r1) r2)``). Each
    point stands for the same area, so shares of points are shares of area.
    The same ``seed`` gives the same points.

    Parameters
    ----------
    vertices : (V, 3) array_like
    faces : (F, 3) array_like of int
    spacing : float > 0
        Mean distance between neighbouring points (world units).
    seed : int
    return_faces : bool
        Also return the triangle of each point.

    Returns
    -------
    points : (N, 3) ndarray
    face_index : (N,) ndarray of int, only with ``return_faces``
    """
    if not (np.isfinite(spacing) and spacing > 0):
        raise ValueError(f"spacing must be a positive number, got {spacing!r}")
    v, f = check_mesh(vertices, faces, finite=False)
    area = triangle_areas(v, f)
    rng = np.random.default_rng(seed)
    expected = np.cumsum(area / float(spacing) ** 2)
    offset = rng.uniform()
    counts = np.diff(np.floor(np.concatenate([[0.0], expected]) + offset)).astype(np.int64)
    counts = np.maximum(counts, 0)
    index = np.repeat(np.arange(len(f)), counts)
    r1 = np.sqrt(rng.uniform(size=len(index)))
    r2 = rng.uniform(size=len(index))
    t = f[index]
    points = (
        (1.0 - r1)[:, None] * v[t[:, 0]]
        + (r1 * (1.0 - r2))[:, None] * v[t[:, 1]]
        + (r1 * r2)[:, None] * v[t[:, 2]]
    )
    return (points, index) if return_faces else points


def point_triangle_distance(points, a, b, c):
    """Exact Euclidean distance from each point to its triangle (closest point, Ericson 5.1.5).

    Parameters
    ----------
    points, a, b, c : (N, 3) array_like
        Point ``i`` is compared with triangle ``(a[i], b[i], c[i])``; a
        degenerate triangle counts as its segments.

    Returns
    -------
    distances : (N,) ndarray
    """
    p = np.asarray(points, dtype=np.float64)
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c = np.asarray(c, dtype=np.float64)
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = vb / denom
        w = vc / denom
        closest = a + ab * v[:, None] + ac * w[:, None]  # inside the face
        # edge regions
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    # Voronoi regions of the vertices and edges; later assignments win as in the sequential test
    e_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    e_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    e_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    v_c = (d6 >= 0) & (d5 <= d6)
    v_b = (d3 >= 0) & (d4 <= d3)
    v_a = (d1 <= 0) & (d2 <= 0)
    closest = np.where(e_bc[:, None], b + (c - b) * t_bc[:, None], closest)
    closest = np.where(e_ac[:, None], a + ac * t_ac[:, None], closest)
    closest = np.where(e_ab[:, None], a + ab * t_ab[:, None], closest)
    closest = np.where(v_c[:, None], c, closest)
    closest = np.where(v_b[:, None], b, closest)
    closest = np.where(v_a[:, None], a, closest)
    dist = np.linalg.norm(p - closest, axis=1)
    bad = ~np.isfinite(dist)  # degenerate triangle: nearest of its three segments
    if np.any(bad):
        dist[bad] = np.min(
            [_point_segment_distance(p[bad], s, e) for s, e in ((a[bad], b[bad]), (b[bad], c[bad]), (c[bad], a[bad]))],
            axis=0,
        )
    return dist


def _point_segment_distance(p, s, e):
    d = e - s
    L = np.einsum("ij,ij->i", d, d)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.clip(np.einsum("ij,ij->i", p - s, d) / L, 0.0, 1.0)
    t = np.where(L > 0, t, 0.0)
    return np.linalg.norm(p - (s + d * t[:, None]), axis=1)


def _face_frames(v, f):
    """Per triangle: corner a, edges e1 = b - a, e2 = c - a, unit normal and the inverse Gram matrix."""
    a = v[f[:, 0]]
    e1 = v[f[:, 1]] - a
    e2 = v[f[:, 2]] - a
    n = np.cross(e1, e2)
    nn = np.linalg.norm(n, axis=1)
    g11 = np.einsum("ij,ij->i", e1, e1)
    g12 = np.einsum("ij,ij->i", e1, e2)
    g22 = np.einsum("ij,ij->i", e2, e2)
    det = g11 * g22 - g12 * g12
    ok = (nn > 0) & (det > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        n = np.where(ok[:, None], n / nn[:, None], 0.0)
        inv = np.where(ok[:, None], np.stack([g22, -g12, g11], axis=1) / det[:, None], 0.0)
    return a, e1, e2, n, inv, ok


def _frame_distance(p, frames, t):
    """Exact distance of points ``p`` (N, 3) to triangles ``t`` (N,) given by :func:`_face_frames`."""
    a, e1, e2, n, inv, ok = (x[t] for x in frames)
    ap = p - a
    r1 = np.einsum("ij,ij->i", ap, e1)
    r2 = np.einsum("ij,ij->i", ap, e2)
    u = inv[:, 0] * r1 + inv[:, 1] * r2
    w = inv[:, 1] * r1 + inv[:, 2] * r2
    dist = np.abs(np.einsum("ij,ij->i", ap, n))
    out = ~(ok & (u >= 0) & (w >= 0) & (u + w <= 1))  # the foot point is outside the face
    if np.any(out):
        q, a_, e1_, e2_ = p[out], a[out], e1[out], e2[out]
        b_ = a_ + e1_
        dist[out] = np.minimum(
            np.minimum(_point_segment_distance(q, a_, b_), _point_segment_distance(q, a_, a_ + e2_)),
            _point_segment_distance(q, b_, a_ + e2_),
        )
    return dist


def surface_distances(points, reference_points, *, reference_faces=None, vertices=None, faces=None,
                      neighbours=8, max_distance=np.inf, chunk=65536, workers=1):
    """Distance from each point to a reference surface given by dense samples (and its triangles).

    Without triangles this is the distance to the nearest reference sample
    (``scipy.spatial.cKDTree``), an upper bound of the distance to the surface
    by at most the sampling gap. With ``reference_faces`` (the triangle of each
    sample, from :func:`sample_surface`) and the mesh ``vertices``/``faces``,
    the triangles of the ``neighbours`` nearest samples are candidates and the
    exact point-to-triangle distance to the closest candidate is returned:
    exact whenever the truly closest triangle owns one of those samples
    (otherwise still between the exact distance and the nearest-sample
    distance).

    Parameters
    ----------
    points : (N, 3) array_like
    reference_points : (M, 3) array_like, M >= 1
    reference_faces : (M,) array_like of int, optional
    vertices, faces : the reference mesh, needed with ``reference_faces``.
    neighbours : int >= 1
        Candidate samples per point for the exact distance.
    max_distance : float
        Points whose nearest sample is farther get ``inf`` (much faster for
        points far from the reference, e.g. true surface in holes of a result).
    chunk : int
        Points processed at once (bounds memory: about ``chunk * neighbours * 250`` bytes).
    workers : int
        Threads of the k-d tree queries (``-1``: all cores).

    Returns
    -------
    distances : (N,) ndarray
    """
    from scipy.spatial import cKDTree

    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    ref = np.asarray(reference_points, dtype=np.float64)
    if ref.ndim != 2 or ref.shape[1] != 3 or len(ref) == 0:
        raise ValueError(f"reference_points must have shape (M, 3) with M >= 1, got {ref.shape}")
    if int(neighbours) < 1:
        raise ValueError(f"neighbours must be >= 1, got {neighbours!r}")
    if not max_distance > 0:
        raise ValueError(f"max_distance must be > 0, got {max_distance!r}")
    exact = reference_faces is not None
    if exact:
        if vertices is None or faces is None:
            raise ValueError("reference_faces needs vertices and faces")
        v, f = check_mesh(vertices, faces, finite=False)
        rf = np.asarray(reference_faces, dtype=np.int64)
        if rf.shape != (len(ref),):
            raise ValueError(f"reference_faces must have shape ({len(ref)},), got {rf.shape}")
        if rf.size and (rf.min() < 0 or rf.max() >= len(f)):
            raise ValueError(f"reference_faces must index [0, {len(f)}) faces")
        frames = _face_frames(v, f)
    tree = cKDTree(ref)
    k = min(int(neighbours), len(ref)) if exact else 1
    out = np.empty(len(p))
    for s in range(0, len(p), int(chunk)):
        q = p[s : s + int(chunk)]
        d, idx = tree.query(q, k=k, distance_upper_bound=max_distance, workers=workers)
        d = d.reshape(len(q), k)
        if not exact:
            out[s : s + len(q)] = d[:, 0]
            continue
        idx = idx.reshape(len(q), k)
        found = np.isfinite(d)
        cand = np.where(found, rf[np.minimum(idx, len(ref) - 1)], -1)
        cand.sort(axis=1)
        new = cand >= 0
        new[:, 1:] &= cand[:, 1:] != cand[:, :-1]  # each candidate triangle once per point
        row, col = np.nonzero(new)
        best = d[:, 0].copy()  # inf when no sample within max_distance
        if row.size:
            dt = _frame_distance(q[row], frames, cand[row, col])
            np.minimum.at(best, row, dt)
        out[s : s + len(q)] = best
    return out


def scores_from_distances(result_to_gt, gt_to_result, taus, *, gt_seen_mask=None):
    """Precision, recall, F-score, completeness and accuracy from the two distance sets.

    Parameters
    ----------
    result_to_gt : (N,) array_like
        Distance of every (area-uniform) result sample to the true surface.
    gt_to_result : (M,) array_like
        Distance of every (area-uniform) true-surface sample to the result.
    taus : sequence of float > 0
        Distance thresholds (world units).
    gt_seen_mask : (M,) array_like of bool, optional
        True-surface samples seen by the cameras; recall and completeness are
        shares of these (all samples without a mask).

    Returns
    -------
    dict
        ``tau``, ``precision`` (share of result samples within tau of the
        truth), ``recall`` (share of seen true samples within tau of the
        result), ``fscore`` = 2PR/(P+R) (0 when P+R = 0), ``completeness``
        (= recall over the seen true surface), lists following ``tau``;
        ``accuracy_mean``, ``accuracy_median``, ``accuracy_p90`` of
        ``result_to_gt``; ``completeness_mean``, ``completeness_median``,
        ``completeness_p90`` of ``gt_to_result`` over the seen samples (the
        DTU-style distances); ``result_samples``, ``gt_samples``,
        ``gt_seen_samples``.
    """
    d_rg = np.asarray(result_to_gt, dtype=np.float64).ravel()
    d_gr = np.asarray(gt_to_result, dtype=np.float64).ravel()
    taus = np.atleast_1d(np.asarray(taus, dtype=np.float64))
    if taus.size == 0 or not np.all(np.isfinite(taus) & (taus > 0)):
        raise ValueError(f"taus must be positive numbers, got {taus.tolist()!r}")
    if gt_seen_mask is None:
        seen = np.ones(len(d_gr), bool)
    else:
        seen = np.asarray(gt_seen_mask, dtype=bool).ravel()
        if seen.shape != d_gr.shape:
            raise ValueError(f"gt_seen_mask must have shape {d_gr.shape}, got {seen.shape}")
    d_seen = d_gr[seen]
    precision, recall, fscore = [], [], []
    for tau in taus:
        P = float(np.mean(d_rg < tau)) if d_rg.size else 0.0
        R = float(np.mean(d_seen < tau)) if d_seen.size else 0.0
        precision.append(P)
        recall.append(R)
        fscore.append(2 * P * R / (P + R) if P + R > 0 else 0.0)

    def stat(d, fn):
        return float(fn(d)) if d.size else float("nan")

    return {
        "tau": taus.tolist(),
        "precision": precision,
        "recall": recall,
        "fscore": fscore,
        "completeness": list(recall),
        "accuracy_mean": stat(d_rg, np.mean),
        "accuracy_median": stat(d_rg, np.median),
        "accuracy_p90": stat(d_rg, lambda d: np.percentile(d, 90)),
        "completeness_mean": stat(d_seen, np.mean),
        "completeness_median": stat(d_seen, np.median),
        "completeness_p90": stat(d_seen, lambda d: np.percentile(d, 90)),
        "result_samples": int(d_rg.size),
        "gt_samples": int(d_gr.size),
        "gt_seen_samples": int(d_seen.size),
    }


def surface_scores(result_points, gt_points, taus, *, gt_seen_mask=None, distances=None):
    """Tanks-and-Temples style scores of a reconstructed surface against the true one.

    Both surfaces are given as area-uniform samples (:func:`sample_surface`);
    distances are nearest-sample distances (:func:`surface_distances`) unless
    ``distances = (result_to_gt, gt_to_result)`` are given (e.g. the exact
    point-to-triangle ones). See :func:`scores_from_distances` for the keys.

    Parameters
    ----------
    result_points : (N, 3) array_like
    gt_points : (M, 3) array_like
    taus : sequence of float > 0
    gt_seen_mask : (M,) array_like of bool, optional
    distances : tuple of (N,) and (M,) arrays, optional
    """
    r = np.asarray(result_points, dtype=np.float64).reshape(-1, 3)
    g = np.asarray(gt_points, dtype=np.float64).reshape(-1, 3)
    if distances is None:
        if len(g) == 0:
            raise ValueError("gt_points must not be empty")
        d_rg = surface_distances(r, g)
        d_gr = surface_distances(g, r) if len(r) else np.full(len(g), np.inf)
    else:
        d_rg, d_gr = (np.asarray(d, dtype=np.float64).ravel() for d in distances)
        if d_rg.shape != (len(r),) or d_gr.shape != (len(g),):
            raise ValueError(f"distances must have shapes ({len(r)},) and ({len(g)},), got {d_rg.shape}, {d_gr.shape}")
    return scores_from_distances(d_rg, d_gr, taus, gt_seen_mask=gt_seen_mask)


def seen_in_view(points, K, R, C, gt_depth, *, tolerance=0.005):
    """Which points a camera sees, by its true depth map (a z-buffer test).

    A point is seen when it projects inside the image, in front of the
    camera, and its depth ``lambda`` lies within ``[(1 - tolerance) min,
    (1 + tolerance) max]`` of the non-zero true depths of the 2 x 2 pixels
    around its projection (pixel centres at integer coordinates), so that the
    depth change across a pixel on a slanted surface does not hide it, while
    a surface behind an occluder (or none at all) does not count.

    Parameters
    ----------
    points : (N, 3) array_like
    K, R, C : the true camera (thesis 2.1, ``P = K R [I | -C]``).
    gt_depth : (H, W) array_like
        True z-depths, 0 where no surface.
    tolerance : float >= 0
        Relative depth tolerance.

    Returns
    -------
    seen : (N,) ndarray of bool
    """
    from .geometry import project

    gt = np.asarray(gt_depth, dtype=np.float64)
    if gt.ndim != 2:
        raise ValueError(f"gt_depth must be (H, W), got {gt.shape}")
    if not tolerance >= 0:
        raise ValueError(f"tolerance must be >= 0, got {tolerance!r}")
    H, W = gt.shape
    x, lam = project(K, R, C, np.asarray(points, dtype=np.float64).reshape(-1, 3))
    ok = (lam > 0) & np.all(np.isfinite(x), axis=1)
    ok &= (x[:, 0] >= -0.5) & (x[:, 0] <= W - 0.5) & (x[:, 1] >= -0.5) & (x[:, 1] <= H - 0.5)
    seen = np.zeros(len(lam), bool)
    i = np.flatnonzero(ok)
    x0 = np.clip(np.floor(x[i, 0]).astype(np.int64), 0, W - 1)
    y0 = np.clip(np.floor(x[i, 1]).astype(np.int64), 0, H - 1)
    x1 = np.minimum(x0 + 1, W - 1)
    y1 = np.minimum(y0 + 1, H - 1)
    nb = np.stack([gt[y0, x0], gt[y0, x1], gt[y1, x0], gt[y1, x1]], axis=1)
    has = nb > 0
    lo = np.where(has, nb, np.inf).min(axis=1)
    hi = np.where(has, nb, -np.inf).max(axis=1)
    lam_i = lam[i]
    seen[i] = has.any(axis=1) & (lam_i >= (1 - tolerance) * lo) & (lam_i <= (1 + tolerance) * hi)
    return seen


def centre_errors(centres, true_centres):
    """Euclidean distance of every camera centre to its true position.

    Parameters
    ----------
    centres, true_centres : (N, 3) array_like

    Returns
    -------
    errors : (N,) ndarray
    """
    a = np.asarray(centres, dtype=np.float64)
    b = np.asarray(true_centres, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"centres and true_centres must both be (N, 3), got {a.shape} and {b.shape}")
    return np.linalg.norm(a - b, axis=1)


def rasterize_depth(vertices, faces, K, R, C, width, height):
    """z-buffer depth map of a triangle mesh seen by a camera, sampled at pixel centres.

    A pixel centre (integer coordinates, thesis 2.1 convention) inside a
    triangle's projection (edges included) gets the triangle's z-depth there,
    interpolated perspective-correctly (``1/lambda`` is linear in the image);
    the nearest triangle wins. Triangles with a vertex behind the camera are
    skipped (no clipping). The triangles are drawn by a compiled loop
    (:func:`workers._evaluation_kernels.rasterize_triangles`).

    Parameters
    ----------
    vertices : (V, 3) array_like
    faces : (F, 3) array_like of int
    K, R, C : the camera.
    width, height : int, image size.

    Returns
    -------
    depth : (height, width) float64, 0 where no triangle.
    """
    from .geometry import project
    from ._evaluation_kernels import rasterize_triangles

    v, f = check_mesh(vertices, faces, finite=False)
    W, H = int(width), int(height)
    if W < 1 or H < 1:
        raise ValueError(f"width and height must be >= 1, got {width!r}, {height!r}")
    zbuf = np.full(H * W, np.inf)
    if len(f) == 0:
        return np.zeros((H, W))
    x, lam = project(K, R, C, v)
    rasterize_triangles(np.ascontiguousarray(x[:, 0]), np.ascontiguousarray(x[:, 1]), np.ascontiguousarray(lam, np.float64),
                        np.ascontiguousarray(f, np.int64), W, H, zbuf)
    zbuf[~np.isfinite(zbuf)] = 0.0
    return zbuf.reshape(H, W)
