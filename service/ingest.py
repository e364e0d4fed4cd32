"""Ingest a scene folder into a new store: read via storage, compute each pair's matches and points, write via storage.

Pairs given as disparity maps become matches via
``workers.matching.stereo.disparity_to_matches``; every pair's matches are
triangulated (``workers.geometry.triangulate``, thesis eq. (2.10) cameras);
:mod:`storage.ingest` writes the result.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from depfusion.storage.ingest import writing_store
from depfusion.storage.scene import Scene, load_scene, read_matches, read_pair_disparity

__all__ = ["ingest", "pair_matches", "triangulate_pair"]

TRIANGULATE_BLOCK = 262144  # matches triangulated at once: bounds the (N, 4, 4) DLT temporaries


def _listed(items, what):
    """The default of :func:`ingest`'s ``each``: the items as they are."""
    return items


def pair_matches(scene: Scene, pair) -> tuple[np.ndarray, np.ndarray, str]:
    """``(xi, xj, kind)``: a pair's matches (N, 2) float32 from its matches file or its disparity map.

    ``kind`` is ``"matches"`` or ``"disparity"``; matches of a disparity map
    outside either image are dropped.
    """
    if pair.matches is not None:
        xi, xj = read_matches(scene.root, pair)
        return xi, xj, "matches"
    from depfusion.workers.matching.stereo import disparity_to_matches  # lazy: heavy, and optional for match-only scenes

    disparity = read_pair_disparity(scene.root, pair)
    ca, cb = scene.camera(pair.cameras[0]), scene.camera(pair.cameras[1])
    xi, xj = disparity_to_matches(
        disparity, pair.H1, pair.H2, shape1=(ca.height, ca.width), shape2=(cb.height, cb.width)
    )
    return np.asarray(xi, dtype=np.float32), np.asarray(xj, dtype=np.float32), "disparity"


def triangulate_pair(scene: Scene, pair, xi: np.ndarray, xj: np.ndarray) -> np.ndarray:
    """The points ``X`` (N, 3) float64 of a pair's matches, triangulated in blocks of TRIANGULATE_BLOCK."""
    from depfusion.workers import geometry

    ca, cb = scene.camera(pair.cameras[0]), scene.camera(pair.cameras[1])
    Pa = geometry.projection_matrix(ca.K, ca.R, ca.C)
    Pb = geometry.projection_matrix(cb.K, cb.R, cb.C)
    X = np.zeros((xi.shape[0], 3))
    for lo in range(0, xi.shape[0], TRIANGULATE_BLOCK):
        hi = lo + TRIANGULATE_BLOCK
        X[lo:hi] = geometry.triangulate(Pa, Pb, xi[lo:hi], xj[lo:hi])
    return X


def ingest(scene_root, out, *, overwrite: bool = False, each=None) -> Path | str:
    """Validate a scene and write it into a new store ``out`` (layout 1).

    Parameters
    ----------
    scene_root : path-like
        Scene folder (``scene.json``).
    out : path-like, URL or zarr store
        Store to create (see :func:`storage.ingest.writing_store`: a failed
        ingest leaves nothing behind).
    overwrite : bool
        Replace an existing store ``out`` (only after the new one is complete).
        Only a depfusion store or an empty directory is ever replaced.
    each : callable, optional
        ``each(items, what)`` wraps the cameras (``"images"``) and the pairs
        (``"pairs"``) as they are written, e.g. to show a progress bar.

    Returns
    -------
    out : Path, or the URL / ``memory://`` name of the store

    Raises
    ------
    InputError
        Invalid scene (:class:`storage.scene.SceneError`) or ``out`` exists.
    """
    scene = load_scene(scene_root)
    each = each or _listed
    with writing_store(scene, scene_root, out, overwrite=overwrite) as writer:
        writer.write_cameras()
        for cam in each(scene.cameras, "images"):
            writer.write_image(cam)
        for pair in each(scene.pairs, "pairs"):
            xi, xj, kind = pair_matches(scene, pair)
            writer.write_pair(pair, xi, xj, triangulate_pair(scene, pair, xi, xj), kind)
    return writer.location
