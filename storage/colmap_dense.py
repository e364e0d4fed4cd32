"""COLMAP dense workspaces: writing one (``benchmarks/peers.py``, ``depfusion synth --colmap-dense``,
``depfusion export --format colmap-dense``) and reading one (``depfusion import colmap-dense``).

COLMAP's stereo fusion (``colmap stereo_fusion``, ``pycolmap.stereo_fusion``)
reads a workspace folder::

    WORKSPACE/images/<name>                          the images (colours of the fused points)
    WORKSPACE/sparse/{cameras,images,points3D}.bin   the sparse model (binary or text encoding)
    WORKSPACE/stereo/depth_maps/<name>.geometric.bin (or .photometric.bin)
    WORKSPACE/stereo/normal_maps/<name>.geometric.bin
    WORKSPACE/stereo/fusion.cfg                      one image name per line: the images to fuse

Two things that are easy to get wrong (both checked by the benchmark with
pycolmap's own readers):

* ``.bin`` maps (COLMAP's ``mvs::Mat``) are an ASCII header ``W&H&C&``
  followed by float32 little-endian values **channel-planar**: the whole
  first channel in row-major order, then the second, ... (normal maps have 3
  channels; COLMAP's ``read_array`` reshapes the data to (W, H, C) in
  Fortran order). Writing an (H, W, 3) array as it lies in memory
  (interleaved) gives scrambled normals.
* The fusion walks from a pixel to the other images only through the image
  pairs that share points of the sparse model (``GetMaxOverlappingImages``),
  so the sparse model must carry points with tracks; without them every
  image is fused on its own.

Pixel coordinates: COLMAP's sparse models put the centre of the top-left
pixel at (0.5, 0.5), but its dense stages (patch match, fusion) back-project
depth pixel ``(col, row)`` as the image point ``(col, row)`` with the model's
``K``. Our convention puts that pixel centre at (0, 0), so in a dense
workspace ``K`` (and the 2D observations, projected with it) are written
**unchanged** and read unchanged: the fusion's points are then exactly our
back-projections (thesis eq. (2.5)). A reader of the sparse model in
COLMAP's convention (``storage.colmap``) sees ``cx, cy`` half a pixel
smaller. A sparse model written for ``depfusion import colmap`` alone
(``half_pixel=True``) adds the half pixel, so that importer gives back the
cameras exactly.

A workspace this module writes holds the marker file ``.depfusion-workspace``;
only such a folder is ever replaced (``overwrite``).
"""

from __future__ import annotations

import logging
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .images import MAX_IMAGE_PIXELS, atomic_write_bytes, write_image
from .synth import staged_directory

__all__ = [
    "DenseWorkspaceError",
    "DEPTH_KINDS",
    "WORKSPACE_MARKER",
    "mat_bytes",
    "write_mat",
    "read_mat",
    "rotation_to_quat",
    "write_sparse_model",
    "write_dense_workspace",
    "write_colmap_model",
    "check_workspace_out",
    "pair_tracks",
    "depth_map_path",
    "read_dense_workspace",
]

log = logging.getLogger(__name__)

PINHOLE = 1  # COLMAP camera model id: fx, fy, cx, cy
#: The depth maps COLMAP's patch-match stereo writes, in the order a reader prefers them.
DEPTH_KINDS = ("geometric", "photometric")
#: The file that marks a workspace depfusion wrote (the only kind ``overwrite`` replaces).
WORKSPACE_MARKER = ".depfusion-workspace"
_MAT_HEADER_MAX = 64  # bytes: "W&H&C&" with three integers of at most 20 digits each


class DenseWorkspaceError(InputError):
    """A COLMAP dense workspace or ``.bin`` map that cannot be used; the message names file, field and value."""


def mat_bytes(array) -> bytes:
    """COLMAP ``mvs::Mat<float>`` encoding of an (H, W) or (H, W, C) array: header, then channel-planar float32."""
    a = np.asarray(array, dtype=np.float32)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[0] < 1 or a.shape[1] < 1 or a.shape[2] < 1:
        raise ValueError(f"array must be (H, W) or (H, W, C), got shape {np.shape(array)}")
    h, w, c = a.shape
    planar = np.ascontiguousarray(np.moveaxis(a, 2, 0)).astype("<f4")  # (C, H, W)
    return f"{w}&{h}&{c}&".encode("ascii") + planar.tobytes()


