"""Reading a reconstruction to evaluate (``depfusion evaluate RESULT``): a PLY, a GLB or a store.

* :func:`read_result_mesh` -- a mesh or point cloud file: PLY, ASCII or
  binary, either byte order (``storage.mesh.read_ply``, by ``plyfile``), or
  binary glTF 2.0 (``.glb``, :func:`read_glb`).
* :func:`read_scene_truth` -- a scene folder's cameras (true centres) and
  whatever ``gt/`` holds (depth maps, true centres, mean depth, mesh).
* :func:`result_kind` -- ``"store"`` for a depfusion zarr store (a folder
  with ``zarr.json``), ``"mesh"`` for a ``.ply``/``.glb`` file; anything else
  is an :class:`ResultFileError` naming the path.

The store itself is opened with :func:`storage.store.open_store`; turning
its depth maps into a mesh is done by the service (``service.evaluate``).
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .mesh import MeshFileError, read_ply

__all__ = [
    "ResultFileError",
    "MESH_SUFFIXES",
    "result_kind",
    "read_result_mesh",
    "read_glb",
    "SceneTruth",
    "read_scene_truth",
]

MESH_SUFFIXES = (".ply", ".glb")

_GLB_MAGIC = 0x46546C67  # b"glTF"
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942
_COMPONENTS = {5120: "i1", 5121: "u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


class ResultFileError(InputError):
    """A RESULT that cannot be evaluated; the message names the file, the field and the value."""


def result_kind(path) -> str:
    """``"store"`` or ``"mesh"`` for ``path``; :class:`ResultFileError` otherwise."""
    path = Path(path)
    if path.is_dir():
        if (path / "zarr.json").is_file():
            return "store"
        raise ResultFileError(f"{path}: RESULT = {str(path)!r}: a folder without zarr.json is not a depfusion store")
    if not path.exists():
        raise ResultFileError(f"{path}: RESULT = {str(path)!r}: does not exist")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise ResultFileError(
            f"{path}: RESULT suffix = {path.suffix!r}: expected a .ply or .glb mesh, or a depfusion store folder"
        )
    return "mesh"


def read_result_mesh(path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(V, 3) float64`` and triangles ``(F, 3) int64`` of a ``.ply`` or ``.glb`` file
    (no triangles: a point cloud).

    Raises
    ------
    ResultFileError
        Missing, unreadable or malformed file (message names file and field).
    """
    path = Path(path)
    if not path.is_file():
        raise ResultFileError(f"{path}: (file) = {str(path)!r}: is missing")
    suffix = path.suffix.lower()
    if suffix == ".glb":
        return read_glb(path)
    if suffix != ".ply":
        raise ResultFileError(f"{path}: suffix = {suffix!r}: expected .ply or .glb")
    try:
        vertices, faces, _ = read_ply(path)
    except MeshFileError as exc:
        raise ResultFileError(str(exc)) from None
    except (ValueError, KeyError, IndexError, TypeError) as exc:  # truncated data, unknown property type
        raise ResultFileError(f"{path}: (PLY body) = unreadable: {exc}") from None
    _check_mesh(path, vertices, faces)
    return vertices, faces


def _check_mesh(path, vertices, faces):
    if not np.all(np.isfinite(vertices)):
        raise ResultFileError(f"{path}: vertex = non-finite coordinates: every x, y, z must be finite")
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ResultFileError(
            f"{path}: face vertex_indices = [{faces.min()}, {faces.max()}]: must index [0, {len(vertices)})"
        )


def _quat_matrix(q):
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _node_matrix(node) -> np.ndarray:
    if "matrix" in node:
        return np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T  # column-major
    M = np.eye(4)
    S = np.diag(np.asarray(node.get("scale", [1, 1, 1]), dtype=np.float64))
    M[:3, :3] = _quat_matrix(np.asarray(node.get("rotation", [0, 0, 0, 1]), dtype=np.float64)) @ S
    M[:3, 3] = np.asarray(node.get("translation", [0, 0, 0]), dtype=np.float64)
    return M


