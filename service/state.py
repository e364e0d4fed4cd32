"""Where each piece of fusion state lives in the store, and how tasks load it.

The store is the only state: every task reads what it needs by path and
writes its own arrays, then commits its step (see docs/storage.md). Step
names are ``<stage>-itNNN-<camera or pair>`` and equal the dask keys.

Per iteration ``k`` (``state/itNNN/...``):

==================================  =========================================
``<cam>/depth``                     float32 (y, x), 0 where not estimated
``<cam>/visibility``                uint8 (y, x), 0 hidden, 1 interpolated, 2 data
``<cam>/discontinuity``             uint8 (y, x), 1 on a discontinuity line
``<cam>/residual``                  float32 (y, x), eq. (3.25)
``<cam>/order``                     int8 (y, x), surface model order used (3.5.3)
``<cam>/contrast``                  float32 (y, x), only in it000 (3.3.4)
``<cam>/depth_interpolated``        float32 (y, x), after median interpolation (3.9)
``<cam>/visibility_discontinuity``  uint8 (y, x), visibility after 3.4 (v = 0 where d = 1)
``<cam>/depth_error``               float32 (y, x), normalised local depth error (3.11)
``<cam>/colour_error``              float32 (y, x), image colour error (3.23)
``<cam>/depth_error_residual``      float32 (y, x), 8-neighbour depth error (3.24)
``<cam>/histogram_match``           float32 (y, x), invisible-histogram match (3.27)-(3.28)
``centres``                         float64 (camera, xyz), all cameras
``pairs/<a>-<b>/X``                 float64 (match, xyz), repaired points
``pairs/<a>-<b>/visible``           bool (match, side), data visibility per side
==================================  =========================================
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from depfusion.storage.scene import Camera
from depfusion.storage.store import Store, state_path

__all__ = [
    "step_name",
    "cameras_at",
    "moved_pixels",
    "pair_points",
    "read_state",
    "write_state",
]


def step_name(stage: str, iteration: int, what: str | None = None) -> str:
    """``visibility-it002-cam03``; also the dask key of the task."""
    name = f"{stage}-it{iteration:03d}"
    return f"{name}-{what}" if what else name


def cameras_at(store: Store, iteration: int) -> dict[str, Camera]:
    """All cameras with the centres of ``iteration`` (input centres before any solve)."""
    cams = store.cameras()
    for k in range(iteration, -1, -1):
        path = state_path(k, "centres")
        if store.exists(path):
            C = store.read_array(path)
            cams = tuple(replace(c, C=C[i]) for i, c in enumerate(cams))
            break
    return {c.id: c for c in cams}


def pair_points(store: Store, iteration: int, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Correspondence points ``X`` (N, 3) and their per-side data visibility (N, 2)
    as of ``iteration`` (the ingested points and all-visible before any repair)."""
    for k in range(iteration, 0, -1):
        path = state_path(k, f"pairs/{name}/X")
        if store.exists(path):
            return store.read_array(path), store.read_array(state_path(k, f"pairs/{name}/visible"))
    X = store.read_points(name)
    return X, np.ones((len(X), 2), dtype=bool)


def moved_pixels(store: Store, iteration: int, name: str, camera: str) -> np.ndarray | None:
    """Flat pixels of ``camera`` whose matches of pair ``name`` the repair of ``iteration`` moved
    (``pairs/<name>/moved_<camera>``, written for the selective run of 5.3), or None if not written."""
    path = state_path(iteration, f"pairs/{name}/moved_{camera}")
    return store.read_array(path) if store.exists(path) else None


def read_state(store: Store, iteration: int, camera: str, name: str) -> np.ndarray:
    return store.read_array(state_path(iteration, name, camera))


_DIMS = {2: ("y", "x")}


def write_state(store: Store, iteration: int, camera: str | None, name: str, array, *, step: str) -> str:
    array = np.asarray(array)
    dims = _DIMS.get(array.ndim) if camera is not None else None
    if dims is None and array.ndim == 1:
        dims = ("pixel",)  # a list of flat pixel indices
    elif dims is None:
        dims = ("camera", "xyz") if name == "centres" else ("match", "xyz" if array.shape[-1] == 3 else "side")
    return store.write_array(state_path(iteration, name, camera), array, dims=dims, step=step)
