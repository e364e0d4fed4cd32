"""Per-camera depth maps made by another tool, as an importer's input (``docs/importers.md``).

Two sources give the same :class:`DepthInput` (cameras, their images and
depth map files):

* a COLMAP dense workspace: :func:`storage.colmap_dense.read_dense_workspace`;
* a folder of MVSNet-style cameras with PFM or NPY depth maps:
  :func:`read_depth_folder`::

      DIR/images/<stem>.png|.jpg         the images
      DIR/cams/<stem>_cam.txt            "extrinsic", 4x4 world-to-camera [R | t; 0 0 0 1],
                                         "intrinsic", 3x3 K, then DEPTH_MIN DEPTH_INTERVAL [...]
      DIR/depths/<stem>.pfm|.npy         z-depths (0, negative or not finite: no depth)

:func:`read_depth` reads one view's depth map. Nothing here computes the
correspondences; ``service.depth_import`` does, with ``workers.depth_maps``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import images
from .errors import InputError
from .importing import _check_K, _rotation_error, header_size, orthonormalise, read_any_image, source_file
from .scene import MAX_MAGNITUDE

__all__ = ["DepthInputError", "DepthView", "DepthInput", "read_cam_file", "read_depth_folder", "read_depth",
           "DEPTH_SUFFIXES"]

log = logging.getLogger(__name__)

#: Depth map files of :func:`read_depth_folder`, in the order they are looked for.
DEPTH_SUFFIXES = (".pfm", ".npy")
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
#: |R^T R - I| up to which an extrinsic rotation is re-orthonormalised instead of refused.
ROTATION_REPAIR_TOLERANCE = 1e-4


class DepthInputError(InputError):
    """A depth-map input (cameras file, depth map, layout) that cannot be used."""


@dataclass(frozen=True)
class DepthView:
    """One camera of a depth-map input: its image, calibration and depth map file.

    ``K`` is in the depth tool's pixel coordinates, where pixel ``(col, row)``
    is the image point ``(col, row)`` (our convention) for an image of
    ``width x height``; a depth map of another size covers the same image
    (its ``K`` is scaled by the ratio of the sizes).
    """

    name: str  # the image's name in the input (its id is derived from it)
    image: Path
    width: int
    height: int
    K: np.ndarray = field(repr=False)
    R: np.ndarray = field(repr=False)
    C: np.ndarray = field(repr=False)
    depth: Path | None  # None: the camera has no depth map
    where: str  # the file (and line or record) that defines the camera, for messages


@dataclass(frozen=True)
class DepthInput:
    """What an importer of depth maps reads: the views, ordered by name, and where they came from."""

    root: Path
    views: tuple[DepthView, ...]
    bounds: np.ndarray | None
    source: str  # one line for the scene's ``source``


def read_depth(view: DepthView) -> np.ndarray:
    """The depth map of ``view`` as (h, w) float32, 0 where there is no depth.

    ``.bin`` (COLMAP), ``.pfm`` and ``.npy`` files; each file's declared size
    is checked against its length before it is read.
    """
    path = view.depth
    if path is None:
        raise ValueError(f"view {view.name!r} has no depth map")
    if path.suffix.lower() == ".bin":
        from .colmap_dense import read_mat

        depth = read_mat(path, channels=1)
    else:
        try:
            depth = images.read_raster(path)
        except images.ImageFileError as exc:
            raise DepthInputError(f"{path}: depth map = {path.name!r}: {exc}") from None
    with np.errstate(invalid="ignore"):
        return np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)


def _numbers(lines, start: int, count: int, path: Path, field_name: str) -> tuple[np.ndarray, int]:
    """``count`` numbers from the lines after ``lines[start]`` (skipping blanks), checked, and the
    index of the line after the last one read."""
    values = []
    k = start + 1
    while len(values) < count and k < len(lines):
        for tok in lines[k].split():
            try:
                v = float(tok)
            except ValueError:
                raise DepthInputError(f"{path}: line {k + 1}: {field_name} = {tok!r}: not a number") from None
            if not (np.isfinite(v) and abs(v) <= MAX_MAGNITUDE):
                raise DepthInputError(f"{path}: line {k + 1}: {field_name} = {tok!r}: not finite within "
                                      f"+-{MAX_MAGNITUDE:g}")
            values.append(v)
        k += 1
    if len(values) != count:
        raise DepthInputError(f"{path}: {field_name} = {len(values)} numbers: expected {count} after line {start + 1}")
    return np.array(values), k


def read_cam_file(path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Read an MVSNet ``*_cam.txt``: ``(K, R, C, depth range numbers)``.

    The file holds the word ``extrinsic`` and 16 numbers (world-to-camera
    ``[R | t]`` with the row ``0 0 0 1``), the word ``intrinsic`` and 9
    numbers (``K``), then optionally a line ``DEPTH_MIN DEPTH_INTERVAL
    [DEPTH_NUM DEPTH_MAX]`` (read and checked; the import does not use it).
    ``C = -R^T t``; a rotation off by up to 1e-4 is re-orthonormalised.
    """
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except UnicodeDecodeError:
        raise DepthInputError(f"{path}: (file) = {path.name!r}: not a text file") from None
    except OSError as exc:
        raise DepthInputError(f"{path}: (file) = {path.name!r}: cannot read: {exc.strerror}") from None
    words = [ln.strip().lower() for ln in lines]
    for word in ("extrinsic", "intrinsic"):
        if word not in words:
            raise DepthInputError(f"{path}: {word} = missing: an MVSNet camera file has 'extrinsic' (4x4) and "
                                  "'intrinsic' (3x3)")
    e_line, i_line = words.index("extrinsic"), words.index("intrinsic")
    E = _numbers(lines, e_line, 16, path, "extrinsic")[0].reshape(4, 4)
    K, after = _numbers(lines, i_line, 9, path, "intrinsic")
    K = K.reshape(3, 3)
    rest = [k for k in range(after, len(lines)) if lines[k].strip()]
    depth_range = np.zeros(0)
    if rest:  # DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM DEPTH_MAX]: one line
        depth_range = _numbers(lines, rest[0] - 1, len(lines[rest[0]].split()), path, "depth range")[0]
    if not np.allclose(E[3], [0, 0, 0, 1], atol=1e-9):
        raise DepthInputError(f"{path}: extrinsic row 4 = {E[3].tolist()}: must be 0 0 0 1")
    _check_K(K, f"{path}: intrinsic", error=DepthInputError)
    R = E[:3, :3]
    err = _rotation_error(R)
    if err > ROTATION_REPAIR_TOLERANCE or np.linalg.det(R) <= 0:
        raise DepthInputError(f"{path}: extrinsic rotation = {R.tolist()}: not a rotation "
                              f"(|R^T R - I| = {err:.2g}, det = {np.linalg.det(R):.3g})")
    R = orthonormalise(R)
    return K, R, -R.T @ E[:3, 3], depth_range


