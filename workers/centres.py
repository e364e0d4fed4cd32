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
  ones, 3.5.6, are left to the repair);
* :func:`keep_gauge` -- the common translation and scale of the estimated
  centres, which no image determines, taken from the input centres;
* :func:`resection_step` -- the step of the depth task: every resected
  camera's centre from the lines of all its pairs.
"""

from __future__ import annotations

import logging
import threading
from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np

__all__ = ["resection_step", "rays", "closest_points_on_rays", "centre_from_lines", "resect_centre", "retriangulate",
           "surface_points", "keep_gauge"]

log = logging.getLogger(__name__)


def _pixels(pixels, name="pixels"):
    x = np.asarray(pixels, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {x.shape}")
    return x


# compiled kernels (numba, GIL released: the resection runs the cameras in parallel threads); element by
# element the same operations as the numpy expressions they replace, without their (N, 3) temporaries

_SUM_BLOCK = 4096  # rows summed into a partial sum before it is added to the total (rounding ~ block + N / block)


@numba.njit(nogil=True, cache=True)
def _rays_kernel(x, M, out):  # pragma: no cover - compiled
    for n in range(x.shape[0]):
        d0 = x[n, 0] * M[0, 0] + x[n, 1] * M[1, 0] + M[2, 0]
        d1 = x[n, 0] * M[0, 1] + x[n, 1] * M[1, 1] + M[2, 1]
        d2 = x[n, 0] * M[0, 2] + x[n, 1] * M[1, 2] + M[2, 2]
        s = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        out[n, 0] = d0 / s
        out[n, 1] = d1 / s
        out[n, 2] = d2 / s


@numba.njit(nogil=True, cache=True)
def _surface_points_kernel(x, depth, valid, M, C, out):  # pragma: no cover - compiled
    H, W = depth.shape
    for n in range(x.shape[0]):
        xu, xv = x[n, 0], x[n, 1]
        x0, y0 = np.floor(xu), np.floor(xv)
        lam = np.nan
        if np.isfinite(x0) and np.isfinite(y0) and x0 >= 0 and x0 + 1 < W and y0 >= 0 and y0 + 1 < H:
            i0, j0 = int(x0), int(y0)
            fx, fy = xu - i0, xv - j0
            d00, d01 = np.float64(depth[j0, i0]), np.float64(depth[j0, i0 + 1])
            d10, d11 = np.float64(depth[j0 + 1, i0]), np.float64(depth[j0 + 1, i0 + 1])
            if (valid[j0, i0] and valid[j0, i0 + 1] and valid[j0 + 1, i0] and valid[j0 + 1, i0 + 1]
                    and d00 > 0 and d01 > 0 and d10 > 0 and d11 > 0):
                lam = (1 - fx) * (1 - fy) * d00
                lam += fx * (1 - fy) * d01
                lam += (1 - fx) * fy * d10
                lam += fx * fy * d11
        for k in range(3):
            out[n, k] = C[k] + lam * (xu * M[0, k] + xv * M[1, k] + M[2, k])


@numba.njit(nogil=True, cache=True)
def _line_sums(Z, u, use, C, weighted):  # pragma: no cover - compiled
    """``(sum w, sum w u u^T (6: 00 01 02 11 12 22), sum w Z (3), sum w (u.Z) u (3))`` over ``use`` rows."""
    tot = np.zeros(13)
    part = np.zeros(13)
    n = Z.shape[0]
    for b0 in range(0, n, _SUM_BLOCK):
        part[:] = 0.0
        for i in range(b0, min(b0 + _SUM_BLOCK, n)):
            if not use[i]:
                continue
            if weighted:
                r0, r1, r2 = Z[i, 0] - C[0], Z[i, 1] - C[1], Z[i, 2] - C[2]
                w = 1.0 / max(r0 * r0 + r1 * r1 + r2 * r2, 1e-300)
            else:
                w = 1.0
            u0, u1, u2 = u[i, 0], u[i, 1], u[i, 2]
            wu0, wu1, wu2 = w * u0, w * u1, w * u2
            uz = u0 * Z[i, 0] + u1 * Z[i, 1] + u2 * Z[i, 2]
            part[0] += w
            part[1] += wu0 * u0
            part[2] += wu0 * u1
            part[3] += wu0 * u2
            part[4] += wu1 * u1
            part[5] += wu1 * u2
            part[6] += wu2 * u2
            part[7] += w * Z[i, 0]
            part[8] += w * Z[i, 1]
            part[9] += w * Z[i, 2]
            part[10] += wu0 * uz
            part[11] += wu1 * uz
            part[12] += wu2 * uz
        tot += part
    return tot


@numba.njit(nogil=True, cache=True)
def _line_angles(Z, u, ok, C, angle):  # pragma: no cover - compiled
    """Angle (rad) seen from ``C`` between each line and its point; NaN where not ``ok``."""
    for i in range(Z.shape[0]):
        if not ok[i]:
            angle[i] = np.nan
            continue
        r0, r1, r2 = Z[i, 0] - C[0], Z[i, 1] - C[1], Z[i, 2] - C[2]
        ur = u[i, 0] * r0 + u[i, 1] * r1 + u[i, 2] * r2
        p0, p1, p2 = r0 - ur * u[i, 0], r1 - ur * u[i, 1], r2 - ur * u[i, 2]
        angle[i] = np.sqrt((p0 * p0 + p1 * p1 + p2 * p2) / max(r0 * r0 + r1 * r1 + r2 * r2, 1e-300))


@numba.njit(nogil=True, cache=True)
def _finite_rows(Z, u, ok):  # pragma: no cover - compiled
    """``ok[i]``: the six numbers of row ``i`` of ``Z`` and ``u`` are finite; returns their count."""
    n = 0
    for i in range(Z.shape[0]):
        f = (np.isfinite(Z[i, 0]) and np.isfinite(Z[i, 1]) and np.isfinite(Z[i, 2])
             and np.isfinite(u[i, 0]) and np.isfinite(u[i, 1]) and np.isfinite(u[i, 2]))
        ok[i] = f
        n += f
    return n


@numba.njit(nogil=True, cache=True)
def _gather(values, use, out):  # pragma: no cover - compiled
    """``values[use]`` into ``out[:n]``; returns ``n``."""
    n = 0
    for i in range(values.shape[0]):
        if use[i]:
            out[n] = values[i]
            n += 1
    return n


@numba.njit(nogil=True, cache=True)
def _cut(angle, ok, limit, use):  # pragma: no cover - compiled
    """``use = ok & (angle <= limit)`` in place; returns the count."""
    n = 0
    for i in range(angle.shape[0]):
        f = ok[i] and angle[i] <= limit
        use[i] = f
        n += f
    return n


def _median_in_place(a):
    """``np.median(a)`` of a non-empty 1-D float array, partitioning ``a`` itself (no copy)."""
    n = a.shape[0]
    h = n // 2
    if n % 2:
        a.partition(h)
        return float(a[h])
    a.partition((h - 1, h))
    return float((a[h - 1] + a[h]) / 2)


@numba.njit(nogil=True, cache=True, inline="always")
def _unit_row(x, P, r):  # pragma: no cover - compiled
    """Row ``x P[2] - P[r]`` of the DLT system, divided by its norm."""
    a0, a1, a2, a3 = x * P[2, 0] - P[r, 0], x * P[2, 1] - P[r, 1], x * P[2, 2] - P[r, 2], x * P[2, 3] - P[r, 3]
    s = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3)
    return a0 / s, a1 / s, a2 / s, a3 / s


@numba.njit(nogil=True, cache=True, inline="always")
def _dlt(P1, P2, xa, ya, xb, yb):  # pragma: no cover - compiled
    """:func:`workers.geometry.triangulate` of one match, the same operations (no arrays); returns x, y, z."""
    p0, p1, p2, p3 = _unit_row(xa, P1, 0)
    q0, q1, q2, q3 = _unit_row(ya, P1, 1)
    s0, s1, s2, s3 = _unit_row(xb, P2, 0)
    t0, t1, t2, t3 = _unit_row(yb, P2, 1)
    m00 = p0 * p0 + q0 * q0 + s0 * s0 + t0 * t0
    m01 = p0 * p1 + q0 * q1 + s0 * s1 + t0 * t1
    m02 = p0 * p2 + q0 * q2 + s0 * s2 + t0 * t2
    m10 = p1 * p0 + q1 * q0 + s1 * s0 + t1 * t0
    m11 = p1 * p1 + q1 * q1 + s1 * s1 + t1 * t1
    m12 = p1 * p2 + q1 * q2 + s1 * s2 + t1 * t2
    m20 = p2 * p0 + q2 * q0 + s2 * s0 + t2 * t0
    m21 = p2 * p1 + q2 * q1 + s2 * s1 + t2 * t1
    m22 = p2 * p2 + q2 * q2 + s2 * s2 + t2 * t2
    r0 = -(p0 * p3 + q0 * q3 + s0 * s3 + t0 * t3)
    r1 = -(p1 * p3 + q1 * q3 + s1 * s3 + t1 * t3)
    r2 = -(p2 * p3 + q2 * q3 + s2 * s3 + t2 * t3)
    c00 = m11 * m22 - m12 * m21  # the cofactors as cross products of M's rows (M symmetric)
    c01 = m12 * m20 - m10 * m22
    c02 = m10 * m21 - m11 * m20
    det = m00 * c00 + m01 * c01 + m02 * c02
    c10 = m21 * m02 - m22 * m01
    c11 = m22 * m00 - m20 * m02
    c12 = m20 * m01 - m21 * m00
    c20 = m01 * m12 - m02 * m11
    c21 = m02 * m10 - m00 * m12
    c22 = m00 * m11 - m01 * m10
    return ((c00 * r0 + c10 * r1 + c20 * r2) / det, (c01 * r0 + c11 * r1 + c21 * r2) / det,
            (c02 * r0 + c12 * r1 + c22 * r2) / det)


@numba.njit(nogil=True, cache=True)
def _retriangulate_kernel(X, Pbi, Pbj, Pai, Paj, xi, xj, rtol, out, changed):  # pragma: no cover - compiled
    for n in range(xi.shape[0]):
        o0, o1, o2 = _dlt(Pbi, Pbj, xi[n, 0], xi[n, 1], xj[n, 0], xj[n, 1])
        e0, e1, e2 = X[n, 0] - o0, X[n, 1] - o1, X[n, 2] - o2
        if not np.sqrt(e0 * e0 + e1 * e1 + e2 * e2) <= rtol * (1.0 + np.sqrt(o0 * o0 + o1 * o1 + o2 * o2)):
            continue
        q0, q1, q2 = _dlt(Pai, Paj, xi[n, 0], xi[n, 1], xj[n, 0], xj[n, 1])
        if np.isfinite(q0) and np.isfinite(q1) and np.isfinite(q2):
            out[n, 0], out[n, 1], out[n, 2] = q0, q1, q2
            changed[n] = True


def _out_array(out, n):
    if out is None:
        return np.empty((n, 3))
    if not (isinstance(out, np.ndarray) and out.shape == (n, 3) and out.dtype == np.float64
            and out.flags.c_contiguous and out.flags.writeable):
        raise ValueError(f"out must be a writeable C-contiguous float64 array of shape ({n}, 3), got "
                         f"{getattr(out, 'shape', None)} {getattr(out, 'dtype', type(out).__name__)}")
    return out


def rays(K, R, pixels, *, out=None):
    """Unit ray directions ``R^T K^-1 (u, v, 1)^T`` of pixels, eq. (2.5).

    Parameters
    ----------
    K, R : (3, 3) array_like
    pixels : (N, 2) array_like
        Pixel coordinates (x right, y down).
    out : (N, 3) float64 C-contiguous ndarray, optional
        Written and returned instead of a new array.

    Returns
    -------
    d : (N, 3) ndarray, unit length, pointing in front of the camera.
    """
    x = _pixels(pixels)
    d = _out_array(out, len(x))
    M = np.linalg.inv(np.asarray(K, dtype=np.float64)).T @ np.asarray(R, dtype=np.float64)
    _rays_kernel(x, M, d)
    return d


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
    Z, u = np.ascontiguousarray(Z), np.ascontiguousarray(u)
    ok = np.empty(len(Z), bool)
    n_ok = int(_finite_rows(Z, u, ok))
    if n_ok < 3:
        raise ValueError(f"a centre needs at least 3 finite points, got {n_ok}")
    # projectors orthogonal to the lines, P_k = I - u_k u_k^T, applied without forming the (N, 3, 3) stack:
    # the sums over the lines in one compiled pass (blocked partial sums), no (N, 3) temporaries; the
    # selection and the median's copy in compiled passes over reused buffers
    C = None if C0 is None else np.asarray(C0, dtype=np.float64).reshape(3)
    use, n_use = ok.copy(), n_ok
    angle, chosen = np.empty(len(Z)), np.empty(len(Z))
    cond, med = float("inf"), float("nan")
    for _ in range(int(iterations)):
        s = _line_sums(Z, u, use, np.zeros(3) if C is None else C, C is not None)
        S = np.array([[s[1], s[2], s[3]], [s[2], s[4], s[5]], [s[3], s[5], s[6]]])
        A = s[0] * np.eye(3) - S
        b = s[7:10] - s[10:13]
        cond = float(np.linalg.cond(A))
        C = np.linalg.solve(A, b)
        _line_angles(Z, u, ok, C, angle)  # ||P_k r_k|| / ||r_k|| (not from ||r||^2 - (u.r)^2: that cancels)
        med = _median_in_place(chosen[:_gather(angle, use, chosen)]) if n_use else float("nan")
        n_use = int(_cut(angle, ok, trim * max(med, 1e-12), use))
    return C, {"points": n_use, "median_angle": med, "condition": cond}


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
    Ps = []
    for name, P in (("P_before_i", P_before_i), ("P_before_j", P_before_j), ("P_after_i", P_after_i),
                    ("P_after_j", P_after_j)):
        P = np.ascontiguousarray(P, dtype=np.float64)
        if P.shape != (3, 4):
            raise ValueError(f"{name} must have shape (3, 4), got {P.shape}")
        Ps.append(P)
    out = np.array(X, dtype=np.float64, order="C")  # a copy
    changed = np.zeros(len(X), bool)
    # both DLTs (depfusion.workers.geometry.triangulate, the same operations) in one compiled pass per match
    _retriangulate_kernel(out, *Ps, np.ascontiguousarray(xi), np.ascontiguousarray(xj), float(rtol), out, changed)
    return out, changed


def surface_points(K, R, C, depth, valid, pixels, *, out=None):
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
    out : (N, 3) float64 C-contiguous ndarray, optional
        Written and returned instead of a new array.

    Returns
    -------
    X : (N, 3) ndarray
    """
    depth = np.asarray(depth)
    if depth.dtype not in (np.float32, np.float64):
        depth = depth.astype(np.float64)
    depth = np.ascontiguousarray(depth)
    valid = np.ascontiguousarray(valid, dtype=bool)
    if depth.ndim != 2 or valid.shape != depth.shape:
        raise ValueError(f"depth and valid must be (H, W) of one shape, got {depth.shape}, {valid.shape}")
    x = _pixels(pixels)
    out = _out_array(out, len(x))
    M = np.linalg.inv(np.asarray(K, dtype=np.float64)).T @ np.asarray(R, dtype=np.float64)
    _surface_points_kernel(x, depth, valid, M, np.asarray(C, dtype=np.float64).reshape(3), out)  # one pass
    return out


