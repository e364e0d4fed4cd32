"""Camera-centre update by resection, our reading of thesis 3.5.5.

The thesis estimates the main centres ``C`` together with the depths from
the projective rows (2.49). Those rows only see ``R_j(3) C_i``, a depth
offset that the depths absorb, and the data rows (2.50) anchor the depths at
points triangulated with the perturbed centres, so in the joint system the
centres stay where they are (docs/fusion.md). What determines a centre is
where its rays meet the surface seen by the *other* cameras: this module
alternates with the depth solve (depths with centres fixed, then a small
update of each main centre):

* :func:`rays` -- unit directions ``R^T K^-1 (u, v, 1)^T`` of pixels (2.5);
* :func:`closest_points_on_rays` -- the point of a fixed ray closest to a
  second ray (the triangulation along a supporting camera's ray, 3.14);
* :func:`resect_centre` -- the centre ``C`` whose rays through the measured
  pixels pass closest to given 3D points (linear least squares in ``C``,
  robust by trimming);
* :func:`retriangulate` -- re-triangulate the correspondences that still
  sit at their triangulated position after the centres moved (the repaired
  ones, 3.5.6, are left to the repair).
"""

from __future__ import annotations

import numpy as np

from workers.geometry import triangulate

__all__ = ["rays", "closest_points_on_rays", "centre_from_lines", "resect_centre", "retriangulate", "surface_points"]


def _pixels(pixels, name="pixels"):
    x = np.asarray(pixels, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {x.shape}")
    return x


def _homogeneous_times(x, M):
    """``[x, 1] @ M`` for (N, 2) ``x`` and (3, 3) ``M``, element-wise (a multithreaded BLAS
    spends 10 to 25 times the CPU on such tall, 3-wide products)."""
    return np.stack([x[:, 0] * M[0, k] + x[:, 1] * M[1, k] + M[2, k] for k in range(3)], axis=1)


def rays(K, R, pixels):
    """Unit ray directions ``R^T K^-1 (u, v, 1)^T`` of pixels, eq. (2.5).

    Parameters
    ----------
    K, R : (3, 3) array_like
    pixels : (N, 2) array_like
        Pixel coordinates (x right, y down).

    Returns
    -------
    d : (N, 3) ndarray, unit length, pointing in front of the camera.
    """
    x = _pixels(pixels)
    d = _homogeneous_times(x, np.linalg.inv(np.asarray(K, dtype=np.float64)).T @ np.asarray(R, dtype=np.float64))
    return d / np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2 + d[:, 2] ** 2)[:, None]


def closest_points_on_rays(C_fixed, d_fixed, C_other, d_other):
    """Points on the rays ``C_fixed + t d_fixed`` closest to the rays ``C_other + s d_other``.

    Parameters
    ----------
    C_fixed, C_other : (3,) array_like
        Ray origins (camera centres).
    d_fixed, d_other : (N, 3) array_like
        Unit directions.

    Returns
    -------
    X : (N, 3) ndarray
        NaN rows where the rays are parallel (angle below 1e-9 rad) or the
        point lies behind either camera.
    """
    a = np.asarray(d_fixed, dtype=np.float64)
    b = np.asarray(d_other, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"d_fixed and d_other must have one shape (N, 3), got {a.shape}, {b.shape}")
    c0 = np.asarray(C_fixed, dtype=np.float64).reshape(3)
    c1 = np.asarray(C_other, dtype=np.float64).reshape(3)
    w = c0 - c1
    ab = np.sum(a * b, axis=1)
    denom = 1.0 - ab**2
    wa, wb = w @ a.T, w @ b.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (ab * wb - wa) / denom
        s = (wb - ab * wa) / denom
    bad = (denom < 1e-18) | ~(t > 0) | ~(s > 0)
    X = c0 + t[:, None] * a
    X[bad] = np.nan
    return X