def write_mat(path, array) -> None:
    """Write a depth map (H, W) or normal map (H, W, 3) as a COLMAP ``.bin`` (atomically)."""
    atomic_write_bytes(Path(path), mat_bytes(array))


def _mat_header(path: Path, head: bytes) -> tuple[int, int, int, int]:
    """(width, height, channels, header length) of a ``.bin`` map's ``W&H&C&`` header."""
    parts = head.split(b"&", 3)
    if len(parts) != 4 or not all(p.isdigit() and len(p) <= 20 for p in parts[:3]):
        raise DenseWorkspaceError(f"{path}: header = {head[:24]!r}: not COLMAP's WIDTH&HEIGHT&CHANNELS& header")
    w, h, c = (int(p) for p in parts[:3])
    if w < 1 or h < 1 or c < 1 or w * h > MAX_IMAGE_PIXELS or c > 4:
        raise DenseWorkspaceError(f"{path}: header = {w}&{h}&{c}&: needs positive sides of at most "
                                  f"{MAX_IMAGE_PIXELS} pixels and 1 to 4 channels")
    return w, h, c, sum(len(p) for p in parts[:3]) + 3


def read_mat(path, *, channels: int | None = None) -> np.ndarray:
    """Read a COLMAP ``.bin`` map: (H, W) for one channel, else (H, W, C) float32.

    The header's sizes are checked against the file's length before anything
    is allocated for them (a header cannot make it allocate more than the
    file holds).

    Parameters
    ----------
    path : path
    channels : int, optional
        The channels the map must have (1 for a depth map, 3 for a normal map).

    Raises
    ------
    DenseWorkspaceError
        Naming the file, the header and why.
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            w, h, c, start = _mat_header(path, f.read(_MAT_HEADER_MAX))
            if channels is not None and c != channels:
                raise DenseWorkspaceError(f"{path}: header = {w}&{h}&{c}&: {c} channel(s), expected {channels}")
            held = os.fstat(f.fileno()).st_size - start
            if held != 4 * w * h * c:
                raise DenseWorkspaceError(f"{path}: header = {w}&{h}&{c}&: needs {4 * w * h * c} bytes of data, "
                                          f"the file holds {held}")
            f.seek(start)
            buf = bytearray(4 * w * h * c)
            if f.readinto(buf) != len(buf):
                raise DenseWorkspaceError(f"{path}: (data) = truncated: the file changed while it was read")
    except OSError as exc:
        raise DenseWorkspaceError(f"{path}: (file) = {path.name!r}: cannot read: {exc.strerror or exc}") from None
    a = np.moveaxis(np.frombuffer(buf, dtype="<f4").reshape(c, h, w), 0, 2).astype(np.float32)
    return a[:, :, 0] if c == 1 else a


def rotation_to_quat(R) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` (COLMAP's ``qvec``, w >= 0) of a rotation matrix (3, 3)."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"R must be (3, 3), got {R.shape}")
    # the eigenvector of the largest eigenvalue of the symmetric 4x4 matrix (Bar-Itzhack)
    Rxx, Ryx, Rzx, Rxy, Ryy, Rzy, Rxz, Ryz, Rzz = R.ravel()
    Km = np.array([
        [Rxx - Ryy - Rzz, 0, 0, 0],
        [Ryx + Rxy, Ryy - Rxx - Rzz, 0, 0],
        [Rzx + Rxz, Rzy + Ryz, Rzz - Rxx - Ryy, 0],
        [Ryz - Rzy, Rzx - Rxz, Rxy - Ryx, Rxx + Ryy + Rzz],
    ]) / 3.0
    vals, vecs = np.linalg.eigh(Km)
    q = vecs[[3, 0, 1, 2], np.argmax(vals)]
    return -q if q[0] < 0 else q


@dataclass(frozen=True)
class _SparseModel:
    """A sparse model with one PINHOLE camera per image, in COLMAP's records (ids from 1)."""

    intrinsics: list  # per image: (width, height, fx, fy, cx, cy)
    poses: list  # per image: (qvec (4,), tvec (3,))
    names: list  # per image
    observations: list  # per image: (xy (n, 2), point index (n,))
    points: np.ndarray  # (N, 3)
    tracks: np.ndarray  # (N, k) image indices
    point2d_index: np.ndarray  # (N, k) the 2D index of each track element in its image


