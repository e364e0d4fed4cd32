"""Rows of the depth system before assembly, and the helpers the row builders share (3.5.1-3.5.3).

Each builder (:mod:`workers.depth.surface`, :mod:`workers.depth.projective`,
:mod:`workers.depth.data`) returns an :class:`EquationBlock` that refers to
pixels by their row-major index *in its own camera* and to camera ids, so
blocks can be built independently (one task per camera or pair) and offset
into the global system once (:func:`workers.depth.assembly.assemble`,
:func:`workers.depth.normal.normal_block`).

Every row is a weighted residual in depth units: surface rows are divided by
``sigma_c,p`` (eq. (2.28)) and projective and data rows by ``sigma_lambda``
(eq. (2.44)), so ``||A x - b||^2`` is twice the energy (2.44).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from depfusion.workers.depth._bilinear_kernels import bilinear

__all__ = ["EquationBlock"]


@dataclass(frozen=True)
class EquationBlock:
    """Rows of the system in camera-local indices, before assembly.

    Every row has the same number ``k`` of entries (padding entries have value
    0), so the block is stored as dense ``(n_rows, k)`` arrays.

    Attributes
    ----------
    cols : (n_rows, k) int32
        Row-major pixel index in camera ``cameras[cams]`` (``>= 0``).
    cams : (n_rows, k) int8
        Index into ``cameras`` of each entry.
    vals : (n_rows, k) float64
        Coefficients (already weighted).
    rhs : (n_rows,) float64
        Right side (already weighted).
    cameras : tuple
        Camera ids the entries refer to.
    kind : str
        ``"surface"``, ``"projective"`` or ``"data"``.
    """

    cols: np.ndarray = field(repr=False)
    cams: np.ndarray = field(repr=False)
    vals: np.ndarray = field(repr=False)
    rhs: np.ndarray = field(repr=False)
    cameras: tuple = ()
    kind: str = ""

    @property
    def n_rows(self) -> int:
        return int(self.rhs.shape[0])

    @property
    def width(self) -> int:
        return int(self.vals.shape[1]) if self.vals.ndim == 2 else 0


def empty_block(width, cameras, kind):
    """An :class:`EquationBlock` without rows."""
    return EquationBlock(
        np.zeros((0, width), np.int32),
        np.zeros((0, width), np.int8),
        np.zeros((0, width), np.float64),
        np.zeros(0, np.float64),
        tuple(cameras),
        kind,
    )


def depth_along(X, C, r):
    """``(X - C) . r`` per row of (M, 3) ``X``: z-depths for ``r = R(3)``.

    Element-wise rather than a BLAS matrix-vector product: a multithreaded
    BLAS spends 10 to 25 times the CPU on such tall, 3-wide products.
    """
    C = np.asarray(C, dtype=np.float64).reshape(3)
    r = np.asarray(r, dtype=np.float64).reshape(3)
    return (X[:, 0] - C[0]) * r[0] + (X[:, 1] - C[1]) * r[1] + (X[:, 2] - C[2]) * r[2]


def check_points(X, sigma_lambda):
    """``X`` as (M, 3) float64 and ``M``; ``sigma_lambda`` checked positive."""
    if not sigma_lambda > 0:
        raise ValueError(f"sigma_lambda must be > 0, got {sigma_lambda!r}")
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"X must have shape (M, 3), got {X.shape}")
    return X, X.shape[0]


def check_index(name, index, n, size):
    """``index`` as a flat integer array of ``n`` pixel indices below ``size`` (-1 allowed)."""
    index = np.asarray(index).reshape(-1)
    if index.shape[0] != n:
        raise ValueError(f"{name} must have one entry per correspondence: {index.shape[0]} != {n}")
    if not np.issubdtype(index.dtype, np.integer):
        raise ValueError(f"{name} must be integer pixel indices, got dtype {index.dtype}")
    if index.size and index.max() >= size:
        raise ValueError(f"{name} has index {int(index.max())} >= image size {size}")
    return index


def bilinear_weights(xy, p_round, visibility, width, height):
    """Bilinear weights of the 4 pixels around sub-pixel points (x right, y down).

    Where one of the 4 pixels is outside the image or not an unknown
    (``v = 0``), the rounded pixel takes weight 1 (nearest neighbour).
    Compiled (:func:`workers.depth._bilinear_kernels.bilinear`).
    Returns ``index (n, 4)`` row-major pixels and ``weight (n, 4)``.
    """
    return bilinear(xy, p_round, visibility, width, height)
