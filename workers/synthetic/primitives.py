"""Closed solids with exact ray intersections: convex polyhedra and spheres.

Every primitive has ``bounds()`` (its (2, 3) box), ``intersect(origin,
dirs, t_lo, t_hi)`` (first entry parameter per ray, ``inf`` = miss),
``normal(points)`` (outward unit normals) and ``mesh(tolerance)`` (vertices
exactly on the surface, chord deviation below ``tolerance``).

* :class:`Polyhedron` -- a convex polyhedron (boxes, prism and pyramid roofs,
  ground slabs): exact slab test against its face planes; built by
  :func:`box`, :func:`gable_roof`, :func:`pyramid_roof`.
* :class:`Sphere` -- closed-form quadratic.

The implicit solids (height fields, solids of revolution, tori) are in
:mod:`workers.synthetic.implicit`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Polyhedron", "box", "gable_roof", "pyramid_roof", "Sphere"]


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
