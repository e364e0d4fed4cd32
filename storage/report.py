"""Files of ``depfusion report``: the report folder, its PNG figures, HTML and
the vendored viewer assets (package data under ``service/report/assets``).

A report is written into ``DIR.tmp-<pid>`` beside ``DIR`` and renamed into
place when complete (:class:`ReportFolder`), so a failed report leaves
nothing and an old report is replaced only by a complete new one. A folder
is replaced only when it is empty or a previous report (it holds the marker
file :data:`MARKER`); anything else is refused with :class:`ReportDirError`.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import uuid
from importlib import resources
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError
from .images import atomic_write_bytes

__all__ = [
    "MARKER",
    "ReportDirError",
    "ReportFolder",
    "write_png",
    "read_png_size",
    "read_asset",
    "read_bytes",
    "javascript_global",
]

#: Marker file that identifies a depfusion report folder (safe to replace).
MARKER = ".depfusion-report"
ASSET_PACKAGE = "depfusion.service.report"
ASSET_DIR = "assets"


class ReportDirError(InputError):
    """An output folder the report may not use; the message names it."""


def write_png(path, pixels) -> Path:
    """Write ``(h, w, 3|4) uint8`` RGB(A) pixels as a PNG, atomically (temp + rename)."""
    pixels = np.asarray(pixels)
    if pixels.ndim != 3 or pixels.shape[2] not in (3, 4) or pixels.dtype != np.uint8:
        raise ValueError(f"pixels must be an (h, w, 3 or 4) uint8 array, got {pixels.dtype} {pixels.shape}")
    bgr = cv2.cvtColor(pixels, cv2.COLOR_RGBA2BGRA if pixels.shape[2] == 4 else cv2.COLOR_RGB2BGR)
    ok, data = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
        raise OSError(f"{path}: PNG encoding failed")
    path = Path(path)
    atomic_write_bytes(path, data.tobytes())
    return path


def read_png_size(path) -> tuple[int, int]:
    """``(height, width)`` of a PNG file, from its IHDR chunk."""
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(24)
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        raise ReportDirError(f"{path}: (file) = {str(path)!r}: not a PNG file")
    return int.from_bytes(head[20:24], "big"), int.from_bytes(head[16:20], "big")


def read_asset(name: str) -> bytes:
    """A packaged viewer asset, e.g. ``read_asset("three/build/three.core.min.js")``."""
    node = resources.files(ASSET_PACKAGE).joinpath(ASSET_DIR)
    for part in name.split("/"):
        node = node.joinpath(part)
    if not node.is_file():
        raise FileNotFoundError(f"packaged report asset {ASSET_PACKAGE}/{ASSET_DIR}/{name} is missing (broken install?)")
    return node.read_bytes()


def read_bytes(path) -> bytes:
    """The bytes of a file the report embeds (e.g. the exported GLB)."""
    path = Path(path)
    try:
        return path.read_bytes()
    except OSError as exc:
        raise ReportDirError(f"{path}: (file) = {str(path)!r}: cannot read: {exc.strerror or exc}") from None


def javascript_global(name: str, value) -> str:
    """A classic script that sets ``window[name]`` to a JSON value (bytes: base64 text).

    Classic scripts load from ``file://`` pages where ``fetch`` and module
    scripts do not, so data and code reach the viewer this way.
    """
    if isinstance(value, (bytes, bytearray, memoryview)):
        value = base64.b64encode(bytes(value)).decode("ascii")
    text = json.dumps(value, separators=(",", ":")).replace("</", "<\\/")
    return f"window[{json.dumps(name)}] = {text};\n"


def _is_replaceable(path: Path) -> bool:
    return path.is_dir() and ((path / MARKER).is_file() or not any(path.iterdir()))


class ReportFolder:
    """A report being written: files go to a staging folder, :meth:`finish` renames it to ``out``.

    Use as a context manager; on an exception the staging folder is deleted
    and ``out`` is left as it was.
    """

    def __init__(self, out):
        self.out = Path(out).absolute()
        if self.out.exists() and not _is_replaceable(self.out):
            kind = "a file" if not self.out.is_dir() else "a non-empty folder that is not a depfusion report"
            raise ReportDirError(f"{self.out}: (-o) = {str(self.out)!r}: exists and is {kind}; refusing to replace it")
        self.staging = self.out.with_name(f"{self.out.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
        self.staging.mkdir(parents=True)
        (self.staging / MARKER).write_text("depfusion report\n")

    def path(self, rel: str) -> Path:
        """Absolute staging path of ``rel`` (parents created), e.g. for a writer that takes a path."""
        p = self.staging / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def png(self, rel: str, pixels) -> str:
        write_png(self.path(rel), pixels)
        return rel

    def text(self, rel: str, text: str) -> str:
        atomic_write_bytes(self.path(rel), text.encode("utf-8"))
        return rel

    def data(self, rel: str, data: bytes) -> str:
        atomic_write_bytes(self.path(rel), bytes(data))
        return rel

    def finish(self) -> Path:
        """Move the complete report to ``out`` (replacing an old report there)."""
        if self.out.exists():
            if not _is_replaceable(self.out):
                raise ReportDirError(f"{self.out}: (-o) = {str(self.out)!r}: appeared while the report was written; not replacing it")
            old = self.out.with_name(f"{self.out.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}")
            os.rename(self.out, old)
            try:
                os.rename(self.staging, self.out)
            except BaseException:
                os.rename(old, self.out)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(self.staging, self.out)
        return self.out

    def abort(self) -> None:
        shutil.rmtree(self.staging, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            self.abort()
        return False
