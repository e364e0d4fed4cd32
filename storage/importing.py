"""Helpers shared by the importers (depfusion.storage.middlebury, depfusion.storage.colmap).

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

import numpy as np

from . import images
from .errors import InputError
from .scene import FORMAT as SCENE_FORMAT
from .scene import is_scene_folder, load_scene, path_problem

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


def source_file(folder, name: str, where: str, error=InputError) -> Path:
    """``folder/name`` for an image an importer's input names, refused (``error``, naming
    ``where``) when it is absolute, holds ``..`` or resolves (symbolic links followed)
    outside ``folder``."""
    problem = path_problem(folder, name)
    if problem is not None:
        raise error(f"{where} = {name!r}: {problem} (the images folder {folder})")
    return Path(folder) / name


def copy_image(src, dest_dir, camera_id: str, error=InputError) -> tuple[str, int, int]:
    """Put image ``src`` into ``dest_dir/images/`` as camera ``camera_id``.

    PNG and JPEG files are copied byte for byte (as ``<id>.png`` / ``<id>.jpg``);
    any other 8-bit format OpenCV decodes (TIFF, BMP, ...) is written as PNG.
    The file is decoded once, to check it.

    Returns
    -------
    (relative path, width, height)
    """
    src = Path(src)
    data = _source_bytes(src, camera_id, error)
    problem, rgb = images.decode_any(src, data)
    if problem is not None:
        raise error(f"{src}: image (camera {camera_id}) = {src.name!r}: {problem}")
    (Path(dest_dir) / "images").mkdir(parents=True, exist_ok=True)
    if data.startswith((images._PNG_MAGIC, images._JPEG_MAGIC)):
        rel = f"images/{camera_id}{'.png' if data.startswith(images._PNG_MAGIC) else '.jpg'}"
        images.atomic_write_bytes(Path(dest_dir) / rel, data)
    else:
        rel = f"images/{camera_id}.png"
        images.write_image(Path(dest_dir) / rel, rgb)
    return rel, rgb.shape[1], rgb.shape[0]


def _source_bytes(src: Path, camera_id: str, error) -> bytes:
    if not src.is_file():
        raise error(f"{src}: image (camera {camera_id}) = {src.name!r}: file is missing")
    try:
        return src.read_bytes()
    except OSError as exc:
        raise error(f"{src}: image (camera {camera_id}) = {src.name!r}: cannot read: {exc.strerror}") from None


def read_any_image(src, camera_id: str, error=InputError) -> np.ndarray:
    """Read any 8-bit image OpenCV decodes as ``(H, W, 3) uint8`` RGB (one decode)."""
    src = Path(src)
    problem, rgb = images.decode_any(src, _source_bytes(src, camera_id, error))
    if problem is not None:
        raise error(f"{src}: image (camera {camera_id}) = {src.name!r}: {problem}")
    return rgb


def header_size(src) -> tuple[int, int] | None:
    """(width, height) a PNG or JPEG file's header gives (no decoding), None for other files."""
    try:
        with open(src, "rb") as f:
            head = f.read(1 << 16)
    except OSError:
        return None
    return images.header_size(head)


@contextlib.contextmanager
def staged_scene_dir(out_dir, *, overwrite: bool = False):
    """Build a scene in a temporary folder beside ``out_dir``, then move it into place.

    Yields the temporary folder. On normal exit the folder is validated with
    :func:`storage.scene.load_scene` (every file checked) and renamed to
    ``out_dir``; on any error it is removed and ``out_dir`` is left as it was.
    A non-empty ``out_dir`` is refused unless ``overwrite``, and even then
    unless it is a depfusion scene (:func:`storage.scene.is_scene_folder`).
    """
    out_dir = Path(out_dir)
    _check_out_dir(out_dir, overwrite)
    parent = out_dir.absolute().parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=parent))
    os.chmod(tmp, 0o755)  # mkdtemp makes it private; a scene folder is an ordinary folder
    try:
        yield tmp
        load_scene(tmp)  # validate before anything is moved into place
        _check_out_dir(out_dir, overwrite)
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


def _check_out_dir(out_dir: Path, overwrite: bool) -> None:
    check_out_folder(out_dir, overwrite, ImportOutputError)


def check_out_folder(out: Path, overwrite: bool, error, replaceable=is_scene_folder, flag: str = "--out") -> None:
    """Refuse (``error``) an output folder (the option ``flag``) that is a file, or a non-empty folder
    without ``overwrite`` or that ``replaceable`` (by default :func:`storage.scene.is_scene_folder`) does
    not accept."""
    if not (out.exists() or out.is_symlink()):
        return
    where = f"{out}: {flag} = {str(out)!r}"
    if not out.is_dir():
        raise error(f"{where}: exists and is not a folder")
    if not any(out.iterdir()):
        return
    if not overwrite:
        raise error(f"{where}: folder exists and is not empty; remove it or choose another "
                    "folder (--overwrite replaces a folder depfusion wrote)")
    if not replaceable(out):
        raise error(f"{where}: folder is not empty and is not one depfusion wrote (for a scene: scene.json "
                    f"of format {SCENE_FORMAT!r}); refusing to replace it")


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


