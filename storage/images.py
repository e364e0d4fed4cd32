"""Image and raster files: 8-bit RGB PNG/JPEG, PFM and .npy disparity maps.

Images are returned as ``(H, W, 3) uint8`` arrays in RGB order (OpenCV's BGR
is converted at this boundary and never leaks out).
"""

from __future__ import annotations

import contextlib
import logging
import os
import struct
import sys
import tempfile
import threading
from pathlib import Path

import cv2
import numpy as np

from .arrays import ArrayFileError, load_npy
from .errors import InputError

log = logging.getLogger(__name__)

__all__ = [
    "ImageFileError",
    "MAX_IMAGE_PIXELS",
    "header_size",
    "inspect_image",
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


#: The most pixels an image may have (width x height): 2^28, e.g. 16384 x 16384; larger headers are
#: refused before anything is decoded (a PNG header can claim any size in a few bytes).
MAX_IMAGE_PIXELS = 1 << 28


def header_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR chunk or a JPEG's start-of-frame marker, or None.

    Read from the header alone, before any pixel is decoded (a JPEG's EXIF
    orientation may swap the two in the decoded image).
    """
    if data.startswith(_PNG_MAGIC):
        if len(data) < 24 or data[12:16] != b"IHDR":
            return None
        return struct.unpack(">II", data[16:24])
    if not data.startswith(_JPEG_MAGIC):
        return None
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0x01, 0xD8) or 0xD0 <= marker <= 0xD7:  # no length field
            pos += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image or start of scan before any frame header
            return None
        (length,) = struct.unpack(">H", data[pos + 2 : pos + 4])
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # SOFn
            if pos + 9 > len(data):
                return None
            height, width = struct.unpack(">HH", data[pos + 5 : pos + 9])
            return width, height
        pos += 2 + length
    return None


@contextlib.contextmanager
def _captured_stderr():
    """Collect what C libraries (libjpeg, libpng) print on file descriptor 2 meanwhile.

    Yields a list that holds the text afterwards. Where descriptor 2 cannot be
    redirected, nothing is collected."""
    out: list[str] = []
    with _STDERR_LOCK, tempfile.TemporaryFile() as f:
        try:
            sys.stderr.flush()
            saved = os.dup(2)
        except (OSError, ValueError):
            yield out
            return
        os.dup2(f.fileno(), 2)
        try:
            yield out
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            f.seek(0)
            out.append(f.read(4096).decode("utf-8", "replace").strip())


_STDERR_LOCK = threading.Lock()


def _decode(path, data: bytes):
    """(``(H, W, 3) uint8`` RGB image, problem): one full decode, EXIF orientation applied."""
    with _captured_stderr() as said:
        try:
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH)
        except cv2.error as exc:
            img, err = None, str(exc).strip().splitlines()[-1][:160]
        else:
            err = None
    if said and said[0]:
        log.warning("%s: the image decoder said: %s", path, " ".join(said[0].split())[:300])
    if img is None:
        return None, "image cannot be decoded" + (f" ({err})" if err else "")
    if img.dtype != np.uint8:
        return None, f"image is not 8-bit (dtype {img.dtype})"
    return np.ascontiguousarray(img[:, :, ::-1]), None


def inspect_image(path, size: tuple[int, int] | None = None):
    """``(problem, image)``: why ``path`` is not a complete 8-bit PNG or JPEG (None if it is), and
    its pixels as ``(H, W, 3) uint8`` RGB (None on a problem), from one decode.

    Checks existence, emptiness, the signature, the end marker (a truncated
    file lacks PNG's IEND chunk or JPEG's EOI marker) and the size in the
    header (at most :data:`MAX_IMAGE_PIXELS`; with ``size`` = (width, height),
    that size), all before decoding.
    """
    path = Path(path)
    if not path.is_file():
        return "file is missing", None
    data = path.read_bytes()
    if not data:
        return "file is empty (0 bytes)", None
    if data.startswith(_PNG_MAGIC):
        if not data.rstrip(b"\x00").endswith(_PNG_END):
            return "PNG is truncated (no IEND chunk)", None
    elif data.startswith(_JPEG_MAGIC):
        if not data.rstrip(b"\x00").endswith(_JPEG_END):
            return "JPEG is truncated (no end-of-image marker)", None
    else:
        return "not a PNG or JPEG file", None
    dims = header_size(data)
    if dims is None:
        return "the header gives no image size (damaged PNG IHDR or JPEG frame header)", None
    w, h = dims
    if w <= 0 or h <= 0:
        return f"the header says {w}x{h} pixels", None
    if w * h > MAX_IMAGE_PIXELS:
        return f"the header says {w}x{h} pixels, more than the {MAX_IMAGE_PIXELS} (2^28) an image may have", None
    if size is not None and tuple(size) not in ((w, h), (h, w)):
        return f"image is {w}x{h}", None
    img, problem = _decode(path, data)
    if problem is None and size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        problem = f"image is {img.shape[1]}x{img.shape[0]}"
    return problem, img


def image_problem(path) -> str | None:
    """Why ``path`` is not a complete 8-bit PNG or JPEG, or None if it is (see :func:`inspect_image`)."""
    return inspect_image(path)[0]


def read_image(path) -> np.ndarray:
    """Read an 8-bit image as ``(H, W, 3) uint8`` RGB; grey is replicated, alpha dropped."""
    problem, img = inspect_image(path)
    if problem is not None:
        raise ImageFileError(f"{path}: {problem}")
    return img


def decode_any(path, data: bytes):
    """``(problem, RGB image)`` of any format OpenCV decodes (TIFF, BMP, ...), one decode; PNG and
    JPEG files get every check of :func:`inspect_image`."""
    if not data:
        return "file is empty (0 bytes)", None
    if data.startswith((_PNG_MAGIC, _JPEG_MAGIC)):
        return inspect_image(path)
    img, problem = _decode(path, data)
    if problem is not None and problem.startswith("image cannot be decoded"):
        problem = "not an image OpenCV can decode" + problem[len("image cannot be decoded"):]
    if img is not None and img.shape[0] * img.shape[1] > MAX_IMAGE_PIXELS:
        return f"image is {img.shape[1]}x{img.shape[0]}, more than {MAX_IMAGE_PIXELS} pixels", None
    return problem, img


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
        header = f.readline(16).strip()
        if header not in (b"Pf", b"PF"):
            raise ImageFileError(f"{path}: not a PFM file (header {header[:16]!r})")
        dims = f.readline(64).split()
        while not dims:
            line = f.readline(64)
            if not line:
                raise ImageFileError(f"{path}: malformed PFM header (no width and height)")
            dims = line.split()
        try:
            width, height = int(dims[0]), int(dims[1])
            scale = float(f.readline(64).strip())
        except (ValueError, IndexError):
            raise ImageFileError(f"{path}: malformed PFM header") from None
        if width <= 0 or height <= 0 or width * height > MAX_IMAGE_PIXELS or not np.isfinite(scale) or scale == 0:
            raise ImageFileError(f"{path}: PFM header = {width} {height} {scale}: needs positive sides of at most "
                                 f"{MAX_IMAGE_PIXELS} pixels and a non-zero scale")
        channels = 3 if header == b"PF" else 1
        dtype = "<f4" if scale < 0 else ">f4"
        count = width * height * channels
        held = os.fstat(f.fileno()).st_size - f.tell()
        if held != 4 * count:  # before anything the header sizes is allocated
            raise ImageFileError(f"{path}: PFM header = {width} {height}: needs {4 * count} bytes of data, "
                                 f"the file holds {held}")
        data = f.read(4 * count)
    if len(data) != 4 * count:
        raise ImageFileError(f"{path}: PFM holds {len(data) // 4} values, header says {count}")
    data = np.frombuffer(data, dtype=dtype).reshape(height, width, channels)[::-1]  # PFM rows run bottom to top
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
    """Read a 2-D float map from ``.pfm`` or ``.npy`` (numbers only, no pickles; checked before reading)."""
    path = Path(path)
    if not path.is_file():
        raise ImageFileError(f"{path}: file is missing")
    if path.suffix.lower() == ".pfm":
        return read_pfm(path)
    if path.suffix.lower() == ".npy":
        try:
            arr = load_npy(path, kinds="fiu")
        except ArrayFileError as exc:
            raise ImageFileError(f"{path}: cannot read .npy: {exc}") from None
        if arr.ndim != 2:
            raise ImageFileError(f"{path}: expected a 2-D array, got shape {arr.shape}")
        if arr.size > MAX_IMAGE_PIXELS:
            raise ImageFileError(f"{path}: shape {arr.shape}: more than {MAX_IMAGE_PIXELS} values")
        return arr.astype(np.float32)
    raise ImageFileError(f"{path}: unknown raster suffix {path.suffix!r} (use .pfm or .npy)")
