"""Image and raster files: 8-bit RGB PNG/JPEG, PFM and .npy disparity maps.

Images are returned as ``(H, W, 3) uint8`` arrays in RGB order (OpenCV's BGR
is converted at this boundary and never leaks out).
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError

__all__ = [
    "ImageFileError",
    "image_problem",
    "read_image",
    "write_image",
    "read_raster",
    "write_pfm",
    "atomic_write_bytes",
]

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"
_JPEG_MAGIC = b"\xff\xd8"
_JPEG_END = b"\xff\xd9"


class ImageFileError(InputError):
    """An image or raster file that cannot be used; the message names the file."""


def image_problem(path) -> str | None:
    """Why ``path`` is not a complete 8-bit PNG or JPEG, or None if it is.

    Checks existence, the file signature and the end marker (a truncated
    file lacks PNG's IEND chunk or JPEG's EOI marker), then decodes it.
    """
    path = Path(path)
    if not path.is_file():
        return "file is missing"
    data = path.read_bytes()
    if data.startswith(_PNG_MAGIC):
        if not data.rstrip(b"\x00").endswith(_PNG_END):
            return "PNG is truncated (no IEND chunk)"
    elif data.startswith(_JPEG_MAGIC):
        if not data.rstrip(b"\x00").endswith(_JPEG_END):
            return "JPEG is truncated (no end-of-image marker)"
    else:
        return "not a PNG or JPEG file"
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        return "image cannot be decoded"
    if img.dtype != np.uint8:
        return f"image is not 8-bit (dtype {img.dtype})"
    return None


def read_image(path) -> np.ndarray:
    """Read an 8-bit image as ``(H, W, 3) uint8`` RGB; grey is replicated, alpha dropped."""
    problem = image_problem(path)
    if problem is not None:
        raise ImageFileError(f"{path}: {problem}")
    img = cv2.imdecode(np.frombuffer(Path(path).read_bytes(), np.uint8), cv2.IMREAD_COLOR)
    return np.ascontiguousarray(img[:, :, ::-1])


def image_size(path) -> tuple[int, int]:
    """(width, height) of a readable image file."""
    img = read_image(path)
    return img.shape[1], img.shape[0]


def write_image(path, rgb: np.ndarray) -> None:
    """Write ``(H, W, 3) uint8`` RGB (or ``(H, W)`` grey) to PNG or JPEG by suffix, atomically."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim not in (2, 3):
        raise ValueError(f"rgb must be (H, W[, 3]) uint8, got {rgb.shape} {rgb.dtype}")
    path = Path(path)
    bgr = rgb[:, :, ::-1] if rgb.ndim == 3 else rgb
    ok, buf = cv2.imencode(path.suffix.lower() or ".png", np.ascontiguousarray(bgr))
    if not ok:
        raise ImageFileError(f"{path}: cannot encode image with suffix {path.suffix!r}")
    atomic_write_bytes(path, buf.tobytes())


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file and rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def read_pfm(path) -> np.ndarray:
    """Read a single-channel PFM (``Pf``) as float32 with row 0 at the top."""
    path = Path(path)
    with open(path, "rb") as f:
        header = f.readline().strip()
        if header not in (b"Pf", b"PF"):
            raise ImageFileError(f"{path}: not a PFM file (header {header!r})")
        dims = f.readline().split()
        while not dims:
            dims = f.readline().split()
        try:
            width, height = int(dims[0]), int(dims[1])
            scale = float(f.readline().strip())
        except (ValueError, IndexError) as exc:
            raise ImageFileError(f"{path}: malformed PFM header") from exc
        channels = 3 if header == b"PF" else 1
        dtype = "<f4" if scale < 0 else ">f4"
        count = width * height * channels
        data = np.frombuffer(f.read(), dtype=dtype)
    if data.size != count:
        raise ImageFileError(f"{path}: PFM holds {data.size} values, header says {count}")
    data = data.reshape(height, width, channels)[::-1]  # PFM rows run bottom to top
    if channels == 3:
        data = data[:, :, 0]
    return np.ascontiguousarray(data.reshape(height, width).astype(np.float32))


def write_pfm(path, array: np.ndarray) -> None:
    """Write a 2-D float array as little-endian single-channel PFM."""
    array = np.asarray(array, dtype="<f4")
    if array.ndim != 2:
        raise ValueError(f"array must be 2-D, got shape {array.shape}")
    h, w = array.shape
    header = f"Pf\n{w} {h}\n-1.0\n".encode()
    atomic_write_bytes(path, header + np.ascontiguousarray(array[::-1]).tobytes())


def read_raster(path) -> np.ndarray:
    """Read a 2-D float map from ``.pfm`` or ``.npy`` (no pickles)."""
    path = Path(path)
    if not path.is_file():
        raise ImageFileError(f"{path}: file is missing")
    if path.suffix.lower() == ".pfm":
        return read_pfm(path)
    if path.suffix.lower() == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except ValueError as exc:
            raise ImageFileError(f"{path}: cannot read .npy ({exc})") from exc
        if arr.ndim != 2:
            raise ImageFileError(f"{path}: expected a 2-D array, got shape {arr.shape}")
        return arr.astype(np.float32)
    raise ImageFileError(f"{path}: unknown raster suffix {path.suffix!r} (use .pfm or .npy)")
