"""Ray casting of analytic primitives, procedural and photo texture, and shading.

Pure numpy kernels for synthetic scenes with exact ground truth: arrays in,
arrays out, no I/O. Conventions follow the thesis, section 2.1.1: a camera is
``P = K R [I | -C]`` (eq. (2.10)), and the optical ray of pixel ``x`` is
``X = C + lambda R^T K^-1 x`` (eq. (2.5)). :func:`pixel_rays` returns exactly
these directions ``R^T K^-1 x``, whose camera-frame z-component is 1, so the ray
parameter of a hit *is* its z-depth ``lambda``.

Primitives are closed solids, each with an analytic ray intersection:

* :class:`Polyhedron` -- a convex polyhedron (boxes, prism and pyramid roofs,
  ground slabs): exact slab test against its face planes.
* :class:`Sphere` -- closed-form quadratic.
* :class:`HeightField`, :class:`Revolution`, :class:`Torus` -- a signed
  function ``f`` (> 0 outside, 0 on the surface) with a Lipschitz bound along
  the ray; vectorised sphere tracing (never steps past the first root) then
  Newton refinement to ``|f| < 1e-12`` (relative to the scene scale).

The nearest hit over all primitives wins (:func:`cast`). Every primitive also
triangulates itself (``mesh(tolerance)``) with all vertices exactly on the
surface and chord deviation below ``tolerance`` (a bound from the curvature).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from .photo_texture import PhotoMaterial, photo_albedo

__all__ = [
    "Material",
    "PhotoMaterial",
    "Polyhedron",
    "Sphere",
    "HeightField",
    "Revolution",
    "Torus",
    "box",
    "gable_roof",
    "pyramid_roof",
    "look_at",
    "arc_cameras",
    "orbit_cameras",
    "pixel_rays",
    "cast",
    "surface_normals",
    "value_noise",
    "albedo",
    "shade",
    "render",
    "sample_footprint",
    "depth_map",
    "scene_mesh",
]

_log = logging.getLogger(__name__)
_CHUNK = 65536  # rays per chunk: keeps the working set in cache


# ---------------------------------------------------------------------------
# materials and texture


@dataclass(frozen=True)
class Material:
    """Surface colour: a base RGB in [0, 1] modulated by fractal value noise.

    ``scale`` is the size in world units of the finest noise cell; the texture
    is a function of the world point only, so it is multi-view consistent.
    ``contrast`` in [0, 1] is how much the noise darkens the base colour.
    """

    colour: tuple[float, float, float]
    scale: float = 0.02
    contrast: float = 0.75


def _mix(h):
    h = (h ^ (h >> 13)) * 1274126177
    return (h ^ (h >> 16)) & 4095


def value_noise(points, *, frequency=1.0, seed=0):
    """Smooth 3-D value noise in [0, 1] (hashed lattice values, smoothstep-trilinear).

    Parameters
    ----------
    points : (N, 3) array_like
        World points.
    frequency : float
        Lattice cells per world unit.
    seed : int
        Selects the lattice values.

    Returns
    -------
    noise : (N,) ndarray
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if not frequency > 0:
        raise ValueError(f"frequency must be positive, got {frequency}")
    table = np.random.default_rng([int(seed) & 0xFFFFFFFF, 77]).random(4096)
    out = np.empty(len(points))
    salt = (int(seed) & 0xFFFF) * 2654435761
    for c0 in range(0, len(points), _CHUNK):
        p = points[c0 : c0 + _CHUNK].T * frequency
        i = np.floor(p)
        f = p - i
        s = f * f * (3.0 - 2.0 * f)
        i = i.astype(np.int64)
        hx = (i[0] * 73856093, (i[0] + 1) * 73856093)
        hy = (i[1] * 19349663, (i[1] + 1) * 19349663)
        hz = (i[2] * 83492791 ^ salt, (i[2] + 1) * 83492791 ^ salt)
        sx, sy, sz = s
        planes = []
        for a in (0, 1):
            rows = []
            for b in (0, 1):
                hab = hx[a] ^ hy[b]
                v0 = table[_mix(hab ^ hz[0])]
                v1 = table[_mix(hab ^ hz[1])]
                rows.append(v0 + sz * (v1 - v0))
            planes.append(rows[0] + sy * (rows[1] - rows[0]))
        out[c0 : c0 + _CHUNK] = planes[0] + sx * (planes[1] - planes[0])
    return out


def albedo(points, material_index, materials, *, seed=0, normals=None, footprint=None):
    """Surface colour at world points: procedural, or from a photograph.

    A :class:`Material`: three octaves of :func:`value_noise` (cells of 1,
    2.7 and 7 times the material's ``scale``) modulate the base colour; the
    coarsest also shifts the hue a little. A :class:`PhotoMaterial`:
    :func:`workers.texture.photo_albedo` (the photo mapped by world
    position, mip-mapped at ``footprint``).

    Parameters
    ----------
    points : (N, 3) array_like
        World points on surfaces.
    material_index : (N,) array_like of int
        Index into ``materials`` per point.
    materials : sequence of Material or PhotoMaterial
    seed : int
    normals : (N, 3) array_like, optional
        Unit surface normals (needed by tri-planar photo materials only).
    footprint : (N,) array_like, optional
        World size of an image sample on the surface (photo materials only).

    Returns
    -------
    rgb : (N, 3) ndarray in [0, 1]
    """
    points = np.asarray(points, dtype=np.float64)
    material_index = np.asarray(material_index).reshape(-1)
    if material_index.shape[0] != points.shape[0]:
        raise ValueError("material_index must have one entry per point")
    out = np.zeros((len(points), 3))
    for m, mat in enumerate(materials):
        sel = np.nonzero(material_index == m)[0]
        if sel.size == 0:
            continue
        X = points[sel]
        if isinstance(mat, PhotoMaterial):
            out[sel] = photo_albedo(X, mat, normals=None if normals is None else np.asarray(normals)[sel],
                                    footprint=None if footprint is None else np.asarray(footprint)[sel])
            continue
        base = 1.0 / mat.scale
        coarse = value_noise(X, frequency=base / 7.0, seed=seed + 11 * m + 2)
        n = (
            0.45 * value_noise(X, frequency=base, seed=seed + 11 * m)
            + 0.35 * value_noise(X, frequency=base / 2.7, seed=seed + 11 * m + 1)
            + 0.20 * coarse
        )
        hue = coarse - 0.5
        colour = np.asarray(mat.colour, dtype=np.float64)[None, :] * (1.0 + 0.35 * hue[:, None] * np.array([1.0, -0.4, -0.8]))
        shade_ = 1.0 - mat.contrast + mat.contrast * np.clip(0.5 + 2.5 * (n - 0.5), 0.0, 1.0)
        out[sel] = np.clip(colour * shade_[:, None], 0.0, 1.0)
    return out


