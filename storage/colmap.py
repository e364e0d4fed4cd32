"""Import a COLMAP sparse model (text or binary encoding) as a scene.

A COLMAP model folder holds ``cameras``, ``images`` and ``points3D``, either
as ``.txt`` or ``.bin`` (layout of COLMAP's ``src/colmap/scene/reconstruction_io.cc``
and ``scripts/python/read_write_model.py``; both readers are written here).
Binary is read when ``cameras.bin`` and ``images.bin`` exist, else text.

Conversions (see ``docs/importers.md``):

* pose: COLMAP stores world-to-camera ``qvec = (w, x, y, z)`` and ``tvec``,
  ``x_cam = R X + t``; we store ``R`` and ``C = -R^T t`` (thesis eq. (2.10)).
* pixels: COLMAP puts the centre of the top-left pixel at (0.5, 0.5), we at
  (0, 0), so ``cx = cx_colmap - 0.5`` and ``cy = cy_colmap - 0.5``.
* PINHOLE / SIMPLE_PINHOLE cameras are copied; SIMPLE_RADIAL, RADIAL, OPENCV,
  FULL_OPENCV (OpenCV's radial-tangential model) and OPENCV_FISHEYE,
  SIMPLE_RADIAL_FISHEYE, RADIAL_FISHEYE (OpenCV's fisheye model) are
  undistorted with OpenCV into a pinhole camera of the same size.
* bounds: the 1st..99th percentile box of the 3D points, padded by 5 %.
"""

from __future__ import annotations

import logging
import struct
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from . import images
from .errors import InputError
from .importing import copy_image, header_size, read_any_image, source_file, staged_scene_dir, unique_camera_ids
from .scene import MAX_MAGNITUDE, Camera, Scene, load_scene, write_scene

__all__ = [
    "ColmapError",
    "ColmapCamera",
    "ColmapImage",
    "ColmapModel",
    "CAMERA_MODELS",
    "read_model",
    "read_model_text",
    "read_model_binary",
    "quat_to_rotation",
    "import_colmap",
]

log = logging.getLogger(__name__)

#: model id -> (name, number of parameters), as in COLMAP's camera models.
CAMERA_MODELS: dict[int, tuple[str, int]] = {
    0: ("SIMPLE_PINHOLE", 3),
    1: ("PINHOLE", 4),
    2: ("SIMPLE_RADIAL", 4),
    3: ("RADIAL", 5),
    4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8),
    6: ("FULL_OPENCV", 12),
    7: ("FOV", 5),
    8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5),
    10: ("THIN_PRISM_FISHEYE", 12),
}
_MODEL_BY_NAME = {name: (mid, n) for mid, (name, n) in CAMERA_MODELS.items()}
SUPPORTED_MODELS = (
    "SIMPLE_PINHOLE",
    "PINHOLE",
    "SIMPLE_RADIAL",
    "RADIAL",
    "OPENCV",
    "FULL_OPENCV",
    "OPENCV_FISHEYE",
    "SIMPLE_RADIAL_FISHEYE",
    "RADIAL_FISHEYE",
)

BOUNDS_PERCENTILES = (1.0, 99.0)
BOUNDS_PADDING = 0.05


class ColmapError(InputError):
    """A COLMAP model or image that cannot be used; the message names file, field and value."""


@dataclass(frozen=True)
class ColmapCamera:
    id: int
    model: str
    width: int
    height: int
    params: np.ndarray  # as COLMAP stores them (pixel centre of top-left pixel at 0.5, 0.5)
    where: str  # "file: line N" or "file: camera N", for messages


@dataclass(frozen=True)
class ColmapImage:
    id: int
    qvec: np.ndarray  # (4,) w, x, y, z, world to camera
    tvec: np.ndarray  # (3,)
    camera_id: int
    name: str
    xys: np.ndarray  # (N, 2) observations, COLMAP pixel convention
    point3D_ids: np.ndarray  # (N,) int64, -1 where none
    where: str