def read_glb(path) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of a binary glTF 2.0 file, in world coordinates (node transforms applied).

    Supported: one embedded ``BIN`` buffer, primitives of mode 4 (triangles)
    with ``POSITION`` (float) and optional unsigned ``indices``, node
    ``matrix`` or ``translation``/``rotation``/``scale``, the default scene (or
    every mesh once when there is no scene). Coordinates are taken as they are
    (no axis conversion).

    Returns
    -------
    vertices : (V, 3) float64
    faces : (F, 3) int64
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ResultFileError(f"{path}: (file) = {str(path)!r}: cannot be read: {exc.strerror}") from None
    if len(data) < 20:
        raise ResultFileError(f"{path}: (GLB header) = {len(data)} bytes: too short for a binary glTF file")
    magic, version, length = struct.unpack_from("<III", data, 0)
    if magic != _GLB_MAGIC:
        raise ResultFileError(f"{path}: (GLB magic) = {data[:4]!r}: not a binary glTF file")
    if version != 2:
        raise ResultFileError(f"{path}: (GLB version) = {version}: only glTF 2 is supported")
    doc, binary, offset = None, None, 12
    while offset + 8 <= min(length, len(data)):
        size, kind = struct.unpack_from("<II", data, offset)
        chunk = data[offset + 8 : offset + 8 + size]
        if len(chunk) != size:
            raise ResultFileError(f"{path}: (GLB chunk at byte {offset}) = {size} bytes: file is truncated")
        if kind == _CHUNK_JSON and doc is None:
            try:
                doc = json.loads(chunk.decode("utf-8"))
            except (UnicodeDecodeError, ValueError) as exc:
                raise ResultFileError(f"{path}: (GLB JSON chunk) = unreadable: {exc}") from None
        elif kind == _CHUNK_BIN and binary is None:
            binary = chunk
        offset += 8 + size
    if not isinstance(doc, dict):
        raise ResultFileError(f"{path}: (GLB JSON chunk) = missing: not a binary glTF file")
    try:
        return _glb_mesh(path, doc, binary)
    except ResultFileError:
        raise
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        raise ResultFileError(f"{path}: (glTF document) = malformed: {exc!r}") from None


def _accessor(path, doc, binary, index, what):
    acc = doc["accessors"][index]
    if "sparse" in acc:
        raise ResultFileError(f"{path}: accessors[{index}].sparse = present: sparse accessors are not supported")
    dtype = np.dtype(_COMPONENTS[acc["componentType"]])
    width = _WIDTH[acc["type"]]
    count = int(acc["count"])
    if "bufferView" not in acc:
        return np.zeros((count, width), dtype=dtype)
    view = doc["bufferViews"][acc["bufferView"]]
    buffer = doc["buffers"][view.get("buffer", 0)]
    if "uri" in buffer or binary is None:
        raise ResultFileError(f"{path}: buffers[{view.get('buffer', 0)}] = external or missing: only the embedded BIN chunk is supported")
    start = int(view.get("byteOffset", 0)) + int(acc.get("byteOffset", 0))
    stride = int(view.get("byteStride", 0)) or dtype.itemsize * width
    end = start + (count - 1) * stride + dtype.itemsize * width if count else start
    if end > len(binary):
        raise ResultFileError(f"{path}: accessors[{index}] ({what}) = {end} bytes: beyond the BIN chunk ({len(binary)} bytes)")
    row = dtype.itemsize * width
    offsets = start + np.arange(count)[:, None] * stride + np.arange(row)[None, :]
    raw = np.ascontiguousarray(np.frombuffer(binary, dtype=np.uint8)[offsets])  # (count, row) bytes
    return raw.view(dtype).reshape(count, width).copy()