# ---------------------------------------------------------------------------
# primitives


def _slab(origin, inv, lo, hi):
    """Entry and exit ray parameters of the box [lo, hi]; ``inv`` = 1 / dirs as (3, N) rows.

    Returns (t_near, t_far); the box is missed where t_near > t_far.
    """
    tn = None
    for k in range(3):
        with np.errstate(invalid="ignore"):
            a = (lo[k] - origin[k]) * inv[k]
            b = (hi[k] - origin[k]) * inv[k]
        lo_k = np.fmin(a, b)  # fmin/fmax: a nan (0 * inf, ray in the slab plane) counts as unbounded
        hi_k = np.fmax(a, b)
        if tn is None:
            tn, tf = lo_k, hi_k
        else:
            tn = np.fmax(tn, lo_k)
            tf = np.fmin(tf, hi_k)
    tn = np.where(np.isnan(tn), -np.inf, tn)
    tf = np.where(np.isnan(tf), np.inf, tf)
    return tn, tf


class _Primitive:
    """A closed solid: ``bounds`` (2, 3) box; ``intersect(origin, dirs (M, 3), t_lo, t_hi)`` the first
    entry parameter per ray (``inf`` = miss), given the rays' entry/exit of the box (``t_hi`` may be
    cut to the nearest hit so far); ``normal(points (M, 3))`` outward unit normals;
    ``mesh(tolerance)`` vertices on the surface and outward triangles."""

    material: int

    def bounds(self) -> np.ndarray:  # (2, 3)
        raise NotImplementedError

    def intersect(self, origin, dirs, t_lo, t_hi):  # (M,) ray parameter, inf = miss
        raise NotImplementedError

    def normal(self, points):  # (M, 3) outward unit normals
        raise NotImplementedError

    def mesh(self, tolerance):  # (V, 3) float, (F, 3) int
        raise NotImplementedError


@dataclass(frozen=True)
class Polyhedron(_Primitive):
    """A convex polyhedron given by vertices and outward (counter-clockwise) polygon faces."""

    vertices: np.ndarray
    faces: tuple[tuple[int, ...], ...]
    material: int = 0
    normals: np.ndarray = field(init=False, repr=False)
    offsets: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        V = np.asarray(self.vertices, dtype=np.float64)
        object.__setattr__(self, "vertices", V)
        normals, offsets = [], []
        centre = V.mean(axis=0)
        for face in self.faces:
            P = V[list(face)]
            n = np.zeros(3)
            for k in range(len(P)):  # Newell's method
                n += np.cross(P[k], P[(k + 1) % len(P)])
            norm = np.linalg.norm(n)
            if norm == 0:
                raise ValueError(f"faces: degenerate face {face}")
            n /= norm
            d = float(n @ P.mean(axis=0))
            if n @ centre > d:
                raise ValueError(f"faces: face {face} is not counter-clockwise seen from outside")
            normals.append(n)
            offsets.append(d)
        object.__setattr__(self, "normals", np.array(normals))
        object.__setattr__(self, "offsets", np.array(offsets))

    def bounds(self):
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    def intersect(self, origin, dirs, t_lo, t_hi):
        nd = self.normals @ dirs.T  # (F, M)
        no = (self.offsets - self.normals @ origin)[:, None]  # >= 0 when origin is inside the face's half-space
        with np.errstate(divide="ignore", invalid="ignore"):
            t = no / nd
        enter = np.where(nd < 0, t, -np.inf).max(axis=0)
        leave = np.where(nd > 0, t, np.inf).min(axis=0)
        parallel_out = ((nd == 0) & (no < 0)).any(axis=0)
        hit = (enter <= leave) & ~parallel_out & (enter > 0)
        return np.where(hit, enter, np.inf)

    def normal(self, points):
        dist = np.abs(self.normals @ points.T - self.offsets[:, None])
        return self.normals[np.argmin(dist, axis=0)]

    def mesh(self, tolerance):
        tris = [(f[0], f[k], f[k + 1]) for f in self.faces for k in range(1, len(f) - 1)]
        return self.vertices.copy(), np.array(tris, dtype=np.int64)


