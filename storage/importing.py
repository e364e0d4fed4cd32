"""Helpers shared by the importers (storage.middlebury, storage.colmap).

Staged, atomic creation of a scene folder, camera-id sanitising, image
copying and rotation repair.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np

from . import images
from .errors import InputError
from .scene import load_scene

class ImportOutputError(InputError):
    """The output folder of an import cannot be written (e.g. exists and is not empty)."""


_BAD_ID_CHARS = re.compile(r"[^A-Za-z0-9_.]")


def sanitise_camera_id(name: str) -> str:
    """A camera id from an image name: its path without suffix, with any character
    other than letters, digits, '_' and '.' (notably '-', '/', spaces) turned into '_'."""
    stem = str(Path(name.replace("\\", "/")).with_suffix("")) if name else ""
    stem = stem.replace(os.sep, "/")
    cid = _BAD_ID_CHARS.sub("_", stem).strip(".")
    return cid or "camera"


def unique_camera_ids(names) -> list[str]:
    """Sanitised ids for ``names``, made unique by appending ``_2``, ``_3``, ..."""
    out: list[str] = []
    used: set[str] = set()
    for name in names:
        base = sanitise_camera_id(name)
        cid, k = base, 2
        while cid in used:
            cid = f"{base}_{k}"
            k += 1
        used.add(cid)
        out.append(cid)
    return out


def copy_image(src, dest_dir, camera_id: str, error=InputError) -> tuple[str, int, int]:
    """Put image ``src`` into ``dest_dir/images/`` as camera ``camera_id``.

    PNG and JPEG files are copied byte for byte (as ``<id>.png`` / ``<id>.jpg``);
    any other 8-bit format OpenCV decodes (TIFF, BMP, ...) is written as PNG.

    Returns
    -------
    (relative path, width, height)
    """
    src = Path(src)
    if not src.is_file():
        raise error(f"{src}: image (camera {camera_id}): file is missing")
    head = src.read_bytes()[:8]
    if head.startswith(images._PNG_MAGIC) or head.startswith(images._JPEG_MAGIC):
        problem = images.image_problem(src)
        if problem is not None:
            raise error(f"{src}: image (camera {camera_id}): {problem}")
        suffix = ".png" if head.startswith(images._PNG_MAGIC) else ".jpg"
        rel = f"images/{camera_id}{suffix}"
        (Path(dest_dir) / "images").mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, Path(dest_dir) / rel)
        width, height = _image_size(src)
        return rel, width, height
    rgb = read_any_image(src, camera_id, error=error)
    rel = f"images/{camera_id}.png"
    images.write_image(Path(dest_dir) / rel, rgb)
    return rel, rgb.shape[1], rgb.shape[0]


def read_any_image(src, camera_id: str, error=InputError) -> np.ndarray:
    """Read any 8-bit image OpenCV decodes as ``(H, W, 3) uint8`` RGB."""
    src = Path(src)
    if not src.is_file():
        raise error(f"{src}: image (camera {camera_id}): file is missing")
    data = np.frombuffer(src.read_bytes(), np.uint8)
    raw = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise error(f"{src}: image (camera {camera_id}): not an image OpenCV can decode")
    if raw.dtype != np.uint8:
        raise error(f"{src}: image (camera {camera_id}): not 8-bit (dtype {raw.dtype})")
    problem = images.image_problem(src)
    if problem is not None and problem != "not a PNG or JPEG file":
        raise error(f"{src}: image (camera {camera_id}): {problem}")
    bgr = cv2.imdecode(data, cv2.IMREAD_COLOR)
    return np.ascontiguousarray(bgr[:, :, ::-1])


def _image_size(path: Path) -> tuple[int, int]:
    img = cv2.imdecode(np.frombuffer(path.read_bytes(), np.uint8), cv2.IMREAD_UNCHANGED)
    return int(img.shape[1]), int(img.shape[0])


@contextlib.contextmanager
def staged_scene_dir(out_dir, *, overwrite: bool = False):
    """Build a scene in a temporary folder beside ``out_dir``, then move it into place.

    Yields the temporary folder. On normal exit the folder is validated with
    :func:`storage.scene.load_scene` (every file checked) and renamed to
    ``out_dir``; on any error it is removed and ``out_dir`` is left as it was.
    A non-empty ``out_dir`` is refused unless ``overwrite``.
    """
    out_dir = Path(out_dir)
    if out_dir.exists():
        if not out_dir.is_dir():
            raise ImportOutputError(f"{out_dir}: --out: exists and is not a folder")
        if any(out_dir.iterdir()) and not overwrite:
            raise ImportOutputError(f"{out_dir}: --out: folder exists and is not empty; remove it or choose another folder (overwrite=True replaces it)")
    parent = out_dir.absolute().parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=parent))
    os.chmod(tmp, 0o755)  # mkdtemp makes it private; a scene folder is an ordinary folder
    try:
        yield tmp
        load_scene(tmp)  # validate before anything is moved into place
        old = None
        if out_dir.exists():
            if any(out_dir.iterdir()):
                old = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.old-", dir=parent))
                os.replace(out_dir, old / "scene")
            else:
                out_dir.rmdir()
        os.replace(tmp, out_dir)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def orthonormalise(R: np.ndarray) -> np.ndarray:
    """The rotation nearest to ``R`` (Frobenius norm): ``U V^T`` from the SVD of ``R``."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    return U @ Vt


def _rotation_error(R: np.ndarray) -> float:
    return float(np.max(np.abs(R.T @ R - np.eye(3))))


def _check_K(K: np.ndarray, where: str, error=InputError) -> None:
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise error(f"{where}: K = {K.tolist()}: must be upper-triangular with K[2][2] = 1")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise error(f"{where}: K = {K.tolist()}: focal lengths K[0][0] and K[1][1] must be positive")