def _image_size(src: Path, name: str) -> tuple[int, int]:
    size = header_size(src)
    if size is None:  # not PNG or JPEG: decoded to learn its size
        rgb = read_any_image(src, name, error=DepthInputError)
        size = (rgb.shape[1], rgb.shape[0])
    return size


def read_depth_folder(root) -> DepthInput:
    """The views of a folder of images, MVSNet cameras and depth maps (layout in the module docstring).

    Every image in ``images/`` needs ``cams/<stem>_cam.txt``; a depth map
    ``depths/<stem>.pfm`` (or ``.npy``) is optional per camera, but at least
    one camera needs one.

    Raises
    ------
    DepthInputError
        A missing folder or cameras file, a malformed cameras file (naming
        the file, the line and the value), no depth map at all.
    """
    root = Path(root)
    if not root.is_dir():
        raise DepthInputError(f"{root}: DIR = {str(root)!r}: folder is missing")
    for sub in ("images", "cams"):
        if not (root / sub).is_dir():
            raise DepthInputError(f"{root / sub}: {sub}/ = missing: a depth-maps folder holds images/, cams/ "
                                  "and depths/ (docs/importers.md)")
    names = sorted(p.name for p in (root / "images").iterdir()
                   if p.is_file() and p.suffix.lower() in _IMAGE_SUFFIXES)
    if not names:
        raise DepthInputError(f"{root / 'images'}: images/ = empty: no {', '.join(_IMAGE_SUFFIXES)} file")
    views = []
    for name in names:
        stem = Path(name).stem
        image = source_file(root / "images", name, f"{root / 'images'}: image", error=DepthInputError)
        cam_file = source_file(root / "cams", f"{stem}_cam.txt", f"{root / 'cams'}: cameras file",
                               error=DepthInputError)
        if not cam_file.is_file():
            raise DepthInputError(f"{cam_file}: cameras file of image {name!r} = missing")
        K, R, C, _ = read_cam_file(cam_file)
        depth = None
        for suffix in DEPTH_SUFFIXES:
            candidate = source_file(root / "depths", stem + suffix, f"{root / 'depths'}: depth map",
                                    error=DepthInputError)
            if candidate.is_file():
                depth = candidate
                break
        width, height = _image_size(image, name)
        views.append(DepthView(name, image, width, height, K, R, C, depth, str(cam_file)))
    with_depth = sum(v.depth is not None for v in views)
    if not with_depth:
        raise DepthInputError(f"{root / 'depths'}: depths/ = no depth map: none of the {len(views)} images has a "
                              f"depths/<stem>.pfm or .npy")
    source = f"depth maps {root}: {len(views)} images, {with_depth} depth maps (MVSNet cameras)"
    return DepthInput(root, tuple(views), None, source)
