"""Writing synthetic scenes: the scene folder, images and ground truth.

Layout (``docs/synthetic.md``)::

    SCENE/scene.json                 depfusion-scene/1 (written by depfusion.storage.scene.write_scene)
    SCENE/images/<cam>.png           8-bit RGB
    SCENE/gt/depth/<cam>.npy         float32 (H, W) z-depth at pixel centres, 0 = no surface
    SCENE/gt/mesh.ply                the exact surfaces, triangulated
    SCENE/gt/cameras_true.json       {"cameras": [{"id": "cam00", "C": [x, y, z]}, ...]}
    SCENE/gt/info.json               how the scene was made (name, seed, tolerances, ...)

A scene is built in a hidden temporary folder beside ``out`` and renamed into
place only when complete (:func:`staged_directory`).
"""

from __future__ import annotations

import io
import json
import os
import shutil
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .errors import InputError
from .jsonfile import read_json
from .importing import check_out_folder
from .images import ImageFileError, atomic_write_bytes, read_raster, write_image
from .mesh import MeshPart, write_ply
from .scene import Scene, is_scene_folder, write_scene

__all__ = [
    "OutputExistsError",
    "GroundTruthError",
    "staged_directory",
    "write_synthetic_scene",
    "write_cameras_true",
    "read_cameras_true",
    "read_gt_depth",
    "read_gt_info",
]


class OutputExistsError(InputError):
    """The output folder exists and is not empty (and overwriting was not asked for)."""


class GroundTruthError(InputError):
    """A ground-truth file that cannot be used; the message names file, field and value."""


def _check_out(out: Path, overwrite: bool, replaceable) -> None:
    check_out_folder(out, overwrite, OutputExistsError, replaceable)


@contextmanager
def staged_directory(out, *, overwrite: bool = False, replaceable=is_scene_folder):
    """Yield a fresh temporary folder beside ``out``; on success rename it to ``out``.

    Refuses a non-empty ``out`` unless ``overwrite``, and even then unless
    ``replaceable(out)`` (by default: it is a depfusion scene). On an
    exception the temporary folder is removed and ``out`` is left untouched.
    """
    out = Path(out)
    _check_out(out, overwrite, replaceable)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        yield tmp
        _check_out(out, overwrite, replaceable)
        if out.exists():
            old = out.parent / f".{out.name}.old{os.getpid()}"
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _npy_bytes(array) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    return buf.getvalue()


def write_cameras_true(root, centres: dict) -> Path:
    """Write ``gt/cameras_true.json`` from ``{camera id: (3,) centre}``."""
    path = Path(root) / "gt" / "cameras_true.json"
    doc = {"cameras": [{"id": cid, "C": [float(v) for v in np.asarray(C, float).reshape(3)]} for cid, C in centres.items()]}
    atomic_write_bytes(path, (json.dumps(doc, indent=1, allow_nan=False) + "\n").encode())
    return path


def write_synthetic_scene(root, scene: Scene, images: dict, depths: dict, mesh, centres_true: dict, info: dict) -> Path:
    """Write a complete synthetic scene into ``root`` (normally a :func:`staged_directory`).

    Parameters
    ----------
    scene : Scene
        Cameras (with ``image`` paths relative to ``root``), pairs, bounds.
    images : {camera id: (H, W, 3) uint8}
    depths : {camera id: (H, W) float} z-depth, 0 where no surface (stored float32).
    mesh : (vertices (V, 3), faces (F, 3), colours (V, 3) uint8 or None)
    centres_true : {camera id: (3,)} true camera centres.
    info : dict, JSON-serialisable description, written to gt/info.json.
    """
    root = Path(root)
    for cam in scene.cameras:
        img = images[cam.id]
        if img.shape != (cam.height, cam.width, 3):
            raise ValueError(f"images[{cam.id!r}] has shape {img.shape}, camera is {cam.width}x{cam.height}")
        write_image(root / cam.image, img)
        depth = np.asarray(depths[cam.id], dtype=np.float32)
        if depth.shape != (cam.height, cam.width):
            raise ValueError(f"depths[{cam.id!r}] has shape {depth.shape}, camera is {cam.width}x{cam.height}")
        atomic_write_bytes(root / "gt" / "depth" / f"{cam.id}.npy", _npy_bytes(depth))
    vertices, faces, colours = mesh
    if colours is None:
        colours = np.full((len(vertices), 3), 200, dtype=np.uint8)
    write_ply(root / "gt" / "mesh.ply", [MeshPart("gt", 0, vertices, faces, colours)])
    write_cameras_true(root, centres_true)
    atomic_write_bytes(root / "gt" / "info.json", (json.dumps(info, indent=1, allow_nan=False) + "\n").encode())
    write_scene(scene, root)
    return root


def read_cameras_true(root) -> dict:
    """``{camera id: (3,) ndarray}`` from ``root/gt/cameras_true.json``."""
    path = Path(root) / "gt" / "cameras_true.json"
    doc = read_json(path, GroundTruthError)
    cams = doc.get("cameras") if isinstance(doc, dict) else None
    if not isinstance(cams, list):
        raise GroundTruthError(f"{path}: cameras = {cams!r}: must be a list")
    out = {}
    for i, c in enumerate(cams):
        try:
            C = np.array(c["C"], dtype=np.float64)
            cid = c["id"]
        except (TypeError, KeyError, ValueError):
            raise GroundTruthError(f"{path}: cameras[{i}] = {c!r}: needs 'id' and 'C' [x, y, z]") from None
        if C.shape != (3,) or not np.all(np.isfinite(C)):
            raise GroundTruthError(f"{path}: cameras[{i}].C = {c['C']!r}: must be 3 finite numbers")
        out[str(cid)] = C
    return out


def read_gt_depth(root, camera_id: str) -> np.ndarray:
    """The ground-truth z-depth map ``gt/depth/<camera_id>.npy`` (float32, 0 = no surface)."""
    path = Path(root) / "gt" / "depth" / f"{camera_id}.npy"
    try:
        return read_raster(path)
    except ImageFileError as exc:
        raise GroundTruthError(f"ground-truth depth of {camera_id!r}: {exc}") from None


def read_gt_info(root) -> dict:
    """The description ``gt/info.json`` written with a synthetic scene."""
    return read_json(Path(root) / "gt" / "info.json", GroundTruthError)
