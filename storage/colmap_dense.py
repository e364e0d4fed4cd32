"""Write depth maps as a COLMAP dense workspace (for ``benchmarks/peers.py``).

COLMAP's stereo fusion (``colmap stereo_fusion``, ``pycolmap.stereo_fusion``)
reads a workspace folder::

    WORKSPACE/images/<name>                          the images (colours of the fused points)
    WORKSPACE/sparse/{cameras,images,points3D}.bin   the sparse model (binary encoding)
    WORKSPACE/stereo/depth_maps/<name>.geometric.bin
    WORKSPACE/stereo/normal_maps/<name>.geometric.bin
    WORKSPACE/stereo/fusion.cfg                      one image name per line: the images to fuse

Two things that are easy to get wrong (both checked by the benchmark with
pycolmap's own readers):

* ``.bin`` maps (COLMAP's ``mvs::Mat``) are an ASCII header ``W&H&C&``
  followed by float32 little-endian values **channel-planar**: the whole
  first channel in row-major order, then the second, ... (normal maps have 3
  channels). Writing an (H, W, 3) array as it lies in memory (interleaved)
  gives scrambled normals.
* The fusion walks from a pixel to the other images only through the image
  pairs that share points of the sparse model (``GetMaxOverlappingImages``),
  so the sparse model must carry points with tracks; without them every
  image is fused on its own.

Pixel coordinates: COLMAP's sparse models put the centre of the top-left
pixel at (0.5, 0.5), but its dense stages (patch match, fusion) back-project
depth pixel ``(col, row)`` as the image point ``(col, row)`` with the model's
``K``. Our convention puts that pixel centre at (0, 0), so ``K`` (and the 2D
observations, projected with it) are written **unchanged**: the fusion's
points are then exactly our back-projections (thesis eq. (2.5)). A reader of
the sparse model in COLMAP's convention (``storage.colmap``) sees ``cx, cy``
half a pixel smaller.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from .images import atomic_write_bytes, write_image
from .synth import staged_directory

__all__ = [
    "mat_bytes",
    "write_mat",
    "read_mat",
    "rotation_to_quat",
    "write_sparse_model",
    "write_dense_workspace",
]

PINHOLE = 1  # COLMAP camera model id: fx, fy, cx, cy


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


def read_mat(path) -> np.ndarray:
    """Read a COLMAP ``.bin`` map: (H, W) for one channel, else (H, W, C) float32."""
    data = Path(path).read_bytes()
    parts = data.split(b"&", 3)
    if len(parts) != 4:
        raise ValueError(f"{path}: not a COLMAP W&H&C& map")
    w, h, c = (int(p) for p in parts[:3])
    values = np.frombuffer(parts[3], dtype="<f4")
    if values.size != w * h * c:
        raise ValueError(f"{path}: header says {w}x{h}x{c} values, file has {values.size}")
    a = np.moveaxis(values.reshape(c, h, w), 0, 2).astype(np.float32)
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


def _model_bytes(cameras, points, tracks):
    """cameras.bin, images.bin, points3D.bin of a model with one PINHOLE camera per image."""
    n = len(cameras)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    tracks = np.asarray(tracks, dtype=np.int64).reshape(len(points), -1)
    if tracks.size and (tracks.min() < 0 or tracks.max() >= n):
        raise ValueError(f"tracks must index cameras [0, {n}), got [{tracks.min()}, {tracks.max()}]")
    cam_b = [struct.pack("<Q", n)]
    img_b = [struct.pack("<Q", n)]
    # per image: its observations (point id, 2D index); the track element of point k in image i
    point2d_index = np.full(tracks.shape, -1, np.int64)
    for i, cam in enumerate(cameras):
        K = np.asarray(cam.K, dtype=np.float64)
        cam_b.append(struct.pack("<iiQQ", i + 1, PINHOLE, int(cam.width), int(cam.height)))
        cam_b.append(struct.pack("<4d", K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
        R = np.asarray(cam.R, dtype=np.float64)
        t = -R @ np.asarray(cam.C, dtype=np.float64).reshape(3)
        img_b.append(struct.pack("<i4d3di", i + 1, *rotation_to_quat(R), *t, i + 1))
        img_b.append(f"{cam.id}.png".encode("utf-8") + b"\0")
        rows, cols = np.nonzero(tracks == i)
        point2d_index[rows, cols] = np.arange(len(rows))
        X = points[rows]
        xc = (X - np.asarray(cam.C, dtype=np.float64)) @ R.T @ K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = xc[:, :2] / xc[:, 2:3]
        obs = np.zeros(len(rows), dtype=[("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
        obs["x"], obs["y"], obs["id"] = np.nan_to_num(xy[:, 0]), np.nan_to_num(xy[:, 1]), rows + 1
        img_b.append(struct.pack("<Q", len(rows)))
        img_b.append(obs.tobytes())
    pts_b = [struct.pack("<Q", len(points))]
    k = tracks.shape[1]
    rec = np.zeros(len(points), dtype=[("id", "<u8"), ("xyz", "<f8", (3,)), ("rgb", "u1", (3,)), ("err", "<f8"),
                                       ("n", "<u8"), ("track", "<u4", (k, 2))])
    rec["id"] = np.arange(1, len(points) + 1)
    rec["xyz"] = points
    rec["rgb"] = 128
    rec["n"] = k
    rec["track"][:, :, 0] = tracks + 1
    rec["track"][:, :, 1] = point2d_index
    pts_b.append(rec.tobytes())
    return b"".join(cam_b), b"".join(img_b), b"".join(pts_b)


def write_sparse_model(model_dir, cameras, points, tracks) -> None:
    """Write a binary COLMAP sparse model: one PINHOLE camera per image, and points with tracks.

    Parameters
    ----------
    model_dir : path
        Folder to write ``cameras.bin``, ``images.bin``, ``points3D.bin`` into (created).
    cameras : sequence of storage.scene.Camera
        ``P = K R [I | -C]``; image ``i`` (id ``i + 1``) is named ``<id>.png``.
    points : (N, 3) array_like
        World points.
    tracks : (N, k) array_like of int
        The camera indices (into ``cameras``) that see each point.
    """
    model_dir = Path(model_dir)
    model_dir.mkdir(parents=True, exist_ok=True)
    cams, imgs, pts = _model_bytes(cameras, points, tracks)
    atomic_write_bytes(model_dir / "cameras.bin", cams)
    atomic_write_bytes(model_dir / "images.bin", imgs)
    atomic_write_bytes(model_dir / "points3D.bin", pts)


def _is_workspace(root: Path) -> bool:
    """A folder :func:`write_dense_workspace` wrote (its ``stereo/fusion.cfg``): the only kind it replaces."""
    return (Path(root) / "stereo" / "fusion.cfg").is_file()


def write_dense_workspace(root, cameras, images, depth_maps, normal_maps, points, tracks, *, overwrite=False) -> Path:
    """Write a COLMAP dense workspace (layout in the module docstring), built beside ``root`` and renamed.

    Parameters
    ----------
    root : path
        Workspace folder to create.
    cameras : sequence of storage.scene.Camera
        All cameras of the sparse model.
    images : dict camera id -> (H, W, 3) uint8
        One image per camera of ``cameras``.
    depth_maps, normal_maps : dict camera id -> (H, W) / (H, W, 3) float32
        z-depths (0 = none) and unit normals in the camera frame, for the
        cameras to fuse (listed in ``fusion.cfg``); ``normal_maps`` needs the
        same keys as ``depth_maps``.
    points, tracks : see :func:`write_sparse_model`.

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
        write_sparse_model(tmp / "sparse", cameras, points, tracks)
        fuse = [c for c in ids if c in depth_maps]
        for c in fuse:
            depth = np.asarray(depth_maps[c], dtype=np.float32)
            normal = np.asarray(normal_maps[c], dtype=np.float32)
            if normal.shape != depth.shape + (3,):
                raise ValueError(f"normal_maps[{c!r}] must have shape {depth.shape + (3,)}, got {normal.shape}")
            write_mat(tmp / "stereo" / "depth_maps" / f"{c}.png.geometric.bin", depth)
            write_mat(tmp / "stereo" / "normal_maps" / f"{c}.png.geometric.bin", normal)
        atomic_write_bytes(tmp / "stereo" / "fusion.cfg", "".join(f"{c}.png\n" for c in fuse).encode("utf-8"))
    return Path(root)