def _glb_mesh(path, doc, binary):
    meshes = doc.get("meshes", [])
    nodes = doc.get("nodes", [])
    instances = []  # (mesh index, 4x4 world matrix)

    def walk(i, parent, depth=0):
        if depth > 64:
            raise ResultFileError(f"{path}: nodes[{i}].children = cyclic or deeper than 64")
        node = nodes[i]
        M = parent @ _node_matrix(node)
        if "mesh" in node:
            instances.append((node["mesh"], M))
        for child in node.get("children", []):
            walk(child, M, depth + 1)

    scenes = doc.get("scenes")
    if scenes:
        scene = scenes[doc.get("scene", 0)]
        for root in scene.get("nodes", []):
            walk(root, np.eye(4))
    else:
        instances = [(m, np.eye(4)) for m in range(len(meshes))]
    verts, tris, base = [], [], 0
    for m, M in instances:
        for k, prim in enumerate(meshes[m]["primitives"]):
            where = f"meshes[{m}].primitives[{k}]"
            mode = prim.get("mode", 4)
            if mode != 4:
                raise ResultFileError(f"{path}: {where}.mode = {mode}: only triangles (4) are supported")
            if "POSITION" not in prim.get("attributes", {}):
                raise ResultFileError(f"{path}: {where}.attributes.POSITION = missing")
            pos = _accessor(path, doc, binary, prim["attributes"]["POSITION"], "POSITION").astype(np.float64)
            if pos.shape[1] != 3:
                raise ResultFileError(f"{path}: {where}.attributes.POSITION = {pos.shape[1]} components: must be VEC3")
            if "indices" in prim:
                idx = _accessor(path, doc, binary, prim["indices"], "indices")
                if idx.dtype.kind != "u":
                    raise ResultFileError(f"{path}: {where}.indices = {idx.dtype}: must be unsigned integers")
                idx = idx.astype(np.int64).ravel()
            else:
                idx = np.arange(len(pos), dtype=np.int64)
            if len(idx) % 3:
                raise ResultFileError(f"{path}: {where}.indices = {len(idx)} values: not a multiple of 3")
            if idx.size and idx.max() >= len(pos):
                raise ResultFileError(f"{path}: {where}.indices = max {idx.max()}: must index [0, {len(pos)})")
            verts.append(pos @ M[:3, :3].T + M[:3, 3])
            tris.append(idx.reshape(-1, 3) + base)
            base += len(pos)
    vertices = np.concatenate(verts) if verts else np.zeros((0, 3))
    faces = np.concatenate(tris) if tris else np.zeros((0, 3), np.int64)
    _check_mesh(path, vertices, faces)
    return vertices, faces


@dataclass(frozen=True)
class SceneTruth:
    """What a scene folder knows about the truth (``docs/synthetic.md``), each part optional.

    Attributes
    ----------
    root : Path
    cameras : tuple of depfusion.storage.scene.Camera
        The scene's cameras, with the true centres of ``gt/cameras_true.json`` when present.
    depths : {camera id: (H, W) float32}
        ``gt/depth/<id>.npy`` of the cameras that have one.
    centres_true : {camera id: (3,)} or None
    mean_depth : float or None
        ``gt/info.json`` ``mean_depth``.
    mesh : Path or None
        ``gt/mesh.ply`` if it exists.
    """

    root: Path
    cameras: tuple
    depths: dict
    centres_true: dict | None
    mean_depth: float | None
    mesh: Path | None


def read_scene_truth(root) -> SceneTruth:
    """Read the cameras and whatever ground truth ``root/gt/`` holds (missing parts are None/empty)."""
    from dataclasses import replace

    from .scene import load_scene
    from .synth import GroundTruthError, read_cameras_true, read_gt_depth, read_gt_info

    root = Path(root)
    scene = load_scene(root, check_files=False)
    gt = root / "gt"
    centres = read_cameras_true(root) if (gt / "cameras_true.json").is_file() else None
    cameras = tuple(replace(c, C=centres[c.id]) if centres and c.id in centres else c for c in scene.cameras)
    depths = {}
    for c in cameras:
        if (gt / "depth" / f"{c.id}.npy").is_file():
            d = read_gt_depth(root, c.id)
            if d.shape != (c.height, c.width):
                raise GroundTruthError(
                    f"{gt / 'depth' / (c.id + '.npy')}: shape = {d.shape}: camera {c.id!r} is {c.width}x{c.height}"
                )
            depths[c.id] = d
    mean_depth = None
    if (gt / "info.json").is_file():
        value = read_gt_info(root).get("mean_depth")
        if isinstance(value, (int, float)) and np.isfinite(value) and value > 0:
            mean_depth = float(value)
    mesh = gt / "mesh.ply" if (gt / "mesh.ply").is_file() else None
    return SceneTruth(root, cameras, depths, centres, mean_depth, mesh)