def _sparse_model(cameras, points, tracks, names=None, half_pixel=False) -> _SparseModel:
    n = len(cameras)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    tracks = np.asarray(tracks, dtype=np.int64).reshape(len(points), -1)
    if tracks.size and (tracks.min() < 0 or tracks.max() >= n):
        raise ValueError(f"tracks must index cameras [0, {n}), got [{tracks.min()}, {tracks.max()}]")
    names = [f"{c.id}.png" for c in cameras] if names is None else list(names)
    shift = 0.5 if half_pixel else 0.0
    intrinsics, poses, observations = [], [], []
    point2d_index = np.full(tracks.shape, -1, np.int64)
    for i, cam in enumerate(cameras):
        K = np.asarray(cam.K, dtype=np.float64)
        intrinsics.append((int(cam.width), int(cam.height), K[0, 0], K[1, 1], K[0, 2] + shift, K[1, 2] + shift))
        R = np.asarray(cam.R, dtype=np.float64)
        C = np.asarray(cam.C, dtype=np.float64).reshape(3)
        poses.append((rotation_to_quat(R), -R @ C))
        rows, cols = np.nonzero(tracks == i)
        point2d_index[rows, cols] = np.arange(len(rows))
        xc = (points[rows] - C) @ R.T @ K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = np.nan_to_num(xc[:, :2] / xc[:, 2:3]) + shift
        observations.append((xy, rows))
    return _SparseModel(intrinsics, poses, names, observations, points, tracks, point2d_index)