def box(lo, hi, *, material=0) -> Polyhedron:
    """Axis-aligned box [lo, hi]."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    if not (x0 < x1 and y0 < y1 and z0 < z1):
        raise ValueError(f"lo must be below hi on every axis: {lo} {hi}")
    V = [(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0), (x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)]
    F = ((0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7))
    return Polyhedron(np.array(V, float), F, material)


def gable_roof(lo, hi, height, *, axis=0, material=0) -> Polyhedron:
    """A triangular prism (ridged roof) on the rectangle [lo, hi] at z = lo[2], ridge along ``axis`` (0: x, 1: y)."""
    (x0, y0, z0), (x1, y1) = lo, hi[:2]
    if not (x0 < x1 and y0 < y1 and height > 0):
        raise ValueError(f"gable_roof: bad rectangle {lo} {hi} or height {height}")
    zt = z0 + height
    if axis == 0:
        ym = 0.5 * (y0 + y1)
        V = [(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0), (x0, ym, zt), (x1, ym, zt)]
        F = ((0, 3, 2, 1), (0, 1, 5, 4), (2, 3, 4, 5), (0, 4, 3), (1, 2, 5))
    elif axis == 1:
        xm = 0.5 * (x0 + x1)
        V = [(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0), (xm, y0, zt), (xm, y1, zt)]
        F = ((0, 3, 2, 1), (1, 2, 5, 4), (3, 0, 4, 5), (0, 1, 4), (2, 3, 5))
    else:
        raise ValueError(f"axis must be 0 or 1, got {axis}")
    return Polyhedron(np.array(V, float), F, material)


def pyramid_roof(lo, hi, height, *, material=0) -> Polyhedron:
    """A four-sided pyramid on the rectangle [lo, hi] at z = lo[2]."""
    (x0, y0, z0), (x1, y1) = lo, hi[:2]
    if not (x0 < x1 and y0 < y1 and height > 0):
        raise ValueError(f"pyramid_roof: bad rectangle {lo} {hi} or height {height}")
    V = [(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0), (0.5 * (x0 + x1), 0.5 * (y0 + y1), z0 + height)]
    F = ((0, 3, 2, 1), (0, 1, 4), (1, 2, 4), (2, 3, 4), (3, 0, 4))
    return Polyhedron(np.array(V, float), F, material)


@dataclass(frozen=True)
class Sphere(_Primitive):
    centre: tuple[float, float, float]
    radius: float
    material: int = 0

    def bounds(self):
        c = np.asarray(self.centre, float)
        return np.stack([c - self.radius, c + self.radius])

    def intersect(self, origin, dirs, t_lo, t_hi):
        oc = origin - np.asarray(self.centre, float)
        a = np.einsum("ij,ij->i", dirs, dirs)
        b = dirs @ oc
        c = oc @ oc - self.radius**2
        disc = b * b - a * c
        with np.errstate(invalid="ignore"):
            sq = np.sqrt(disc)
        # numerically stable nearer root: c / (-b + sq) == (-b - sq) / a
        with np.errstate(divide="ignore", invalid="ignore"):
            t = c / (-b + sq)
        return np.where((disc >= 0) & (t > 0), t, np.inf)

    def normal(self, points):
        n = points - np.asarray(self.centre, float)
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def mesh(self, tolerance):
        r = self.radius
        n = _segments(r, tolerance / 2)
        nlat = max(n // 2, 2)
        theta = np.linspace(0, np.pi, nlat + 1)[1:-1]
        phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
        T, Ph = np.meshgrid(theta, phi, indexing="ij")
        V = np.stack([np.sin(T) * np.cos(Ph), np.sin(T) * np.sin(Ph), np.cos(T)], axis=-1).reshape(-1, 3)
        V = np.vstack([[0, 0, 1.0], V, [0, 0, -1.0]]) * r + np.asarray(self.centre, float)
        F = _grid_faces(nlat - 1, n, wrap=True, offset=1)
        top = np.array([[0, 1 + k, 1 + (k + 1) % n] for k in range(n)])
        last = 1 + (nlat - 2) * n
        south = len(V) - 1
        bottom = np.array([[south, last + (k + 1) % n, last + k] for k in range(n)])
        return V, np.vstack([top, F, bottom])


def _segments(radius, tolerance):
    """Polygon sides so that a circle of ``radius`` deviates less than ``tolerance``."""
    if tolerance >= radius:
        return 8
    return max(8, int(math.ceil(math.pi / math.acos(1.0 - tolerance / radius))))


def _grid_faces(nrows, ncols, *, wrap=False, offset=0):
    """Triangles of a (nrows, ncols) vertex grid (row-major), optionally wrapping columns; outward if rows
    run against the first surface parameter as set up by the callers."""
    r, c = np.meshgrid(np.arange(nrows - 1), np.arange(ncols if wrap else ncols - 1), indexing="ij")
    c1 = (c + 1) % ncols if wrap else c + 1
    a = r * ncols + c + offset
    b = r * ncols + c1 + offset
    d = (r + 1) * ncols + c + offset
    e = (r + 1) * ncols + c1 + offset
    return np.concatenate([np.stack([a, d, b], -1).reshape(-1, 3), np.stack([b, d, e], -1).reshape(-1, 3)])


class _Implicit(_Primitive):
    """A solid ``f <= 0`` whose ``f`` has a bound along rays: safe stepping, then Newton.

    Along a ray ``f(t) = f(X(t))``. A step never passes the first root: it is
    the larger of the Lipschitz step ``f / L`` (``|f'| <= L``, sphere tracing)
    and, where a curvature bound ``f'' >= -c`` is known, the first root of
    ``f + f' s - c s^2 / 2`` (which converges quadratically, like Newton).
    Once ``f < 1e-5 * scale``, Newton iterations polish the root to
    ``|f| < 1e-12 * scale``.
    """

    max_steps = 300

    def value(self, points):  # (M,)
        raise NotImplementedError

    def gradient(self, points):  # (M, 3)
        raise NotImplementedError

    def value_grad(self, points):
        return self.value(points), self.gradient(points)

    def lipschitz(self, dirs):  # (M,) bound of |df/dt| along each ray
        raise NotImplementedError

    def curvature(self, dirs):  # (M,) c >= 0 with d2f/dt2 >= -c along each ray, or None
        return None

    def normal(self, points):
        g = self.value_grad(points)[1]
        return g / np.linalg.norm(g, axis=1, keepdims=True)

    def intersect(self, origin, dirs, t_lo, t_hi):
        scale = float(np.max(np.abs(self.bounds()))) + float(np.linalg.norm(origin))
        eps = 1e-5 * scale
        tol = 1e-12 * scale
        L = self.lipschitz(dirs)
        curv = self.curvature(dirs)
        t = np.maximum(t_lo, 0.0).astype(np.float64)
        out = np.full(len(dirs), np.inf)
        final = np.zeros(len(dirs), dtype=bool)  # converged to |f| < tol while stepping
        act = np.arange(len(dirs))
        for _ in range(self.max_steps):
            if act.size == 0:
                break
            ta = t[act]
            da = dirs[act]
            X = origin + ta[:, None] * da
            if curv is None:
                f = self.value(X)
                step = f / L[act]
            else:
                f, g = self.value_grad(X)
                fp = np.einsum("ij,ij->i", g, da)
                c = curv[act]
                sq = np.sqrt(fp * fp + 2.0 * c * np.maximum(f, 0.0))
                with np.errstate(divide="ignore", invalid="ignore"):
                    # first positive root of f + fp s - c s^2 / 2, written without cancellation
                    s2 = np.where(fp <= 0, 2.0 * f / (sq - fp), (fp + sq) / c)
                s2 = np.where(np.isnan(s2), 0.0, s2)
                step = np.maximum(f / L[act], s2)
            near = f < (eps if curv is None else tol)
            gone = ta > t_hi[act]
            done = near & ~gone
            out[act[done]] = ta[done]
            final[act[done & (np.abs(f) < tol)]] = True
            keep = ~near & ~gone
            act = act[keep]
            t[act] = ta[keep] + step[keep]
        if act.size:  # still stepping after max_steps: grazing rays, counted as misses
            _log.debug("%s: %d ray(s) did not converge in %d steps", type(self).__name__, act.size, self.max_steps)
        cand = np.nonzero(np.isfinite(out) & ~final)[0]
        if cand.size == 0:
            return out
        tc = out[cand]
        t0 = tc.copy()
        ok = np.zeros(cand.size, dtype=bool)
        act = np.arange(cand.size)
        for _ in range(8):  # Newton from the outside (f >= 0) to the first root
            X = origin + tc[act, None] * dirs[cand[act]]
            f, g = self.value_grad(X)
            conv = np.abs(f) < tol
            ok[act[conv]] = True
            act = act[~conv]
            if act.size == 0:
                break
            slope = np.einsum("ij,ij->i", g[~conv], dirs[cand[act]])
            with np.errstate(divide="ignore", invalid="ignore"):
                step = np.where(slope < 0, f[~conv] / slope, 0.0)
            tc[act] -= step
        ok &= (tc >= t0 - 1e-9 * scale) & (tc <= t_hi[cand] + eps)
        out[cand] = np.where(ok, tc, np.inf)
        return out


@dataclass(frozen=True)
class HeightField(_Implicit):
    """The solid under ``z = h(x, y)`` on a rectangle, down to ``z_bottom`` (with vertical walls).

    ``h = base + sum_i a_i exp(-|p - c_i|^2 / (2 s_i^2)) + sum_j b_j sin(k_j . p + phi_j)``
    with ``bumps`` rows ``(cx, cy, s, a)`` and ``waves`` rows ``(kx, ky, phi, b)``.
    """

    x_range: tuple[float, float]
    y_range: tuple[float, float]
    z_bottom: float
    base: float
    bumps: np.ndarray
    waves: np.ndarray
    material: int = 0
    _slope: float = field(init=False, repr=False)
    _curv: float = field(init=False, repr=False)
    _zrange: tuple = field(init=False, repr=False)

    def __post_init__(self):
        bumps = np.asarray(self.bumps, float).reshape(-1, 4)
        waves = np.asarray(self.waves, float).reshape(-1, 4)
        object.__setattr__(self, "bumps", bumps)
        object.__setattr__(self, "waves", waves)
        curv = float(np.sum(np.abs(bumps[:, 3]) / bumps[:, 2] ** 2) + np.sum(np.abs(waves[:, 3]) * (waves[:, 0] ** 2 + waves[:, 1] ** 2)))
        n = 801
        x = np.linspace(*self.x_range, n)
        y = np.linspace(*self.y_range, n)
        X, Y = np.meshgrid(x, y)
        h = self.height(X.ravel(), Y.ravel())
        hx, hy = self.height_gradient(X.ravel(), Y.ravel())
        step = max(x[1] - x[0], y[1] - y[0])
        slack_g = curv * step  # bound of the gradient change within a sample cell
        slack_h = float(np.max(np.hypot(hx, hy))) * step + curv * step**2
        object.__setattr__(self, "_slope", float(np.max(np.hypot(hx, hy))) + slack_g)
        # curvature for the mesh resolution: the largest Hessian eigenvalue on the sample grid
        # (finite differences of the analytic gradient), with a 25 % margin
        hx, hy = hx.reshape(n, n), hy.reshape(n, n)
        hxx = np.gradient(hx, x, axis=1)
        hyy = np.gradient(hy, y, axis=0)
        hxy = 0.5 * (np.gradient(hx, y, axis=0) + np.gradient(hy, x, axis=1))
        eig = np.abs(0.5 * (hxx + hyy)) + np.hypot(0.5 * (hxx - hyy), hxy)
        object.__setattr__(self, "_curv", min(curv, 1.25 * float(eig.max())))
        zmax = float(h.max()) + slack_h
        if float(h.min()) - slack_h <= self.z_bottom:
            raise ValueError(f"z_bottom {self.z_bottom} must be below the lowest height {h.min()}")
        object.__setattr__(self, "_zrange", (self.z_bottom, zmax))

    def height(self, x, y):
        h = np.full(np.shape(x), float(self.base))
        for cx, cy, s, a in self.bumps:
            h += a * np.exp(((x - cx) ** 2 + (y - cy) ** 2) * (-0.5 / s**2))
        for kx, ky, ph, b in self.waves:
            h += b * np.sin(kx * x + ky * y + ph)
        return h

    def height_gradient(self, x, y):
        hx = np.zeros(np.shape(x))
        hy = np.zeros(np.shape(x))
        for cx, cy, s, a in self.bumps:
            g = a * np.exp(((x - cx) ** 2 + (y - cy) ** 2) * (-0.5 / s**2)) / (-(s**2))
            hx += g * (x - cx)
            hy += g * (y - cy)
        for kx, ky, ph, b in self.waves:
            c = b * np.cos(kx * x + ky * y + ph)
            hx += c * kx
            hy += c * ky
        return hx, hy

    def bounds(self):
        return np.array([[self.x_range[0], self.y_range[0], self._zrange[0]], [self.x_range[1], self.y_range[1], self._zrange[1]]])

    def _terms(self, points):
        x, y, z = points[:, 0], points[:, 1], points[:, 2]
        (x0, x1), (y0, y1) = self.x_range, self.y_range
        return np.stack([z - self.height(x, y), x0 - x, x - x1, y0 - y, y - y1, self.z_bottom - z], axis=1)

    def value(self, points):
        return self._terms(points).max(axis=1)

    def gradient(self, points):
        k = np.argmax(self._terms(points), axis=1)
        g = np.zeros((len(points), 3))
        top = np.nonzero(k == 0)[0]
        hx, hy = self.height_gradient(points[top, 0], points[top, 1])
        g[top] = np.stack([-hx, -hy, np.ones(top.size)], axis=1)
        for j, v in ((1, (-1, 0, 0)), (2, (1, 0, 0)), (3, (0, -1, 0)), (4, (0, 1, 0)), (5, (0, 0, -1))):
            g[k == j] = v
        return g

    def value_grad(self, points):
        x, y, z = points[:, 0], points[:, 1], points[:, 2]
        h = np.full(x.shape, float(self.base))
        hx = np.zeros(x.shape)
        hy = np.zeros(x.shape)
        for cx, cy, s, a in self.bumps:
            dx = x - cx
            dy = y - cy
            e = a * np.exp((dx * dx + dy * dy) * (-0.5 / s**2))
            h += e
            e *= -1.0 / s**2
            hx += e * dx
            hy += e * dy
        for kx, ky, ph, b in self.waves:
            arg = kx * x + ky * y + ph
            h += b * np.sin(arg)
            c = b * np.cos(arg)
            hx += c * kx
            hy += c * ky
        (x0, x1), (y0, y1) = self.x_range, self.y_range
        top = z - h
        wall = np.maximum(np.maximum(np.maximum(x0 - x, x - x1), np.maximum(y0 - y, y - y1)), self.z_bottom - z)
        f = np.maximum(top, wall)
        g = np.stack([-hx, -hy, np.ones(x.shape)], axis=1)
        w = np.nonzero(wall > top)[0]
        if w.size:
            g[w] = self.gradient(points[w])
        return f, g

    def lipschitz(self, dirs):
        return np.abs(dirs[:, 2]) + max(self._slope, 1.0) * np.hypot(dirs[:, 0], dirs[:, 1])

    def curvature(self, dirs):
        return self._curv * (dirs[:, 0] ** 2 + dirs[:, 1] ** 2)

    def mesh(self, tolerance):
        step = math.sqrt(2.0 * tolerance / max(self._curv, 1e-12))
        (x0, x1), (y0, y1) = self.x_range, self.y_range
        nx = max(2, int(math.ceil((x1 - x0) / step)) + 1)
        ny = max(2, int(math.ceil((y1 - y0) / step)) + 1)
        x = np.linspace(x0, x1, nx)
        y = np.linspace(y0, y1, ny)
        X, Y = np.meshgrid(x, y)  # rows: y, columns: x
        top = np.stack([X, Y, self.height(X, Y)], axis=-1).reshape(-1, 3)
        F = [_grid_faces(ny, nx)[:, ::-1]]  # counter-clockwise seen from +z
        V = [top]
        n = len(top)
        # walls: boundary loop counter-clockwise seen from +z, each top vertex paired with one at z_bottom
        loop = np.concatenate(
            [np.arange(nx), (np.arange(1, ny) * nx + nx - 1), (ny - 1) * nx + np.arange(nx - 2, -1, -1), np.arange(ny - 2, 0, -1) * nx]
        )
        low = top[loop].copy()
        low[:, 2] = self.z_bottom
        V.append(low)
        m = len(loop)
        k = np.arange(m)
        k1 = (k + 1) % m
        t_a, t_b = loop[k], loop[k1]
        l_a, l_b = n + k, n + k1
        F.append(np.stack([t_a, l_a, l_b], -1))
        F.append(np.stack([t_a, l_b, t_b], -1))
        # bottom: a fan around the centre (faces -z)
        c = n + m
        V.append(np.array([[0.5 * (x0 + x1), 0.5 * (y0 + y1), self.z_bottom]]))
        F.append(np.stack([np.full(m, c), l_b, l_a], -1))
        return np.vstack(V), np.vstack(F).astype(np.int64)


@dataclass(frozen=True)
class Revolution(_Implicit):
    """A solid of revolution about a vertical axis, with flat caps.

    Radius ``g(z) = r0 + sum_i a_i exp(-(z - zc_i)^2 / (2 s_i^2))`` for
    ``z0 <= z <= z1``, ``profile`` rows ``(zc, s, a)``.
    """

    axis_xy: tuple[float, float]
    z0: float
    z1: float
    r0: float
    profile: np.ndarray
    material: int = 0
    _slope: float = field(init=False, repr=False)
    _curv: float = field(init=False, repr=False)
    _rmax: float = field(init=False, repr=False)

    def __post_init__(self):
        prof = np.asarray(self.profile, float).reshape(-1, 3)
        object.__setattr__(self, "profile", prof)
        if not self.z0 < self.z1:
            raise ValueError(f"z0 must be below z1: {self.z0} {self.z1}")
        z = np.linspace(self.z0, self.z1, 20001)
        g = self.radius(z)
        if g.min() <= 0:
            raise ValueError(f"profile: radius must stay positive, minimum {g.min()}")
        curv = float(np.sum(np.abs(prof[:, 2]) / prof[:, 1] ** 2))
        dz = z[1] - z[0]
        object.__setattr__(self, "_slope", float(np.max(np.abs(self.radius_derivative(z)))) + curv * dz)
        d2 = np.gradient(self.radius_derivative(z), z)
        object.__setattr__(self, "_curv", min(curv, 1.25 * float(np.max(np.abs(d2)))))
        object.__setattr__(self, "_rmax", float(g.max()) + self._slope * dz)

    def radius(self, z):
        g = np.full(np.shape(z), float(self.r0))
        for zc, s, a in self.profile:
            g += a * np.exp((z - zc) ** 2 * (-0.5 / s**2))
        return g

    def radius_derivative(self, z):
        d = np.zeros(np.shape(z))
        for zc, s, a in self.profile:
            d += a * np.exp((z - zc) ** 2 * (-0.5 / s**2)) * (-(z - zc) / s**2)
        return d

    def bounds(self):
        cx, cy = self.axis_xy
        r = self._rmax
        return np.array([[cx - r, cy - r, self.z0], [cx + r, cy + r, self.z1]])

    def _terms(self, points):
        rho = np.hypot(points[:, 0] - self.axis_xy[0], points[:, 1] - self.axis_xy[1])
        z = points[:, 2]
        return np.stack([rho - self.radius(z), self.z0 - z, z - self.z1], axis=1), rho

    def value(self, points):
        return self._terms(points)[0].max(axis=1)

    def gradient(self, points):
        terms, rho = self._terms(points)
        k = np.argmax(terms, axis=1)
        g = np.zeros((len(points), 3))
        side = np.nonzero(k == 0)[0]
        r = np.maximum(rho[side], 1e-300)
        g[side, 0] = (points[side, 0] - self.axis_xy[0]) / r
        g[side, 1] = (points[side, 1] - self.axis_xy[1]) / r
        g[side, 2] = -self.radius_derivative(points[side, 2])
        g[k == 1] = (0, 0, -1)
        g[k == 2] = (0, 0, 1)
        return g

    def value_grad(self, points):
        px = points[:, 0] - self.axis_xy[0]
        py = points[:, 1] - self.axis_xy[1]
        z = points[:, 2]
        rho = np.hypot(px, py)
        g = np.full(z.shape, float(self.r0))
        gz = np.zeros(z.shape)
        for zc, s, a in self.profile:
            dz = z - zc
            e = a * np.exp(dz * dz * (-0.5 / s**2))
            g += e
            gz -= e * dz / s**2
        side = rho - g
        cap = np.maximum(self.z0 - z, z - self.z1)
        f = np.maximum(side, cap)
        r = np.maximum(rho, 1e-300)
        grad = np.stack([px / r, py / r, -gz], axis=1)
        c = np.nonzero(cap > side)[0]
        if c.size:
            grad[c] = self.gradient(points[c])
        return f, grad

    def lipschitz(self, dirs):
        return np.hypot(dirs[:, 0], dirs[:, 1]) + max(self._slope, 1.0) * np.abs(dirs[:, 2])

    def curvature(self, dirs):
        # rho(t) is convex along a ray, so only -g(z(t)) can bend f down: f'' >= -max|g''| Dz^2
        return self._curv * dirs[:, 2] ** 2

    def mesh(self, tolerance):
        n = _segments(self._rmax, tolerance / 2)
        dz = math.sqrt(2.0 * tolerance / max(self._curv, 1e-12))
        nz = max(2, int(math.ceil((self.z1 - self.z0) / dz)) + 1)
        z = np.linspace(self.z0, self.z1, nz)
        phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
        Z, Ph = np.meshgrid(z, phi, indexing="ij")
        G = self.radius(Z)
        cx, cy = self.axis_xy
        V = np.stack([cx + G * np.cos(Ph), cy + G * np.sin(Ph), Z], axis=-1).reshape(-1, 3)
        F = [_grid_faces(nz, n, wrap=True)[:, ::-1]]  # rows go up in z: flip for outward normals
        bottom = len(V)
        top = bottom + 1
        V = np.vstack([V, [[cx, cy, self.z0], [cx, cy, self.z1]]])
        k = np.arange(n)
        F.append(np.stack([np.full(n, bottom), (k + 1) % n, k], -1))
        last = (nz - 1) * n
        F.append(np.stack([np.full(n, top), last + k, last + (k + 1) % n], -1))
        return V, np.vstack(F).astype(np.int64)


@dataclass(frozen=True)
class Torus(_Implicit):
    """A torus: major radius ``R`` about ``centre`` in the plane normal to ``axis``, tube radius ``r``."""

    centre: tuple[float, float, float]
    axis: tuple[float, float, float]
    R: float
    r: float
    material: int = 0
    _frame: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        if not (0 < self.r < self.R):
            raise ValueError(f"need 0 < r < R, got r={self.r}, R={self.R}")
        a = np.asarray(self.axis, float)
        a = a / np.linalg.norm(a)
        helper = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0])
        u = np.cross(a, helper)
        u /= np.linalg.norm(u)
        v = np.cross(a, u)
        object.__setattr__(self, "_frame", np.stack([u, v, a]))  # world -> local rows

    def _local(self, points):
        return (points - np.asarray(self.centre, float)) @ self._frame.T

    def bounds(self):
        c = np.asarray(self.centre, float)
        a = self._frame[2]
        ext = self.R * np.sqrt(np.clip(1 - a**2, 0, 1)) + self.r
        return np.stack([c - ext, c + ext])

    def value(self, points):
        q = self._local(points)
        return np.hypot(np.hypot(q[:, 0], q[:, 1]) - self.R, q[:, 2]) - self.r

    def gradient(self, points):
        q = self._local(points)
        rho = np.maximum(np.hypot(q[:, 0], q[:, 1]), 1e-300)
        w = rho - self.R
        gl = np.stack([w * q[:, 0] / rho, w * q[:, 1] / rho, q[:, 2]], axis=1)
        gl /= np.maximum(np.linalg.norm(gl, axis=1, keepdims=True), 1e-300)
        return gl @ self._frame

    def lipschitz(self, dirs):
        return np.linalg.norm(dirs, axis=1)

    def mesh(self, tolerance):
        nu = _segments(self.R + self.r, tolerance / 2)
        nv = _segments(self.r, tolerance / 2)
        u = np.linspace(0, 2 * np.pi, nu, endpoint=False)
        v = np.linspace(0, 2 * np.pi, nv, endpoint=False)
        U, Vv = np.meshgrid(u, v, indexing="ij")
        rr = self.R + self.r * np.cos(Vv)
        q = np.stack([rr * np.cos(U), rr * np.sin(U), self.r * np.sin(Vv)], axis=-1).reshape(-1, 3)
        V = q @ self._frame + np.asarray(self.centre, float)
        r_, c_ = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
        a = r_ * nv + c_
        b = r_ * nv + (c_ + 1) % nv
        d = ((r_ + 1) % nu) * nv + c_
        e = ((r_ + 1) % nu) * nv + (c_ + 1) % nv
        F = np.concatenate([np.stack([a, d, b], -1).reshape(-1, 3), np.stack([b, d, e], -1).reshape(-1, 3)])
        return V, F.astype(np.int64)


# ---------------------------------------------------------------------------
# cameras and rays


def look_at(C, target, *, up=(0.0, 0.0, 1.0)):
    """Rotation ``R`` (world to camera) of a camera at ``C`` looking at ``target``; image y points down.

    Returns
    -------
    R : (3, 3) ndarray, rows = camera x (right), y (down), z (forward) in world coordinates.
    """
    C = np.asarray(C, float).reshape(3)
    z = np.asarray(target, float).reshape(3) - C
    if np.linalg.norm(z) == 0:
        raise ValueError("target must differ from C")
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    if np.linalg.norm(x) < 1e-12:
        raise ValueError("up must not be parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def arc_cameras(target, distance, elevation_deg, num_cameras, *, width=640, height=480, focal=None,
                baseline_angle_deg=10.0, centre_azimuth_deg=-90.0):
    """Cameras on a horizontal arc around ``target``, all looking at it.

    Neighbours are separated so that the angle between their rays at
    ``target`` (the triangulation angle, thesis 3.2) is ``baseline_angle_deg``.

    Returns
    -------
    cameras : list of (K, R, C), K (3, 3), R (3, 3), C (3,)
    """
    if num_cameras < 1:
        raise ValueError(f"num_cameras must be >= 1, got {num_cameras}")
    K = _intrinsics(width, height, focal)
    e = math.radians(elevation_deg)
    half = math.sin(math.radians(baseline_angle_deg) / 2) / math.cos(e)
    if half >= 1:
        raise ValueError(f"baseline_angle_deg {baseline_angle_deg} is impossible at elevation {elevation_deg}")
    step = 2 * math.asin(half)
    target = np.asarray(target, float)
    out = []
    for i in range(num_cameras):
        az = math.radians(centre_azimuth_deg) + (i - (num_cameras - 1) / 2) * step
        C = target + distance * np.array([math.cos(e) * math.cos(az), math.cos(e) * math.sin(az), math.sin(e)])
        out.append((K.copy(), look_at(C, target), C))
    return out


def _intrinsics(width, height, focal):
    """``K`` with the principal point at the image centre; focal length ``1.2 * width`` by default."""
    if width < 2 or height < 2:
        raise ValueError(f"width and height must be >= 2, got {width}x{height}")
    focal = 1.2 * width if focal is None else float(focal)
    return np.array([[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def orbit_cameras(target, views, *, width=640, height=480, focal=None):
    """Cameras at given azimuths, elevations and distances around ``target``, all looking at it.

    Parameters
    ----------
    target : (3,) point every camera looks at.
    views : sequence of (azimuth_deg, elevation_deg, distance)
        Camera ``i`` sits at ``target + distance (cos e cos a, cos e sin a, sin e)``.
    width, height : int, image size.
    focal : float, focal length in pixels (default ``1.2 * width``).

    Returns
    -------
    cameras : list of (K, R, C), as :func:`arc_cameras`
    """
    views = np.asarray(views, dtype=np.float64).reshape(-1, 3)
    if len(views) < 1 or np.any(views[:, 2] <= 0) or np.any(np.abs(views[:, 1]) >= 90):
        raise ValueError(f"views must be rows (azimuth, elevation in (-90, 90), distance > 0), got {views.tolist()}")
    K = _intrinsics(width, height, focal)
    target = np.asarray(target, float)
    out = []
    for a, e, dist in views.tolist():
        az, el = math.radians(a), math.radians(e)
        C = target + dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        out.append((K.copy(), look_at(C, target), C))
    return out


def pixel_rays(K, R, width, height, *, samples=1):
    """Ray directions ``R^T K^-1 x`` (eq. (2.5)) of a ``samples x samples`` grid in every pixel.

    Sub-pixel offsets are ``(k + 0.5) / samples - 0.5``, so ``samples=1`` gives
    the pixel centres (top-left pixel centre = (0, 0)). The camera-frame
    z-component of every direction is 1: a ray parameter is a z-depth.

    Returns
    -------
    dirs : (height * samples, width * samples, 3) ndarray
        Row ``y * samples + j``, column ``x * samples + i``.
    """
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    off = (np.arange(samples) + 0.5) / samples - 0.5
    xs = (np.arange(width)[:, None] + off[None, :]).ravel()
    ys = (np.arange(height)[:, None] + off[None, :]).ravel()
    K = np.asarray(K, float)
    if K.shape != (3, 3) or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise ValueError(f"K must be (3, 3) with last row (0, 0, 1), got {K.tolist()}")
    M = np.asarray(R, float).T @ np.linalg.inv(K)  # columns: d/dx, d/dy, and the ray of pixel (0, 0)
    dirs = ys[:, None, None] * M[:, 1] + M[:, 2]
    return dirs + xs[None, :, None] * M[:, 0]


def _cast_block(primitives, boxes, origin, d, best, which, ks):
    """Update nearest hits ``best``/``which`` (M,) of rays ``d`` (M, 3) with primitives ``ks``."""
    with np.errstate(divide="ignore"):
        inv = 1.0 / d.T
    for k in ks:
        b = boxes[k]
        lo, hi = _slab(origin, inv, b[0], b[1])
        hi = np.minimum(hi, best)
        sel = np.nonzero((lo <= hi) & (hi > 0))[0]
        if sel.size == 0:
            continue
        t = primitives[k].intersect(origin, d[sel], lo[sel], hi[sel])
        closer = t < best[sel]
        best[sel[closer]] = t[closer]
        which[sel[closer]] = k


def cast(primitives, origin, dirs):
    """Nearest hit of every ray ``origin + t * dirs`` with the primitives.

    Parameters
    ----------
    primitives : sequence of primitives
    origin : (3,) array_like
        Common ray origin (the camera centre), outside every primitive.
    dirs : (N, 3) array_like
        Ray directions.

    Returns
    -------
    t : (N,) ndarray
        Ray parameter of the nearest hit, ``inf`` where nothing is hit.
    index : (N,) ndarray of int
        Index of the primitive hit, -1 where nothing is hit.
    """
    origin = np.asarray(origin, float).reshape(3)
    dirs = np.asarray(dirs, float)
    if dirs.ndim != 2 or dirs.shape[1] != 3:
        raise ValueError(f"dirs must have shape (N, 3), got {dirs.shape}")
    n = len(dirs)
    t_all = np.full(n, np.inf)
    idx_all = np.full(n, -1, dtype=np.int64)
    boxes = [p.bounds() for p in primitives]
    ks = range(len(primitives))
    for s in range(0, n, _CHUNK):
        _cast_block(primitives, boxes, origin, dirs[s : s + _CHUNK], t_all[s : s + _CHUNK], idx_all[s : s + _CHUNK], ks)
    return t_all, idx_all


def _screen_rects(boxes, K, R, C, width, height, samples):
    """Per box, the (row0, row1, col0, col1) block of the sub-sample grid that can see it.

    The image of a box in front of the camera lies in the convex hull of its
    projected corners; a box reaching behind the camera gets the whole grid.
    """
    Hs, Ws = height * samples, width * samples
    out = []
    for lo, hi in boxes:
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        cam = (corners - C) @ np.asarray(R, float).T
        if np.any(cam[:, 2] <= 1e-9 * (1.0 + np.abs(cam).max())):
            out.append((0, Hs, 0, Ws))
            continue
        pix = cam @ np.asarray(K, float).T
        pix = pix[:, :2] / pix[:, 2:3]
        g = (pix + 0.5) * samples - 0.5  # sub-sample grid coordinates
        c0, r0 = np.floor(g.min(axis=0)).astype(int) - 1
        c1, r1 = np.ceil(g.max(axis=0)).astype(int) + 2
        out.append((max(r0, 0), min(r1, Hs), max(c0, 0), min(c1, Ws)))
    return out


def _cast_image(primitives, K, R, C, width, height, samples):
    """:func:`cast` for the sub-sample grid of a camera, skipping primitives outside each block's view.

    Returns
    -------
    dirs : (H * samples * W * samples, 3), t : (...,), index : (...,) -- row-major over the grid.
    """
    C = np.asarray(C, float).reshape(3)
    dirs = pixel_rays(K, R, width, height, samples=samples)
    Hs, Ws = dirs.shape[:2]
    boxes = [p.bounds() for p in primitives]
    rects = _screen_rects(boxes, K, R, C, width, height, samples)
    t = np.full((Hs, Ws), np.inf)
    idx = np.full((Hs, Ws), -1, dtype=np.int64)
    rows = max(1, _CHUNK // Ws)
    for r0 in range(0, Hs, rows):
        r1 = min(Hs, r0 + rows)
        # group the primitives by the column range they need within these rows
        groups: dict = {}
        for k, (a, b, c0, c1) in enumerate(rects):
            y0, y1 = max(a, r0), min(b, r1)
            if y0 < y1 and c0 < c1:
                groups.setdefault((y0, y1, c0, c1), []).append(k)
        if not groups:
            continue
        # one pass over the union block keeps the nearest-hit order simple and exact
        y0 = min(g[0] for g in groups)
        y1 = max(g[1] for g in groups)
        x0 = min(g[2] for g in groups)
        x1 = max(g[3] for g in groups)
        block_t = t[y0:y1, x0:x1].copy()
        block_i = idx[y0:y1, x0:x1].copy()
        for (a, b, c0, c1), ks in groups.items():
            sub = (slice(a - y0, b - y0), slice(c0 - x0, c1 - x0))
            bt = block_t[sub].copy().reshape(-1)
            bi = block_i[sub].copy().reshape(-1)
            _cast_block(primitives, boxes, C, dirs[a:b, c0:c1].reshape(-1, 3), bt, bi, ks)
            block_t[sub] = bt.reshape(b - a, c1 - c0)
            block_i[sub] = bi.reshape(b - a, c1 - c0)
        t[y0:y1, x0:x1] = block_t
        idx[y0:y1, x0:x1] = block_i
    return dirs.reshape(-1, 3), t.reshape(-1), idx.reshape(-1)


def surface_normals(primitives, points, index):
    """Outward unit normals at hit points; zeros where ``index`` is -1."""
    points = np.asarray(points, float)
    out = np.zeros_like(points)
    for k, p in enumerate(primitives):
        sel = np.nonzero(index == k)[0]
        if sel.size:
            out[sel] = p.normal(points[sel])
    return out


def shade(albedo_rgb, normals, *, light=(0.45, -0.35, 0.82), ambient=0.3):
    """Lambertian shading ``albedo * (ambient + (1 - ambient) * max(0, n . l))``.

    Parameters
    ----------
    albedo_rgb : (N, 3) array_like in [0, 1]
    normals : (N, 3) array_like, unit
    light : (3,) direction towards the light (normalised here)
    ambient : float in [0, 1]

    Returns
    -------
    rgb : (N, 3) ndarray in [0, 1]
    """
    if not 0 <= ambient <= 1:
        raise ValueError(f"ambient must be in [0, 1], got {ambient}")
    l = np.asarray(light, float)
    l = l / np.linalg.norm(l)
    lam = np.clip(np.asarray(normals, float) @ l, 0.0, None)
    return np.asarray(albedo_rgb, float) * (ambient + (1 - ambient) * lam)[:, None]


def render(primitives, materials, K, R, C, width, height, *, samples=2, seed=0, noise_seed=None, noise_sigma=2.0 / 255.0,
           background=(0.55, 0.65, 0.8), light=(0.45, -0.35, 0.82), ambient=0.3):
    """Render an RGB image: ray casting, texture, Lambertian shading, supersampling, noise.

    Photo materials (:class:`PhotoMaterial`) are sampled at the footprint of
    one sub-sample (:func:`sample_footprint`), i.e. pre-filtered against
    aliasing before the ``samples x samples`` average.

    Parameters
    ----------
    primitives, materials : the scene (materials: :class:`Material` or :class:`PhotoMaterial`).
    K, R, C : camera (eq. (2.10)).
    width, height : int, image size in pixels.
    samples : int, sub-samples per pixel side (2 = 2x2 supersampling).
    seed : int, selects the texture.
    noise_seed : int or sequence of int, selects the image noise (default: ``seed``).
    noise_sigma : float, standard deviation of the additive Gaussian noise, in [0, 1] units.
    background : (3,) colour of pixels that see no surface.

    Returns
    -------
    image : (height, width, 3) uint8 RGB
    """
    C = np.asarray(C, float).reshape(3)
    dirs, t, idx = _cast_image(primitives, K, R, C, width, height, samples)
    rgb = np.empty((len(dirs), 3))
    rgb[:] = np.asarray(background, float)
    hits = np.nonzero(idx >= 0)[0]
    mats = np.array([p.material for p in primitives])
    photo = any(isinstance(m, PhotoMaterial) for m in materials)
    for c0 in range(0, len(hits), _CHUNK):
        hit = hits[c0 : c0 + _CHUNK]
        X = C + t[hit, None] * dirs[hit]
        nrm = surface_normals(primitives, X, idx[hit])
        extra = {"normals": nrm, "footprint": sample_footprint(K, t[hit], dirs[hit], nrm, samples=samples)} if photo else {}
        rgb[hit] = shade(albedo(X, mats[idx[hit]], materials, seed=seed, **extra), nrm, light=light, ambient=ambient)
    rgb = rgb.reshape(height, samples, width, samples, 3).mean(axis=(1, 3))
    rng = np.random.default_rng(seed if noise_seed is None else noise_seed)
    rgb = rgb + rng.normal(0.0, noise_sigma, rgb.shape)
    return np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)


def sample_footprint(K, depth, dirs, normals, *, samples=1, max_stretch=4.0):
    """World size of one image sample on the surface, for texture pre-filtering.

    The sample grid's spacing on the plane at z-depth ``depth`` is
    ``depth / (f * samples)`` (``f`` the geometric mean of the focal
    lengths); a surface inclined to the ray stretches it by ``1 / |n . d|``
    (``d`` the unit ray), at most ``max_stretch`` times: the longer axis of
    the footprint, as an isotropic mip-map filter uses.

    Parameters
    ----------
    K : (3, 3) intrinsics.
    depth : (N,) z-depths of the hits.
    dirs : (N, 3) ray directions (any length).
    normals : (N, 3) unit surface normals.
    samples : int, sub-samples per pixel side.
    max_stretch : float >= 1.

    Returns
    -------
    footprint : (N,) ndarray
    """
    K = np.asarray(K, float)
    f = math.sqrt(abs(K[0, 0] * K[1, 1]))
    d = np.asarray(dirs, float)
    cos = np.abs(np.einsum("ij,ij->i", np.asarray(normals, float), d)) / np.linalg.norm(d, axis=1)
    return np.asarray(depth, float) / (f * samples) / np.maximum(cos, 1.0 / max_stretch)


def depth_map(primitives, K, R, C, width, height):
    """Exact z-depth at every pixel centre, 0 where no surface is seen.

    Returns
    -------
    depth : (height, width) float64
    """
    _, t, _ = _cast_image(primitives, K, R, C, width, height, 1)
    return np.where(np.isfinite(t), t, 0.0).reshape(height, width)


def scene_mesh(primitives, materials, *, tolerance, seed=0):
    """Triangulate every primitive (vertices on the surface, chord deviation < ``tolerance``).

    Returns
    -------
    vertices : (V, 3) ndarray
    faces : (F, 3) ndarray of int, counter-clockwise seen from outside
    colours : (V, 3) uint8, the texture albedo at each vertex
    """
    if not tolerance > 0:
        raise ValueError(f"tolerance must be positive, got {tolerance}")
    Vs, Fs, Ms = [], [], []
    n = 0
    for p in primitives:
        V, F = p.mesh(tolerance)
        Vs.append(V)
        Fs.append(F + n)
        Ms.append(np.full(len(V), p.material))
        n += len(V)
    V = np.vstack(Vs)
    normals = None
    if any(isinstance(m, PhotoMaterial) for m in materials):  # tri-planar photos need the normals
        normals = np.vstack([p.normal(v) for p, v in zip(primitives, Vs)])
    cols = albedo(V, np.concatenate(Ms), materials, seed=seed, normals=normals)
    return V, np.vstack(Fs), np.clip(np.rint(cols * 255), 0, 255).astype(np.uint8)
