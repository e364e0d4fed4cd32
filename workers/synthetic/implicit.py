"""Implicit solids with a bound along rays: sphere tracing, then Newton.

:class:`HeightField`, :class:`Revolution` and :class:`Torus` are given by a
signed function ``f`` (> 0 outside, 0 on the surface) with a Lipschitz bound
along the ray; vectorised sphere tracing (never steps past the first root)
then Newton refinement to ``|f| < 1e-12`` (relative to the scene scale).
They share the interface of :mod:`workers.synthetic.primitives`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from .primitives import _grid_faces, _Primitive, _segments

__all__ = ["HeightField", "Revolution", "Torus"]

_log = logging.getLogger(__name__)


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
