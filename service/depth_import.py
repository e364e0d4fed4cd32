"""``depfusion import colmap-dense`` and ``import depth-maps``: per-camera depth maps as a scene's matches.

A COLMAP dense workspace (``storage.colmap_dense.read_dense_workspace``) or a
folder of MVSNet-style cameras and PFM / NPY depth maps
(``storage.depth_inputs.read_depth_folder``) becomes a scene whose pairs are
chosen as ``depfusion match --pairs auto`` chooses them
(:func:`service.match.auto_pairs`) among the cameras with a depth map, and
whose correspondences are the pixels where the pair's two depth maps agree
(:func:`workers.depth_maps.consistent_matches`: relative depth difference at
most ``depth_tolerance``, forward-backward reprojection within
``max_reprojection`` pixels, both directions). The fusion then stands where
``colmap stereo_fusion`` stands. See ``docs/importers.md``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from depfusion.storage.depth_inputs import DepthInputError, read_depth, read_depth_folder
from depfusion.storage.errors import InputError
from depfusion.storage.importing import copy_image, staged_scene_dir, unique_camera_ids
from depfusion.storage.scene import Camera, Pair, Scene, load_scene, write_matches, write_scene
from depfusion.workers.depth_maps import DEPTH_TOLERANCE, MAX_REPROJECTION, consistent_matches

from .bars import progress

__all__ = ["DepthImportError", "DepthImportReport", "import_colmap_dense", "import_depth_maps", "import_depth_input"]

log = logging.getLogger(__name__)


class DepthImportError(InputError):
    """A bad option of the depth-map importers; the message names the option and its value."""


@dataclass(frozen=True)
class DepthImportReport:
    """What an import of depth maps wrote; ``str()`` is a short summary."""

    root: Path
    cameras: int
    with_depth: int
    pairs: tuple  # (camera a, camera b, correspondences)
    seconds: float
    source: str

    def __str__(self) -> str:
        lines = [f"wrote scene {self.root}: {self.cameras} cameras ({self.with_depth} with a depth map), "
                 f"{len(self.pairs)} pairs from the depth maps in {self.seconds:.1f} s"]
        lines += [f"  {a}-{b}: {n:,} consistent correspondences" for a, b, n in self.pairs]
        return "\n".join(lines)


def import_colmap_dense(workspace, out, *, depth_kind=None, **options) -> DepthImportReport:
    """A scene from a COLMAP dense workspace; ``options`` are :func:`import_depth_input`'s."""
    from depfusion.storage.colmap_dense import read_dense_workspace

    return import_depth_input(read_dense_workspace(workspace, depth_kind), out, **options)


def import_depth_maps(folder, out, **options) -> DepthImportReport:
    """A scene from a folder of images, MVSNet cameras and depth maps; ``options`` are :func:`import_depth_input`'s."""
    return import_depth_input(read_depth_folder(folder), out, **options)


def _check_options(max_pairs_per_camera, depth_tolerance, max_reprojection):
    if isinstance(max_pairs_per_camera, bool) or not isinstance(max_pairs_per_camera, (int, np.integer)) \
            or max_pairs_per_camera < 1:
        raise DepthImportError(f"--max-pairs-per-camera = {max_pairs_per_camera!r}: must be an integer >= 1")
    for name, value in (("--depth-tolerance", depth_tolerance), ("--max-reprojection", max_reprojection)):
        if not (isinstance(value, (int, float, np.floating)) and np.isfinite(value) and value > 0):
            raise DepthImportError(f"{name} = {value!r}: must be a number > 0")
    if depth_tolerance >= 1:
        raise DepthImportError(f"--depth-tolerance = {depth_tolerance!r}: a relative difference, must be < 1")


def _copy_view(root: Path, view, camera_id: str) -> Camera:
    rel, width, height = copy_image(view.image, root, camera_id, error=DepthInputError)
    if (width, height) != (view.width, view.height):
        raise DepthInputError(f"{view.image}: image size = {width}x{height}: the camera ({view.where}) is "
                              f"{view.width}x{view.height}")
    return Camera(camera_id, rel, width, height, view.K, view.R, view.C)