def _model_bytes(m: _SparseModel):
    """cameras.bin, images.bin, points3D.bin of ``m``."""
    n = len(m.names)
    cam_b = [struct.pack("<Q", n)]
    img_b = [struct.pack("<Q", n)]
    for i in range(n):
        w, h, *params = m.intrinsics[i]
        cam_b.append(struct.pack("<iiQQ", i + 1, PINHOLE, w, h))
        cam_b.append(struct.pack("<4d", *params))
        q, t = m.poses[i]
        img_b.append(struct.pack("<i4d3di", i + 1, *q, *t, i + 1))
        img_b.append(m.names[i].encode("utf-8") + b"\0")
        xy, rows = m.observations[i]
        obs = np.zeros(len(rows), dtype=[("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
        obs["x"], obs["y"], obs["id"] = xy[:, 0], xy[:, 1], rows + 1
        img_b.append(struct.pack("<Q", len(rows)))
        img_b.append(obs.tobytes())
    k = m.tracks.shape[1]
    rec = np.zeros(len(m.points), dtype=[("id", "<u8"), ("xyz", "<f8", (3,)), ("rgb", "u1", (3,)), ("err", "<f8"),
                                         ("n", "<u8"), ("track", "<u4", (k, 2))])
    rec["id"] = np.arange(1, len(m.points) + 1)
    rec["xyz"] = m.points
    rec["rgb"] = 128
    rec["n"] = k
    rec["track"][:, :, 0] = m.tracks + 1
    rec["track"][:, :, 1] = m.point2d_index
    pts_b = [struct.pack("<Q", len(m.points)), rec.tobytes()]
    return b"".join(cam_b), b"".join(img_b), b"".join(pts_b)


def _model_text(m: _SparseModel):
    """cameras.txt, images.txt, points3D.txt of ``m`` (numbers as Python's repr: they read back exactly)."""
    r = repr
    cams = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
            f"# Number of cameras: {len(m.names)}"]
    imgs = ["# Image list with two lines of data per image:", "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
            "#   POINTS2D[] as (X, Y, POINT3D_ID)", f"# Number of images: {len(m.names)}"]
    for i, name in enumerate(m.names):
        w, h, *params = m.intrinsics[i]
        cams.append(f"{i + 1} PINHOLE {w} {h} " + " ".join(r(float(p)) for p in params))
        q, t = m.poses[i]
        imgs.append(f"{i + 1} " + " ".join(r(float(v)) for v in (*q, *t)) + f" {i + 1} {name}")
        xy, rows = m.observations[i]
        imgs.append(" ".join(f"{r(float(x))} {r(float(y))} {p + 1}" for (x, y), p in zip(xy, rows)))
    pts = ["# 3D point list with one line of data per point:",
           "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
           f"# Number of points: {len(m.points)}"]
    for j, X in enumerate(m.points):
        track = " ".join(f"{i + 1} {k}" for i, k in zip(m.tracks[j], m.point2d_index[j]))
        pts.append(f"{j + 1} " + " ".join(r(float(v)) for v in X) + f" 128 128 128 0.0 {track}")
    return tuple(("\n".join(lines) + "\n").encode("utf-8") for lines in (cams, imgs, pts))


def write_sparse_model(model_dir, cameras, points, tracks, *, text=False, names=None, half_pixel=False) -> None:
    """Write a COLMAP sparse model: one PINHOLE camera per image, and points with tracks.

    Parameters
    ----------
    model_dir : path
        Folder to write ``cameras``, ``images``, ``points3D`` (``.bin``, or
        ``.txt`` with ``text``) into (created).
    cameras : sequence of depfusion.storage.scene.Camera
        ``P = K R [I | -C]``; image ``i`` has id ``i + 1``.
    points : (N, 3) array_like
        World points.
    tracks : (N, k) array_like of int
        The camera indices (into ``cameras``) that see each point.
    text : bool
        Text encoding instead of binary.
    names : sequence of str, optional
        Image names (default ``<id>.png``).
    half_pixel : bool
        Add COLMAP's half pixel to ``cx, cy`` and the observations (a model for
        ``depfusion import colmap``); default False: ``K`` as it is, the
        convention of COLMAP's dense stages (module docstring).
    """
    model_dir = Path(model_dir)
    model_dir.mkdir(parents=True, exist_ok=True)
    model = _sparse_model(cameras, points, tracks, names, half_pixel)
    files = _model_text(model) if text else _model_bytes(model)
    suffix = ".txt" if text else ".bin"
    for stem, data in zip(("cameras", "images", "points3D"), files):
        atomic_write_bytes(model_dir / f"{stem}{suffix}", data)


def _is_workspace(root: Path) -> bool:
    """A folder :func:`write_dense_workspace` wrote (its marker file): the only kind it replaces."""
    return (Path(root) / WORKSPACE_MARKER).is_file()


def check_workspace_out(root, overwrite: bool = False, flag: str = "--out") -> None:
    """Refuse a ``root`` the writers here would refuse, before any work: a file, or a non-empty
    folder without ``overwrite`` or not written by them (:class:`storage.synth.OutputExistsError`)."""
    from .importing import check_out_folder
    from .synth import OutputExistsError

    check_out_folder(Path(root), overwrite, OutputExistsError, replaceable=_is_workspace, flag=flag)


def write_dense_workspace(root, cameras, images, depth_maps, normal_maps, points, tracks, *, overwrite=False,
                          text=False) -> Path:
    """Write a COLMAP dense workspace (layout in the module docstring), built beside ``root`` and renamed.

    Parameters
    ----------
    root : path
        Workspace folder to create (absent or empty; with ``overwrite`` also
        one this function wrote before, and no other folder).
    cameras : sequence of depfusion.storage.scene.Camera
        All cameras of the sparse model.
    images : dict camera id -> (H, W, 3) uint8
        One image per camera of ``cameras``.
    depth_maps, normal_maps : dict camera id -> (H, W) / (H, W, 3) float32
        z-depths (0 = none) and unit normals in the camera frame, for the
        cameras to fuse (listed in ``fusion.cfg``); ``normal_maps`` needs the
        same keys as ``depth_maps``.
    points, tracks : see :func:`write_sparse_model`.
    text : bool
        The sparse model in text encoding (default binary).

    Returns
    -------
    Path
        ``root``.
    """
    if set(normal_maps) != set(depth_maps):
        raise ValueError(f"normal_maps must have the keys of depth_maps, got {sorted(normal_maps)} and {sorted(depth_maps)}")
    ids = [c.id for c in cameras]
    missing = [c for c in list(depth_maps) + ids if c not in images]
    if missing or any(c not in ids for c in depth_maps):
        raise ValueError(f"images must hold every camera and depth_maps only known cameras; missing {missing}")
    with staged_directory(root, overwrite=overwrite, replaceable=_is_workspace) as tmp:
        for c in cameras:
            write_image(tmp / "images" / f"{c.id}.png", images[c.id])
        write_sparse_model(tmp / "sparse", cameras, points, tracks, text=text)
        fuse = [c for c in ids if c in depth_maps]
        for c in fuse:
            depth = np.asarray(depth_maps[c], dtype=np.float32)
            normal = np.asarray(normal_maps[c], dtype=np.float32)
            if normal.shape != depth.shape + (3,):
                raise ValueError(f"normal_maps[{c!r}] must have shape {depth.shape + (3,)}, got {normal.shape}")
            write_mat(depth_map_path(tmp, f"{c}.png", "geometric"), depth)
            write_mat(tmp / "stereo" / "normal_maps" / f"{c}.png.geometric.bin", normal)
        atomic_write_bytes(tmp / "stereo" / "fusion.cfg", "".join(f"{c}.png\n" for c in fuse).encode("utf-8"))
        atomic_write_bytes(tmp / WORKSPACE_MARKER, b"a COLMAP dense workspace written by depfusion\n")
    return Path(root)


def write_colmap_model(root, cameras, images, points, tracks, *, overwrite=False) -> Path:
    """Write ``root/images/<id>.png`` and a text sparse model ``root/sparse/`` in COLMAP's own pixel
    convention (``half_pixel``): the input of ``depfusion import colmap root/sparse --images root/images``.

    Built beside ``root`` and renamed; ``overwrite`` replaces only a folder written here (its marker file).
    """
    with staged_directory(root, overwrite=overwrite, replaceable=_is_workspace) as tmp:
        for c in cameras:
            write_image(tmp / "images" / f"{c.id}.png", images[c.id])
        write_sparse_model(tmp / "sparse", cameras, points, tracks, text=True, half_pixel=True)
        atomic_write_bytes(tmp / WORKSPACE_MARKER, b"a COLMAP sparse model and its images, written by depfusion\n")
    return Path(root)


def pair_tracks(pairs, *, per_pair: int = 4000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Points with two-view tracks for a sparse model: up to ``per_pair`` points of each pair, drawn at random.

    Parameters
    ----------
    pairs : sequence of (int, int, (M, 3) array_like)
        Camera indices of a pair and its triangulated points.

    Returns
    -------
    points : (N, 3) float64
    tracks : (N, 2) int64
    """
    rng = np.random.default_rng(seed)
    pts, tracks = [np.zeros((0, 3))], [np.zeros((0, 2), np.int64)]
    for a, b, X in pairs:
        X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
        X = X[np.all(np.isfinite(X), axis=1)]
        take = rng.permutation(len(X))[: int(per_pair)]
        pts.append(X[take])
        tracks.append(np.tile(np.array([a, b], np.int64), (len(take), 1)))
    return np.concatenate(pts), np.concatenate(tracks)


def depth_map_path(root, name: str, kind: str) -> Path:
    """``root/stereo/depth_maps/<name>.<kind>.bin``, where COLMAP puts image ``name``'s depth map."""
    return Path(root) / "stereo" / "depth_maps" / f"{name}.{kind}.bin"


def _pinhole_K(cam) -> np.ndarray:
    """``K`` of an undistorted (PINHOLE or SIMPLE_PINHOLE) camera, as COLMAP's dense stages use it."""
    p = cam.params
    if cam.model == "PINHOLE":
        fx, fy, cx, cy = p
    elif cam.model == "SIMPLE_PINHOLE":
        fx = fy = p[0]
        cx, cy = p[1], p[2]
    else:
        raise DenseWorkspaceError(f"{cam.where}: camera {cam.id}: model = {cam.model!r}: a dense workspace has "
                                  "undistorted PINHOLE cameras (as `colmap image_undistorter` writes them)")
    if not (fx > 0 and fy > 0):
        raise DenseWorkspaceError(f"{cam.where}: camera {cam.id}: params = {p.tolist()}: focal lengths must be positive")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _depth_file(root: Path, name: str, kinds, where: str) -> Path | None:
    from .importing import source_file

    for kind in kinds:
        path = source_file(root / "stereo" / "depth_maps", f"{name}.{kind}.bin", where, error=DenseWorkspaceError)
        if path.is_file():
            return path
    return None


def read_dense_workspace(root, depth_kind: str | None = None):
    """The views of a COLMAP dense workspace (``images/``, ``sparse/``, ``stereo/depth_maps/``).

    Parameters
    ----------
    root : path
        The workspace (what ``colmap image_undistorter`` writes and
        ``colmap patch_match_stereo`` fills).
    depth_kind : {"geometric", "photometric"}, optional
        The depth maps to read; default: each image's geometric map, else its
        photometric one.

    Returns
    -------
    depfusion.storage.depth_inputs.DepthInput
        One view per registered image, ordered by name; ``K`` unchanged (the
        dense stages' pixel convention, module docstring); bounds from the
        sparse points as ``depfusion import colmap`` gives them.

    Raises
    ------
    DenseWorkspaceError, depfusion.storage.colmap.ColmapError
        A missing folder, an unreadable model (naming file, line or record,
        and value), a camera that is not undistorted, an image missing or of
        another size, a depth map path leaving its folder, no depth map.
    """
    from .colmap import _bounds, _check_images, quat_to_rotation, read_model
    from .depth_inputs import DepthInput, DepthView

    root = Path(root)
    if depth_kind is not None and depth_kind not in DEPTH_KINDS:
        raise DenseWorkspaceError(f"{root}: --depth-kind = {depth_kind!r}: must be one of {', '.join(DEPTH_KINDS)}")
    for sub in ("sparse", "images"):
        if not (root / sub).is_dir():
            raise DenseWorkspaceError(f"{root / sub}: {sub}/ = missing: not a COLMAP dense workspace "
                                      "(`colmap image_undistorter` writes images/, sparse/ and stereo/)")
    model = read_model(root / "sparse")
    if not model.images:
        raise DenseWorkspaceError(f"{root / 'sparse'}: images = none: the model has no registered image")
    _check_images(model, root / "images")
    kinds = (depth_kind,) if depth_kind else DEPTH_KINDS
    views = []
    for im in sorted(model.images.values(), key=lambda im: (im.name, im.id)):
        cam = model.cameras[im.camera_id]
        R = quat_to_rotation(im.qvec)
        depth = _depth_file(root, im.name, kinds, f"{im.where}: image {im.id}: NAME")
        views.append(DepthView(im.name, root / "images" / im.name, cam.width, cam.height, _pinhole_K(cam), R,
                               -R.T @ im.tvec, depth, im.where))
    found = [v for v in views if v.depth is not None]
    if not found:
        raise DenseWorkspaceError(f"{root / 'stereo' / 'depth_maps'}: {'/'.join(kinds)} depth maps = none: no "
                                  f"<image name>.{kinds[0]}.bin for the {len(views)} images of the model")
    kind_of = sorted({v.depth.name.rsplit(".", 2)[-2] for v in found})
    source = (f"COLMAP dense workspace {root} ({model.encoding} model): {len(views)} images, {len(found)} "
              f"{'/'.join(kind_of)} depth maps, {model.points.shape[0]} 3D points")
    return DepthInput(root, tuple(views), _bounds(model.points), source)