def keep_gauge(centres, reference):
    """``centres`` moved by the common translation and scale that fit them best to ``reference``.

    With the rotations and internal parameters given, images fix the camera
    centres (and the surface with them) only up to one translation and one
    scale: the data of 2.1.2 are the same for ``s C + t``. When every centre
    is estimated (3.5.5), nothing else holds that gauge, so it is taken from
    the input: the ``s, t`` minimising ``sum_k ||s C_k + t - C0_k||^2`` (the
    mean centre of the input kept, and the scale that agrees with it best)
    are applied. One camera keeps its reference centre.

    Parameters
    ----------
    centres : (N, 3) array_like
        The estimated centres.
    reference : (N, 3) array_like
        The input centres of the same cameras.

    Returns
    -------
    centres : (N, 3) ndarray
    scale : float
        ``s`` (1 for one camera).
    """
    C = np.asarray(centres, dtype=np.float64)
    C0 = np.asarray(reference, dtype=np.float64)
    if C.ndim != 2 or C.shape[1] != 3 or C0.shape != C.shape:
        raise ValueError(f"centres and reference must have one shape (N, 3), got {C.shape}, {C0.shape}")
    if len(C) == 0:
        return C.copy(), 1.0
    a = C - C.mean(axis=0)
    b = C0 - C0.mean(axis=0)
    spread = float(np.sum(a * a))
    scale = float(np.sum(a * b)) / spread if spread > 0 else 1.0
    return C0.mean(axis=0) + scale * a, scale