@dataclass(frozen=True)
class ColmapModel:
    cameras: dict[int, ColmapCamera]
    images: dict[int, ColmapImage]
    points: np.ndarray  # (M, 3) xyz
    point_ids: np.ndarray  # (M,) int64
    encoding: str  # "text" or "binary"


def quat_to_rotation(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion ``q = (w, x, y, z)`` (COLMAP's ``qvec``).

    Parameters
    ----------
    q : (4,) array_like
        Quaternion, normalised here.

    Returns
    -------
    R : (3, 3) ndarray
    """
    q = np.asarray(q, dtype=np.float64).reshape(4)
    n = np.linalg.norm(q)
    if not n > 0:
        raise ValueError(f"q must be a non-zero quaternion, got {q.tolist()}")
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


# ---------------------------------------------------------------------------
# text encoding


def _data_lines(path: Path):
    """(line number, stripped text) of every line, comments and blanks included."""
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ColmapError(f"{path}: not a text file") from None
    return [(i + 1, ln.strip()) for i, ln in enumerate(text.splitlines())]


def _num(tok: str, kind, path: Path, line_no: int, field: str):
    try:
        v = kind(tok)
    except ValueError:
        raise ColmapError(f"{path}: line {line_no}: {field} = {tok!r}: not {'an integer' if kind is int else 'a number'}") from None
    if kind is float and not (np.isfinite(v) and abs(v) <= MAX_MAGNITUDE):
        raise ColmapError(f"{path}: line {line_no}: {field} = {tok!r}: not a finite number within +-{MAX_MAGNITUDE:g}")
    return v


def _check_camera(cam_id, model, width, height, params, where, path) -> ColmapCamera:
    if model not in _MODEL_BY_NAME:
        raise ColmapError(
            f"{where}: camera {cam_id}: model = {model!r}: unknown camera model "
            f"(supported: {', '.join(SUPPORTED_MODELS)})"
        )
    n = _MODEL_BY_NAME[model][1]
    if len(params) != n:
        raise ColmapError(f"{where}: camera {cam_id}: params = {list(params)}: model {model} takes {n} parameters, got {len(params)}")
    if width <= 0 or height <= 0 or width * height > images.MAX_IMAGE_PIXELS:
        raise ColmapError(f"{where}: camera {cam_id}: width/height = {width}x{height}: must be positive, "
                          f"at most {images.MAX_IMAGE_PIXELS} pixels")
    params = np.asarray(params, dtype=np.float64)
    if not np.all(np.isfinite(params) & (np.abs(params) <= MAX_MAGNITUDE)):
        raise ColmapError(f"{where}: camera {cam_id}: params = {params.tolist()}: not finite within +-{MAX_MAGNITUDE:g}")
    return ColmapCamera(int(cam_id), model, int(width), int(height), params, where)


def _read_cameras_text(path: Path) -> dict[int, ColmapCamera]:
    cams: dict[int, ColmapCamera] = {}
    for line_no, ln in _data_lines(path):
        if not ln or ln.startswith("#"):
            continue
        f = ln.split()
        if len(f) < 4:
            raise ColmapError(f"{path}: line {line_no}: {ln[:80]!r}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]")
        cid = _num(f[0], int, path, line_no, "CAMERA_ID")
        width = _num(f[2], int, path, line_no, "WIDTH")
        height = _num(f[3], int, path, line_no, "HEIGHT")
        params = [_num(t, float, path, line_no, f"PARAMS[{k}]") for k, t in enumerate(f[4:])]
        if cid in cams:
            raise ColmapError(f"{path}: line {line_no}: CAMERA_ID = {cid}: duplicate")
        cams[cid] = _check_camera(cid, f[1], width, height, params, f"{path}: line {line_no}", path)
    return cams


def _read_images_text(path: Path) -> dict[int, ColmapImage]:
    imgs: dict[int, ColmapImage] = {}
    lines = _data_lines(path)
    i = 0
    while i < len(lines):
        line_no, ln = lines[i]
        i += 1
        if not ln or ln.startswith("#"):
            continue
        f = ln.split()
        if len(f) < 10:
            raise ColmapError(
                f"{path}: line {line_no}: {ln[:80]!r}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME"
            )
        iid = _num(f[0], int, path, line_no, "IMAGE_ID")
        q = np.array([_num(t, float, path, line_no, n) for t, n in zip(f[1:5], ("QW", "QX", "QY", "QZ"))])
        t = np.array([_num(t, float, path, line_no, n) for t, n in zip(f[5:8], ("TX", "TY", "TZ"))])
        cam_id = _num(f[8], int, path, line_no, "CAMERA_ID")
        name = " ".join(f[9:])  # COLMAP names may hold spaces
        # the next line (possibly empty) lists POINTS2D[] as (X, Y, POINT3D_ID)
        if i < len(lines):
            pts_no, pts = lines[i]
            i += 1
        else:
            pts_no, pts = line_no + 1, ""
        toks = pts.split()
        if len(toks) % 3:
            raise ColmapError(
                f"{path}: line {pts_no}: POINTS2D[] of image {iid}: {len(toks)} values, not a multiple of 3 (X Y POINT3D_ID)"
            )
        try:
            arr = np.array(toks, dtype=np.float64).reshape(-1, 3)
        except ValueError:
            bad = next(tok for tok in toks if not _is_float(tok))
            raise ColmapError(f"{path}: line {pts_no}: POINTS2D[] of image {iid}: value {bad!r}: not a number") from None
        if iid in imgs:
            raise ColmapError(f"{path}: line {line_no}: IMAGE_ID = {iid}: duplicate")
        ids = arr[:, 2]
        bad = ~(np.isfinite(ids) & (ids == np.round(ids)) & (ids >= -1) & (ids < 2.0**63))
        if bad.any():
            raise ColmapError(f"{path}: line {pts_no}: POINTS2D[] of image {iid}: POINT3D_ID = {ids[bad][0]!r}: "
                              "not an integer of -1 (none) or more")
        imgs[iid] = ColmapImage(iid, q, t, cam_id, name, arr[:, :2], ids.astype(np.int64), f"{path}: line {line_no}")
    return imgs


def _is_float(tok: str) -> bool:
    try:
        float(tok)
        return True
    except ValueError:
        return False


def _point_id(value: int, where: str) -> int:
    """A POINT3D_ID, refused beyond the 64-bit signed range the points are kept in."""
    if not 0 <= value < 1 << 63:
        raise ColmapError(f"{where}: POINT3D_ID = {value}: out of range (0 to 2^63 - 1)")
    return value


def _read_points_text(path: Path) -> tuple[np.ndarray, np.ndarray]:
    xyz, ids = [], []
    for line_no, ln in _data_lines(path):
        if not ln or ln.startswith("#"):
            continue
        f = ln.split()
        if len(f) < 8:
            raise ColmapError(f"{path}: line {line_no}: {ln[:80]!r}: expected POINT3D_ID X Y Z R G B ERROR TRACK[]")
        ids.append(_point_id(_num(f[0], int, path, line_no, "POINT3D_ID"), f"{path}: line {line_no}"))
        xyz.append([_num(t, float, path, line_no, n) for t, n in zip(f[1:4], "XYZ")])
    return np.array(xyz, dtype=np.float64).reshape(-1, 3), np.array(ids, dtype=np.int64)


def read_model_text(model_dir) -> ColmapModel:
    """Read ``cameras.txt``, ``images.txt`` and (optional) ``points3D.txt``."""
    return _read_model(model_dir, ".txt", _read_cameras_text, _read_images_text, _read_points_text, "text")


def _read_model(model_dir, suffix, read_cameras, read_images, read_points, encoding) -> ColmapModel:
    d = Path(model_dir)
    cams = read_cameras(d / f"cameras{suffix}")
    imgs = read_images(d / f"images{suffix}")
    if (d / f"points3D{suffix}").is_file():
        pts, pids = read_points(d / f"points3D{suffix}")
    else:
        pts, pids = np.zeros((0, 3)), np.zeros(0, np.int64)
    return ColmapModel(cams, imgs, pts, pids, encoding)


# ---------------------------------------------------------------------------
# binary encoding (little-endian)


class _Reader:
    def __init__(self, path: Path):
        self.path = path
        self.data = path.read_bytes()
        self.pos = 0

    def take(self, fmt: str, what: str):
        size = struct.calcsize("<" + fmt)
        if self.pos + size > len(self.data):
            raise ColmapError(
                f"{self.path}: {what} at byte {self.pos}: file ends after {len(self.data)} bytes (truncated)"
            )
        out = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return out

    def array(self, dtype, count: int, what: str) -> np.ndarray:
        dtype = np.dtype(dtype)
        size = dtype.itemsize * count
        if self.pos + size > len(self.data):
            raise ColmapError(
                f"{self.path}: {what} at byte {self.pos}: needs {size} bytes, file ends after {len(self.data)} (truncated)"
            )
        out = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.pos)
        self.pos += size
        return out

    def cstring(self, what: str) -> str:
        end = self.data.find(b"\x00", self.pos)
        if end < 0:
            raise ColmapError(f"{self.path}: {what} at byte {self.pos}: no terminating NUL (truncated)")
        raw = self.data[self.pos : end]
        self.pos = end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise ColmapError(f"{self.path}: {what} = {raw[:60]!r}: not UTF-8") from None

    def count(self, fmt: str, min_record: int, what: str) -> int:
        """A record count, refused when ``min_record`` bytes per record exceed what the file still holds
        (checked before anything the count sizes is allocated)."""
        (n,) = self.take(fmt, what)
        left = len(self.data) - self.pos
        if n * min_record > left:
            raise ColmapError(
                f"{self.path}: {what} = {n}: needs at least {n * min_record} bytes, the file holds {left} more"
            )
        return n

    def finish(self):
        if self.pos != len(self.data):
            raise ColmapError(f"{self.path}: {len(self.data) - self.pos} unexpected byte(s) after the last record at byte {self.pos}")


def _read_cameras_binary(path: Path) -> dict[int, ColmapCamera]:
    r = _Reader(path)
    n = r.count("Q", struct.calcsize("<iiQQ"), "number of cameras")
    cams: dict[int, ColmapCamera] = {}
    for k in range(n):
        cid, model_id, width, height = r.take("iiQQ", f"camera record {k}")
        if model_id not in CAMERA_MODELS:
            raise ColmapError(
                f"{path}: camera {cid}: model = id {model_id}: unknown camera model "
                f"(supported: {', '.join(SUPPORTED_MODELS)})"
            )
        name, nparams = CAMERA_MODELS[model_id]
        params = r.take("d" * nparams, f"params of camera {cid}")
        if cid in cams:
            raise ColmapError(f"{path}: camera record {k}: CAMERA_ID = {cid}: duplicate")
        cams[cid] = _check_camera(cid, name, width, height, params, str(path), path)
    r.finish()
    return cams


_POINT2D = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])


def _read_images_binary(path: Path) -> dict[int, ColmapImage]:
    r = _Reader(path)
    n = r.count("Q", struct.calcsize("<idddddddi") + 1 + 8, "number of images")  # (name: at least its NUL)
    imgs: dict[int, ColmapImage] = {}
    for k in range(n):
        rec = r.take("idddddddi", f"image record {k}")
        iid = rec[0]
        name = r.cstring(f"name of image {iid}")
        (npts,) = r.take("Q", f"number of 2D points of image {iid}")
        pts = r.array(_POINT2D, npts, f"2D points of image {iid}")
        if iid in imgs:
            raise ColmapError(f"{path}: image record {k}: IMAGE_ID = {iid}: duplicate")
        q = np.array(rec[1:5])
        t = np.array(rec[5:8])
        for label, v in (("qvec", q), ("tvec", t)):
            if not np.all(np.isfinite(v) & (np.abs(v) <= MAX_MAGNITUDE)):
                raise ColmapError(f"{path}: image {iid} ({name}): {label} = {v.tolist()}: "
                                  f"not finite within +-{MAX_MAGNITUDE:g}")
        xys = np.stack([pts["x"], pts["y"]], axis=1).astype(np.float64)
        imgs[iid] = ColmapImage(iid, q, t, rec[8], name, xys, pts["id"].astype(np.int64), f"{path}: image {iid}")
    r.finish()
    return imgs


def _read_points_binary(path: Path) -> tuple[np.ndarray, np.ndarray]:
    r = _Reader(path)
    n = r.count("Q", struct.calcsize("<QdddBBBdQ"), "number of points")
    xyz = np.empty((n, 3))
    ids = np.empty(n, np.int64)
    for k in range(n):
        rec = r.take("QdddBBBdQ", f"point record {k}")
        ids[k] = _point_id(rec[0], f"{path}: point record {k}")
        xyz[k] = rec[1:4]
        r.array("<u4", 2 * rec[8], f"track of point {rec[0]}")
    r.finish()
    return xyz, ids


def read_model_binary(model_dir) -> ColmapModel:
    """Read ``cameras.bin``, ``images.bin`` and (optional) ``points3D.bin``."""
    return _read_model(model_dir, ".bin", _read_cameras_binary, _read_images_binary, _read_points_binary, "binary")


def read_model(model_dir) -> ColmapModel:
    """Read a COLMAP model folder: binary if ``cameras.bin`` and ``images.bin`` exist, else text."""
    d = Path(model_dir)
    if not d.is_dir():
        raise ColmapError(f"{d}: MODEL_DIR: folder is missing")
    if (d / "cameras.bin").is_file() and (d / "images.bin").is_file():
        return read_model_binary(d)
    if (d / "cameras.txt").is_file() and (d / "images.txt").is_file():
        return read_model_text(d)
    raise ColmapError(f"{d}: MODEL_DIR: holds neither cameras.bin + images.bin nor cameras.txt + images.txt")


# ---------------------------------------------------------------------------
# camera models -> pinhole


def _intrinsics(cam: ColmapCamera) -> tuple[np.ndarray, np.ndarray | None, bool]:
    """(K in our pixel convention, OpenCV distortion coefficients or None, fisheye?)."""
    p = cam.params
    m = cam.model
    if m in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        extra = p[3:]
    elif m in ("PINHOLE", "OPENCV", "FULL_OPENCV", "OPENCV_FISHEYE"):
        fx, fy, cx, cy = p[:4]
        extra = p[4:]
    else:
        raise ColmapError(
            f"{cam.where}: camera {cam.id}: model = {m!r}: camera model not supported "
            f"(supported: {', '.join(SUPPORTED_MODELS)})"
        )
    if not (fx > 0 and fy > 0):
        raise ColmapError(f"{cam.where}: camera {cam.id}: params = {p.tolist()}: focal lengths must be positive")
    K = np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])
    if m in ("SIMPLE_PINHOLE", "PINHOLE"):
        return K, None, False
    if m == "SIMPLE_RADIAL":
        return K, np.array([extra[0], 0.0, 0.0, 0.0]), False
    if m == "RADIAL":
        return K, np.array([extra[0], extra[1], 0.0, 0.0]), False
    if m == "OPENCV":
        return K, np.array(extra[:4]), False
    if m == "FULL_OPENCV":
        return K, np.array(extra[:8]), False  # k1 k2 p1 p2 k3 k4 k5 k6 (rational model)
    if m == "OPENCV_FISHEYE":
        return K, np.array(extra[:4]), True
    if m == "SIMPLE_RADIAL_FISHEYE":
        return K, np.array([extra[0], 0.0, 0.0, 0.0]), True
    return K, np.array([extra[0], extra[1], 0.0, 0.0]), True  # RADIAL_FISHEYE


@dataclass
class _Undistorter:
    K: np.ndarray  # new pinhole K, our convention
    map1: np.ndarray | None
    map2: np.ndarray | None


def _undistorter(cam: ColmapCamera) -> _Undistorter:
    K, dist, fisheye = _intrinsics(cam)
    if dist is None or not np.any(dist):
        return _Undistorter(K, None, None)
    size = (cam.width, cam.height)
    if fisheye:
        D = dist.reshape(4, 1)
        newK = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(K, D, size, np.eye(3), balance=0.0)
        map1, map2 = cv2.fisheye.initUndistortRectifyMap(K, D, np.eye(3), newK, size, cv2.CV_32FC1)
    else:
        newK, _ = cv2.getOptimalNewCameraMatrix(K, dist, size, 0.0, size)
        map1, map2 = cv2.initUndistortRectifyMap(K, dist, None, newK, size, cv2.CV_32FC1)
    newK = np.array(newK, dtype=np.float64)
    newK[0, 1] = newK[1, 0] = newK[2, 0] = newK[2, 1] = 0.0
    newK[2, 2] = 1.0
    if not (np.all(np.isfinite(newK)) and newK[0, 0] > 0 and newK[1, 1] > 0):
        raise ColmapError(
            f"{cam.where}: camera {cam.id}: params = {cam.params.tolist()}: "
            f"distortion too strong to undistort into a {cam.width}x{cam.height} pinhole image"
        )
    return _Undistorter(newK, map1, map2)


def _bounds(points: np.ndarray) -> np.ndarray | None:
    points = points[np.all(np.isfinite(points) & (np.abs(points) <= MAX_MAGNITUDE), axis=1)]
    if points.shape[0] == 0:
        return None
    lo, hi = np.percentile(points, BOUNDS_PERCENTILES, axis=0)
    pad = BOUNDS_PADDING * (hi - lo)
    lo, hi = lo - pad, hi + pad
    if not np.all(lo < hi):
        log.info("3D points span a flat box %s..%s; no bounds written", lo.tolist(), hi.tolist())
        return None
    return np.stack([lo, hi])


def _check_images(model: ColmapModel, images_dir: Path) -> None:
    """Every image's camera, name (inside ``images_dir``), quaternion and, from the file's header
    alone, size, before anything is decoded or an undistortion map is built for its camera."""
    for img in model.images.values():
        if img.camera_id not in model.cameras:
            raise ColmapError(f"{img.where}: image {img.id} ({img.name}): CAMERA_ID = {img.camera_id}: no such camera")
        if not img.name:
            raise ColmapError(f"{img.where}: image {img.id}: NAME = '': must be a path relative to --images")
        src = source_file(images_dir, img.name, f"{img.where}: image {img.id}: NAME", error=ColmapError)
        n = float(np.linalg.norm(img.qvec))
        if not n > 1e-12:
            raise ColmapError(f"{img.where}: image {img.id} ({img.name}): qvec = {img.qvec.tolist()}: zero quaternion")
        cam = model.cameras[img.camera_id]
        size = header_size(src)
        if size is None:  # not PNG or JPEG (TIFF, BMP, ...): decoded to learn its size
            rgb = read_any_image(src, img.name, error=ColmapError)
            size = (rgb.shape[1], rgb.shape[0])
        if size not in ((cam.width, cam.height), (cam.height, cam.width)):
            raise ColmapError(
                f"{src}: image {img.id} ({img.name}): size = {size[0]}x{size[1]}: camera {cam.id} "
                f"({cam.where}) is {cam.width}x{cam.height}"
            )


def _scene_camera(im, cid: str, model, images_dir: Path, tmp: Path, u) -> Camera:
    """The scene camera ``cid`` of a registered image: its image copied into ``tmp`` (undistorted to
    pinhole by ``u`` when its camera is distorted), ``K`` from ``u``, ``R`` and ``C`` from the pose."""
    cam = model.cameras[im.camera_id]
    src = images_dir / im.name
    if u.map1 is None:
        rel, width, height = copy_image(src, tmp, cid, error=ColmapError)
    else:
        rgb = read_any_image(src, cid, error=ColmapError)
        height, width = rgb.shape[:2]
        if (width, height) == (cam.width, cam.height):
            rgb = cv2.remap(rgb, u.map1, u.map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            rel = f"images/{cid}.png"
            images.write_image(tmp / rel, rgb)
    if (width, height) != (cam.width, cam.height):
        raise ColmapError(
            f"{src}: image {im.id} ({im.name}): size = {width}x{height}: camera {cam.id} "
            f"({cam.where}) is {cam.width}x{cam.height}"
        )
    R = quat_to_rotation(im.qvec)
    C = -R.T @ im.tvec
    return Camera(cid, rel, width, height, u.K, R, C)


def import_colmap(model_dir, images_dir, out_dir, *, overwrite: bool = False) -> Scene:
    """Make a pinhole scene from a COLMAP sparse model and its images.

    Parameters
    ----------
    model_dir : path
        Folder with ``cameras``, ``images`` and optionally ``points3D`` in
        ``.bin`` (preferred when present) or ``.txt`` encoding.
    images_dir : path
        Folder the model's image names are relative to.
    out_dir : path
        Scene folder to create (absent or empty unless ``overwrite``).
    overwrite : bool
        Replace a non-empty ``out_dir``.

    Returns
    -------
    Scene
        One camera per registered image, ordered by image name, id = the
        name without suffix, sanitised (``-``, ``/`` -> ``_``) and unique;
        ``K`` shifted by -0.5 px to our pixel convention; distorted cameras
        undistorted into pinhole ones (images re-encoded as PNG); no pairs;
        ``bounds`` from the 3D points when there are any.

    Raises
    ------
    ColmapError
        Unreadable model (naming file, line or record, and value), unknown or
        unsupported camera model (naming file, camera id and model), an image
        that references a missing camera, a missing image file, or an image
        whose size differs from its camera's.
    ImportOutputError
        ``out_dir`` is not empty and ``overwrite`` is false.
    """
    model_dir = Path(model_dir)
    images_dir = Path(images_dir)
    model = read_model(model_dir)
    if not model.images:
        raise ColmapError(f"{model_dir}: images: the model has no registered image")
    if not images_dir.is_dir():
        raise ColmapError(f"{images_dir}: --images: folder is missing")
    _check_images(model, images_dir)
    used = sorted({img.camera_id for img in model.images.values()})
    undist = {cid: _undistorter(model.cameras[cid]) for cid in used}  # (sizes checked against the images)
    ordered = sorted(model.images.values(), key=lambda im: (im.name, im.id))
    ids = unique_camera_ids([im.name for im in ordered])
    bounds = _bounds(model.points)
    n_undist = sum(1 for im in ordered if undist[im.camera_id].map1 is not None)
    models = sorted({model.cameras[c].model for c in used})
    extra = {
        "source": f"COLMAP sparse model {model_dir} ({model.encoding}): {len(ordered)} images, "
        f"{len(model.cameras)} camera(s) ({', '.join(models)}), {model.points.shape[0]} 3D points; "
        f"{n_undist} image(s) undistorted to pinhole",
    }
    with staged_scene_dir(out_dir, overwrite=overwrite) as tmp:
        cameras = [_scene_camera(im, cid, model, images_dir, tmp, undist[im.camera_id]) for im, cid in zip(ordered, ids)]
        scene = Scene(root=tmp, cameras=tuple(cameras), pairs=(), bounds=bounds, extra=extra)
        write_scene(scene, tmp)
    log.info("wrote scene %s: %d cameras (%d undistorted)", out_dir, len(cameras), n_undist)
    return load_scene(out_dir, check_files=False)