def centre_from_lines(points, directions, *, C0=None, trim=3.0, iterations=3):
    """The point ``C`` closest to lines ``Z_k + t u_k`` (angular least squares, robust).

    The distance of ``C`` from a line, ``||(I - u_k u_k^T)(C - Z_k)||``, is
    linear in ``C``; we minimise the sum of the squared distances divided by
    ``||C - Z_k||^2`` (angular errors seen from ``C``, so far points do not
    dominate), a 3 x 3 normal system. The weights use the previous estimate
    (``C0``, then each iterate); lines whose angular error exceeds ``trim``
    times the median are dropped in the next iterate (outliers).

    Parameters
    ----------
    points : (N, 3) array_like
        A point ``Z_k`` of each line (rows with NaN are ignored).
    directions : (N, 3) array_like
        Unit directions ``u_k``.
    C0 : (3,) array_like, optional
        Starting estimate for the weights (default: unweighted first pass).
    trim : float, optional
        Outlier cut, in medians of the angular error (> 1).
    iterations : int, optional
        Reweighting passes (>= 1).

    Returns
    -------
    C : (3,) ndarray
    info : dict
        ``points`` used in the last pass, ``median_angle`` (rad) there, and
        ``condition`` of the 3 x 3 normal matrix (large: the lines do not fix
        every direction of ``C``).
    """
    Z = np.asarray(points, dtype=np.float64)
    u = np.asarray(directions, dtype=np.float64)
    if Z.ndim != 2 or Z.shape[1] != 3 or u.shape != Z.shape:
        raise ValueError(f"points and directions must have one shape (N, 3), got {Z.shape}, {u.shape}")
    if not trim > 1:
        raise ValueError(f"trim must be > 1, got {trim!r}")
    if int(iterations) < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations!r}")
    ok = np.all(np.isfinite(Z), axis=1) & np.all(np.isfinite(u), axis=1)
    Z, u = Z[ok], u[ok]
    if len(Z) < 3:
        raise ValueError(f"a centre needs at least 3 finite points, got {len(Z)}")
    # projectors orthogonal to the lines, P_k = I - u_k u_k^T, applied without forming the (N, 3, 3) stack;
    # the sums over the lines as (3, N) @ (N, k) products (einsum with three operands was 3x slower)
    uZ = np.einsum("ni,ni->n", u, Z)
    C = None if C0 is None else np.asarray(C0, dtype=np.float64).reshape(3)
    use = np.ones(len(Z), bool)
    cond, med = float("inf"), float("nan")
    for _ in range(int(iterations)):
        if C is None:
            w = use.astype(np.float64)
        else:
            r = Z - C
            rr = np.einsum("ni,ni->n", r, r)
            w = np.where(use, 1.0 / np.maximum(rr, 1e-300), 0.0)
        wu = u * w[:, None]
        A = w.sum() * np.eye(3) - wu.T @ u
        b = w @ Z - (wu * uZ[:, None]).sum(axis=0)
        cond = float(np.linalg.cond(A))
        C = np.linalg.solve(A, b)
        r = Z - C
        ur = np.einsum("ni,ni->n", u, r)
        perp = r - ur[:, None] * u  # P_k r_k (not from ||r||^2 - (u.r)^2: that cancels for small angles)
        angle = np.sqrt(np.einsum("ni,ni->n", perp, perp) / np.maximum(np.einsum("ni,ni->n", r, r), 1e-300))
        med = float(np.median(angle[use]))
        use = angle <= trim * max(med, 1e-12)
    return C, {"points": int(np.count_nonzero(use)), "median_angle": med, "condition": cond}


def resect_centre(K, R, pixels, X, *, C0=None, trim=3.0, iterations=3):
    """Centre ``C`` whose rays through ``pixels`` pass closest to the points ``X``.

    The lines through ``X_k`` along the rays ``d_k`` (:func:`rays`) of the
    measured pixels all pass through the true centre; :func:`centre_from_lines`
    finds the point closest to them. ``K`` and ``R`` stay fixed (3.5.5 updates
    only the centre).

    Parameters
    ----------
    K, R : (3, 3) array_like
    pixels : (N, 2) array_like
        Measured pixels of the points in this camera.
    X : (N, 3) array_like
        3D points (rows with NaN are ignored).
    C0, trim, iterations : see :func:`centre_from_lines`.

    Returns
    -------
    C : (3,) ndarray
    info : dict, see :func:`centre_from_lines`.
    """
    x = _pixels(pixels)
    X = np.asarray(X, dtype=np.float64)
    if X.shape != (len(x), 3):
        raise ValueError(f"X must have shape ({len(x)}, 3) like pixels, got {X.shape}")
    return centre_from_lines(X, rays(K, R, x), C0=C0, trim=trim, iterations=iterations)