def resection_step(cameras, views, depths, visibilities, links, *, main, threads=1):
    """New centres of ``cameras`` from the lines their matches put them on (ours, 3.5.5).

    For a match of a pair (i, j) with measured pixels x_i, x_j and the fused
    depths (data pixels only, v = 2) with the centres fixed:

    * when i is main, i's own surface point ``C_i + o`` (``o = lambda_i R_i^T K_i^-1 x_i``)
      must lie on j's ray through x_j: ``C_i`` on the line through ``C_j - o``
      along that ray (every partner; the only one for a supporting j);
    * when j is main, j's surface point at x_j must lie on i's ray through
      x_i: ``C_i`` on the line through that point along i's ray (resection;
      the only one for a supporting i, whose centre the main cameras' surface holds).

    Each centre is :func:`centre_from_lines` of its lines, formed as the old
    centre plus the change. A camera with too few lines keeps its centre (a
    warning is logged).

    Parameters
    ----------
    cameras : sequence of str
        The cameras to resect.
    views : dict of Camera-like
        ``K``, ``R``, ``C`` of every camera the links name (the centres of the last depth step).
    depths, visibilities : dict of (H, W) arrays
        The main cameras' depths and labels among ``cameras`` and their partners.
    links : dict
        Per camera of ``cameras``, its pairs as ``(j, x_i, x_j)``: the other camera and the measured
        pixels (N, 2) float64 on each side.
    main : collection of str
        The main cameras.
    threads : int
        Cameras resected in parallel (the kernels release the GIL).

    Returns
    -------
    centres : dict of (3,) float64
        The new centres.
    info : dict of dict
        Per camera, :func:`centre_from_lines`' receipt ({} when it kept its centre).
    """
    zero = np.zeros(3)
    valid = {c: v == 2 for c, v in visibilities.items()}
    buffers = threading.local()  # each thread's lines, reused for its next camera (fresh pages fault: ~1 ms/MB)

    def size(i):
        return sum(len(xi) * ((i in main) + (j in main)) for j, xi, _ in links[i])

    n_most = max(size(i) for i in cameras) if cameras else 0

    def lines(n):
        ZU = getattr(buffers, "ZU", None)
        if ZU is None:
            ZU = buffers.ZU = np.empty((2, n_most, 3))
        return ZU[0, :n], ZU[1, :n]

    def resect(i):
        ci = views[i]
        Z, U = lines(size(i))  # the lines, written in place (no concatenation)
        r0 = 0
        for j, xi, xj in links[i]:
            cj = views[j]
            if i in main:
                r1 = r0 + len(xi)
                o = surface_points(ci.K, ci.R, zero, depths[i], valid[i], xi, out=Z[r0:r1])
                np.subtract(np.asarray(cj.C, np.float64), o, out=o)
                rays(cj.K, cj.R, xj, out=U[r0:r1])
                r0 = r1
            if j in main:
                r1 = r0 + len(xi)
                surface_points(cj.K, cj.R, cj.C, depths[j], valid[j], xj, out=Z[r0:r1])
                rays(ci.K, ci.R, xi, out=U[r0:r1])
                r0 = r1
        try:
            return centre_from_lines(Z, U, C0=ci.C)
        except ValueError as exc:  # too few points: keep the centre
            log.warning("centre of %s not resected: %s", i, exc)
            return np.asarray(ci.C, np.float64), {}

    with ThreadPoolExecutor(max(1, int(threads))) as pool:
        results = list(pool.map(resect, cameras))
    # the old centre plus the change (C itself can differ from it in the last bit)
    new = {i: views[i].C + (C - views[i].C) for i, (C, _) in zip(cameras, results)}
    info = {i: r for i, (_, r) in zip(cameras, results)}
    return new, info