def _depth_camera(view):
    """The view's depth map, its camera in the map's pixels, and the map's scale (x, y) to the image."""
    depth = read_depth(view)
    h, w = depth.shape
    scale = np.array([w / view.width, h / view.height])
    K = np.diag([scale[0], scale[1], 1.0]) @ np.asarray(view.K, dtype=np.float64)
    return depth, (K, view.R, view.C), scale


def _inside(x, camera) -> np.ndarray:
    return (x[:, 0] >= -0.5) & (x[:, 0] <= camera.width - 0.5) & (x[:, 1] >= -0.5) & (x[:, 1] <= camera.height - 0.5)


def _pair_matches(root, chosen, views, cameras, depth_tolerance, max_reprojection):
    """Write each chosen pair's consistent correspondences; the pairs and their counts."""
    last_use = {c: i for i, pair in enumerate(chosen) for c in pair}
    cache, pairs, counts = {}, [], []
    for i, (a, b) in enumerate(progress(chosen, desc="depth-map pairs", unit="pair")):
        for c in (a, b):
            if c not in cache:
                cache[c] = _depth_camera(views[c])
        (da, ca, sa), (db, cb, sb) = cache[a], cache[b]
        xa, xb = consistent_matches(da, ca, db, cb, depth_tolerance=depth_tolerance, max_reprojection=max_reprojection)
        xa, xb = xa / sa, xb / sb  # the maps' pixels -> the images' (scale 1 when the sizes agree)
        keep = _inside(xa, cameras[a]) & _inside(xb, cameras[b])
        rel = f"pairs/{a}-{b}.npz"
        write_matches(root, rel, xa[keep], xb[keep])
        pairs.append(Pair((a, b), matches=rel))
        counts.append((a, b, int(keep.sum())))
        log.info("%s-%s: %d consistent correspondences", a, b, counts[-1][2])
        for c in (a, b):
            if last_use[c] == i:
                del cache[c]  # each map is held only while a pair still needs it
    return pairs, counts


def import_depth_input(depth_input, out, *, max_pairs_per_camera: int = 2, depth_tolerance: float = DEPTH_TOLERANCE,
                       max_reprojection: float = MAX_REPROJECTION, overwrite: bool = False) -> DepthImportReport:
    """Write the scene of a :class:`storage.depth_inputs.DepthInput` with its pairs' consistent correspondences.

    Parameters
    ----------
    depth_input : depfusion.storage.depth_inputs.DepthInput
    out : path
        Scene folder to create (staged beside it, validated, renamed; an
        existing non-empty folder only with ``overwrite``, and only a scene).
    max_pairs_per_camera : int
        Pairs per camera (:func:`service.match.auto_pairs`), among the cameras with a depth map.
    depth_tolerance : float
        Relative depth difference of a kept correspondence (default 1 %).
    max_reprojection : float
        Forward-backward reprojection distance in pixels (default 1).
    overwrite : bool

    Returns
    -------
    DepthImportReport
    """
    from .match import auto_pairs

    t0 = time.perf_counter()
    _check_options(max_pairs_per_camera, depth_tolerance, max_reprojection)
    inp = depth_input
    ids = unique_camera_ids([v.name for v in inp.views])
    with staged_scene_dir(out, overwrite=overwrite) as tmp:
        cameras = [_copy_view(tmp, v, cid) for v, cid in zip(inp.views, ids)]
        scene = Scene(tmp, tuple(cameras), (), None, inp.bounds, {"source": inp.source})
        views = dict(zip(ids, inp.views))
        with_depth = tuple(c for c in cameras if views[c.id].depth is not None)
        chosen = auto_pairs(replace(scene, cameras=with_depth), int(max_pairs_per_camera))
        if not chosen:
            raise DepthImportError(f"{inp.root}: cameras with depth maps = {len(with_depth)}: no two of them look at "
                                   "the scene from close enough directions with a usable baseline")
        pairs, counts = _pair_matches(tmp, chosen, views, {c.id: c for c in cameras}, float(depth_tolerance),
                                      float(max_reprojection))
        write_scene(scene.with_pairs(pairs), tmp)
    load_scene(out, check_files=False)
    report = DepthImportReport(Path(out), len(cameras), len(with_depth), tuple(counts), time.perf_counter() - t0,
                               inp.source)
    log.info("%s", report)
    return report