def retriangulate(X, P_before_i, P_before_j, P_after_i, P_after_j, xi, xj, *, rtol=1e-7):
    """Re-triangulate the correspondences still at their triangulated position.

    A row that equals the DLT triangulation (:func:`workers.geometry.triangulate`)
    of its measured pixels ``xi``, ``xj`` with the old cameras (to ``rtol``
    of its distance from the origin) was never repaired; after a centre update
    (3.5.5) it is triangulated again with the new cameras, so the data rows
    (2.50) follow the centres. Other rows (repaired by 3.5.6: they lie on the
    surface model, not at the measurement) are returned unchanged.

    Parameters
    ----------
    X : (M, 3) array_like
        Current points; the first ``N = len(xi)`` rows belong to the matches.
    P_before_i, P_before_j, P_after_i, P_after_j : (3, 4) array_like
        Camera matrices before and after the update.
    xi, xj : (N, 2) array_like
        Measured pixels of the matches, ``N <= M``.
    rtol : float, optional

    Returns
    -------
    X_new : (M, 3) ndarray
    changed : (M,) bool
        Rows that were re-triangulated.
    """
    X = np.asarray(X, dtype=np.float64)
    xi, xj = _pixels(xi, "xi"), _pixels(xj, "xj")
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"X must have shape (M, 3), got {X.shape}")
    n = len(xi)
    if len(xj) != n or n > len(X):
        raise ValueError(f"xi and xj must have one length <= len(X) = {len(X)}, got {len(xi)}, {len(xj)}")
    if not rtol > 0:
        raise ValueError(f"rtol must be > 0, got {rtol!r}")
    old = triangulate(np.asarray(P_before_i, float), np.asarray(P_before_j, float), xi, xj)
    with np.errstate(invalid="ignore"):
        sel = np.linalg.norm(X[:n] - old, axis=1) <= rtol * (1.0 + np.linalg.norm(old, axis=1))
    out = X.copy()
    changed = np.zeros(len(X), bool)
    idx = np.flatnonzero(sel)
    if idx.size:
        new = triangulate(np.asarray(P_after_i, float), np.asarray(P_after_j, float), xi[idx], xj[idx])
        good = np.all(np.isfinite(new), axis=1)
        out[idx[good]] = new[good]
        changed[idx[good]] = True
    return out, changed


def surface_points(K, R, C, depth, valid, pixels):
    """3D points of a depth map at sub-pixel positions, ``X = C + lambda R^T K^-1 x`` (2.5).

    ``lambda`` is the bilinear interpolation of the 4 pixels around each
    position; NaN rows where one of them is not ``valid`` or outside.

    Parameters
    ----------
    K, R, C : camera (``C`` (3,))
    depth : (H, W) array_like
        z-depths.
    valid : (H, W) array_like of bool
        Pixels whose depth may be used (e.g. ``v = 2``).
    pixels : (N, 2) array_like

    Returns
    -------
    X : (N, 3) ndarray
    """
    depth = np.asarray(depth, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    if depth.ndim != 2 or valid.shape != depth.shape:
        raise ValueError(f"depth and valid must be (H, W) of one shape, got {depth.shape}, {valid.shape}")
    x = _pixels(pixels)
    H, W = depth.shape
    with np.errstate(invalid="ignore"):
        x0 = np.floor(x[:, 0])
        y0 = np.floor(x[:, 1])
    ok = np.isfinite(x0) & np.isfinite(y0) & (x0 >= 0) & (x0 + 1 < W) & (y0 >= 0) & (y0 + 1 < H)
    lam = np.full(len(x), np.nan)
    i0 = np.where(ok, x0, 0).astype(np.int64)
    j0 = np.where(ok, y0, 0).astype(np.int64)
    fx, fy = x[:, 0] - i0, x[:, 1] - j0
    acc = np.zeros(len(x))
    for dj, di, w in ((0, 0, (1 - fx) * (1 - fy)), (0, 1, fx * (1 - fy)), (1, 0, (1 - fx) * fy), (1, 1, fx * fy)):
        jj, ii = j0 + dj, i0 + di
        ok &= valid[jj, ii] & (depth[jj, ii] > 0)
        acc += w * depth[jj, ii]
    lam[ok] = acc[ok]
    ray = _homogeneous_times(x, np.linalg.inv(np.asarray(K, dtype=np.float64)).T @ np.asarray(R, dtype=np.float64))
    return np.asarray(C, dtype=np.float64).reshape(1, 3) + lam[:, None] * ray
