"""Mesh files, thesis 3.8.5: binary PLY, VRML 2.0, glTF 2.0 binary (GLB) and OBJ writers, and a PLY reader
(``plyfile``: ASCII and binary, meshes and point clouds).

The input of every writer is a sequence of :class:`MeshPart`, one per main
camera (the output of ``workers.mesh.camera_mesh`` plus the camera's id and
number). Every file is written atomically (temporary file and rename).

* :func:`write_ply` -- one binary little-endian PLY with all cameras' meshes
  concatenated; every vertex carries ``red, green, blue`` and ``camera`` (the
  number of its source camera); the comments list the cameras.
* :func:`write_vrml` -- VRML 2.0 (VRML97) with one ``Shape`` holding an
  ``IndexedFaceSet`` per camera (thesis 3.8.5: Coordinate, coordIndex, Color),
  named by ``DEF`` and a comment. Colours are per vertex and there is no
  ``Material``, so viewers show the image colours unlit; ``solid FALSE`` keeps
  the surface visible from behind too.
* :func:`write_glb` -- glTF 2.0 binary, one ``mesh`` and one ``node`` per
  camera, both named by the camera id, under one root node ``depfusion``;
  ``POSITION`` float32, ``COLOR_0`` normalized uint8 RGBA, uint32 indices;
  an unlit (``KHR_materials_unlit``), double-sided material so the image
  colours show as they are. glTF is y-up and right-handed; the vertices are
  the world frame of the calibration as is, and an optional ``rotation`` on
  the root node (e.g. ``workers.geometry.up_rotation`` of the cameras) turns it upright
  in viewers without touching the vertex data.
* :func:`write_obj` -- Wavefront OBJ, one ``o <camera id>`` object per
  camera, vertex colours as the common ``v x y z r g b`` extension (r, g, b
  in [0, 1]; read by MeshLab, Blender 4.x, trimesh), 1-based face indices
  into the file's global vertex list.
"""

from __future__ import annotations

import json
import os
import re
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .images import atomic_write_bytes

__all__ = ["MeshPart", "MeshFileError", "write_ply", "write_vrml", "write_glb", "write_obj", "read_ply"]

_CHUNK = 65536  # rows formatted per string operation in the VRML writer


class MeshFileError(InputError):
    """A PLY file that cannot be read; the message names the file."""


@dataclass(frozen=True)
class MeshPart:
    """The mesh of one camera, the interface between the mesh kernels and the writers.

    Attributes
    ----------
    camera_id : str
        Camera id of the scene.
    camera_number : int
        Its number (position in the main camera list), 0..65535.
    vertices : (M, 3) ndarray, float
        World points.
    faces : (F, 3) ndarray, int
        Vertex indices into ``vertices``, counter-clockwise seen from outside.
    colours : (M, 3) ndarray, uint8
        RGB per vertex.
    """

    camera_id: str
    camera_number: int
    vertices: np.ndarray
    faces: np.ndarray
    colours: np.ndarray

    def __post_init__(self):
        where = f"MeshPart {self.camera_id!r}"
        v, f, c = _mesh_arrays(self.vertices, self.faces, self.colours, where)
        if not (isinstance(self.camera_number, (int, np.integer)) and 0 <= self.camera_number <= 0xFFFF):
            raise ValueError(f"{where}: camera_number must be an integer in [0, 65535], got {self.camera_number!r}")
        if not isinstance(self.camera_id, str) or not self.camera_id:
            raise ValueError(f"MeshPart: camera_id must be a non-empty string, got {self.camera_id!r}")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f.astype(np.int64, copy=False))
        object.__setattr__(self, "colours", c)
        object.__setattr__(self, "camera_number", int(self.camera_number))


def _mesh_arrays(vertices, faces, colours, where: str):
    """The arrays of a :class:`MeshPart` in the writers' formats, checked: ``vertices`` (M, 3) finite
    float64, ``faces`` (F, 3) integers indexing them (empty: (0, 3) int64), ``colours`` (M, 3) uint8.
    ``ValueError`` naming the argument (prefixed by ``where``) otherwise."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"{where}: vertices must have shape (M, 3), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{where}: vertices must be finite")
    if f.size == 0:
        f = np.empty((0, 3), dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"{where}: faces must be (F, 3) integers, got {f.shape} {f.dtype}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"{where}: faces must index [0, {len(v)}), got [{f.min()}, {f.max()}]")
    c = np.asarray(colours)
    if c.shape != v.shape or c.dtype != np.uint8:
        raise ValueError(f"{where}: colours must be ({len(v)}, 3) uint8, got {c.shape} {c.dtype}")
    return v, f.astype(np.int64, copy=False), c


def _parts(meshes) -> list[MeshPart]:
    parts = list(meshes)
    for k, part in enumerate(parts):
        if not isinstance(part, MeshPart):
            raise ValueError(f"meshes[{k}] must be a MeshPart, got {type(part).__name__}")
    return parts


def _comment(text: str) -> str:
    """One line of free text, safe inside a PLY or VRML comment."""
    return re.sub(r"[\x00-\x1f\x7f]", "_", text)


def write_ply(path, meshes, *, double=False, normals=None) -> None:
    """Write all meshes into one binary little-endian PLY file.

    Elements: ``vertex`` with ``x, y, z`` (float32, or float64 with
    ``double=True``), with ``normals`` also ``nx, ny, nz`` (float32),
    ``red, green, blue`` (uchar) and ``camera`` (ushort, the source camera
    number); ``face`` with ``vertex_indices`` (list uchar int). Face indices
    are offset so they index the concatenated vertex list. One ``comment
    camera <number> <id> vertices <first> <count>`` line per part. Parts
    without faces make a point cloud (``element face 0``).

    Parameters
    ----------
    path : str or Path
    meshes : sequence of MeshPart
    double : bool
        Store coordinates as float64 (default float32).
    normals : sequence of (M, 3) array_like, optional
        Unit normals per vertex, one array per part.
    """
    parts = _parts(meshes)
    coord = "<f8" if double else "<f4"
    with_normals = [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")] if normals is not None else []
    if normals is not None:
        normals = [np.asarray(n, dtype=np.float32).reshape(-1, 3) for n in normals]
        if len(normals) != len(parts) or any(len(n) != len(p.vertices) for n, p in zip(normals, parts)):
            raise ValueError("normals must hold one (M, 3) array per part, M its vertices")
    vdtype = np.dtype(
        [("x", coord), ("y", coord), ("z", coord)] + with_normals
        + [("red", "u1"), ("green", "u1"), ("blue", "u1"), ("camera", "<u2")]
    )
    fdtype = np.dtype([("n", "u1"), ("v", "<i4", (3,))])  # packed: 13 bytes per face
    nv = sum(len(p.vertices) for p in parts)
    nf = sum(len(p.faces) for p in parts)
    if nv > np.iinfo(np.int32).max:
        raise ValueError(f"meshes: {nv} vertices do not fit PLY int indices")
    vert = np.empty(nv, dtype=vdtype)
    face = np.empty(nf, dtype=fdtype)
    face["n"] = 3
    header = ["ply", "format binary_little_endian 1.0", "comment depfusion mesh (Tylecek 2008, 3.8)"]
    v0 = f0 = 0
    for i, p in enumerate(parts):
        m, k = len(p.vertices), len(p.faces)
        sl = slice(v0, v0 + m)
        vert["x"][sl], vert["y"][sl], vert["z"][sl] = p.vertices.T
        if normals is not None:
            vert["nx"][sl], vert["ny"][sl], vert["nz"][sl] = normals[i].T
        vert["red"][sl], vert["green"][sl], vert["blue"][sl] = p.colours.T
        vert["camera"][sl] = p.camera_number
        face["v"][f0 : f0 + k] = p.faces + v0
        header.append(f"comment camera {p.camera_number} {_comment(p.camera_id)} vertices {v0} {m}")
        v0, f0 = v0 + m, f0 + k
    ptype = "double" if double else "float"
    header += [
        f"element vertex {nv}",
        f"property {ptype} x",
        f"property {ptype} y",
        f"property {ptype} z",
        *[f"property float {n}" for n, _ in with_normals],
        "property uchar red",
        "property uchar green",
        "property uchar blue",
        "property ushort camera",
        f"element face {nf}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    data = ("\n".join(header) + "\n").encode("ascii", errors="replace") + vert.tobytes() + face.tobytes()
    atomic_write_bytes(Path(path), data)


def _vrml_id(part: MeshPart) -> str:
    """A valid, unique VRML node name for a part: ``camera<number>_<id with other chars as _>``."""
    return f"camera{part.camera_number}_" + re.sub(r"[^A-Za-z0-9_]", "_", part.camera_id)


def _format_rows(values: np.ndarray, row_format: str) -> str:
    """Rows of ``values`` formatted by ``row_format``, in chunks (one C-level % per chunk)."""
    out = []
    for start in range(0, len(values), _CHUNK):
        chunk = values[start : start + _CHUNK]
        out.append((row_format * len(chunk)) % tuple(chunk.ravel().tolist()))
    return "".join(out)


def write_vrml(path, meshes) -> None:
    """Write the meshes as VRML 2.0, one ``Shape`` with an ``IndexedFaceSet`` per camera (3.8.5).

    Each shape is ``DEF camera<number>_<id> Shape { geometry IndexedFaceSet {
    coord Coordinate { point [...] } coordIndex [a, b, c, -1, ...]
    color Color { color [...] } colorPerVertex TRUE } }`` preceded by a
    comment with the camera id, number and sizes. Coordinates are written with
    9 significant digits, colours as ``value / 255`` with 4.

    Parameters
    ----------
    path : str or Path
    meshes : sequence of MeshPart
    """
    parts = _parts(meshes)
    text = ["#VRML V2.0 utf8\n", f"# depfusion mesh (Tylecek 2008, 3.8.5): {len(parts)} camera(s)\n"]
    for p in parts:
        text.append(
            f"\n# camera {p.camera_number} {_comment(p.camera_id)}: "
            f"{len(p.vertices)} vertices, {len(p.faces)} faces\n"
        )
        text.append(f"DEF {_vrml_id(p)} Shape {{\n  geometry IndexedFaceSet {{\n")
        text.append("    solid FALSE\n    ccw TRUE\n    colorPerVertex TRUE\n")
        text.append("    coord Coordinate {\n      point [\n")
        text.append(_format_rows(p.vertices, "        %.9g %.9g %.9g,\n"))
        text.append("      ]\n    }\n    color Color {\n      color [\n")
        text.append(_format_rows(np.round(p.colours / 255.0, 4), "        %.4g %.4g %.4g,\n"))
        text.append("      ]\n    }\n    coordIndex [\n")
        text.append(_format_rows(p.faces, "      %d, %d, %d, -1,\n"))
        text.append("    ]\n  }\n}\n")
    atomic_write_bytes(Path(path), "".join(text).encode("utf-8"))


def _pad4(data: bytes, fill: bytes = b"\x00") -> bytes:
    return data + fill * (-len(data) % 4)


_GLB_MAGIC, _GLB_JSON, _GLB_BIN = 0x46546C67, 0x4E4F534A, 0x004E4942
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_FLOAT, _UNSIGNED_BYTE, _UNSIGNED_INT = 5126, 5121, 5125


def write_glb(path, meshes, *, rotation=None) -> None:
    """Write the meshes as one glTF 2.0 binary file (``.glb``), one node and mesh per camera.

    Layout: scene 0 holds a root node ``depfusion`` whose children are one
    node per part, named by its camera id (``extras``: ``camera_number``,
    ``vertices``, ``faces``). A part with triangles has a mesh of the same
    name with one triangle primitive: ``POSITION`` (float32 VEC3, accessor
    ``min``/``max`` exact over the float32 values), ``COLOR_0`` (uint8 VEC4
    normalized, alpha 255; 4 bytes per vertex keeps the 4-byte attribute
    alignment the specification requires), indices uint32, and material 0:
    white, metallic 0, roughness 1, double-sided, ``KHR_materials_unlit`` (the
    colours are the images' and need no lighting, as in the VRML file). A
    part without triangles is a node without mesh (glTF accessors cannot be
    empty). Every buffer view starts at a multiple of 4 bytes; the JSON chunk
    is padded with spaces, the binary chunk with zeros.

    Frame: the vertices are the calibration's world coordinates (glTF calls
    +y up, right-handed, metres; our world has whatever orientation and unit
    the calibration gives). ``rotation`` (3x3 proper rotation, e.g.
    ``workers.geometry.up_rotation`` of the cameras) is stored as the root node's matrix,
    so viewers show the scene rotated while the vertex data stays in the
    world frame.

    Parameters
    ----------
    path : str or Path
    meshes : sequence of MeshPart
    rotation : (3, 3) array_like, optional
        Root node rotation; None: identity (no ``matrix`` written).
    """
    parts = _parts(meshes)
    matrix = _glb_root_matrix(rotation)
    buffer = _GlbBuffer()
    meshes_json, nodes = [], []
    for p in parts:
        node = {"name": p.camera_id, "extras": {"camera_number": p.camera_number,
                                                 "vertices": len(p.vertices), "faces": len(p.faces)}}
        if len(p.faces):
            node["mesh"] = len(meshes_json)
            meshes_json.append(_glb_mesh(p, buffer))
        nodes.append(node)
    gltf = _gltf(nodes, matrix, meshes_json, buffer)
    js = _pad4(json.dumps(gltf, separators=(",", ":")).encode("utf-8"), b" ")
    chunks = struct.pack("<II", len(js), _GLB_JSON) + js
    if buffer.blob:
        chunks += struct.pack("<II", len(buffer.blob), _GLB_BIN) + bytes(buffer.blob)
    data = struct.pack("<III", _GLB_MAGIC, 2, 12 + len(chunks)) + chunks
    atomic_write_bytes(Path(path), data)


def _glb_root_matrix(rotation) -> list[float] | None:
    """The root node's column-major 4x4 ``matrix`` of a proper rotation, or None without one."""
    if rotation is None:
        return None
    Q = np.asarray(rotation, dtype=np.float64)
    if Q.shape != (3, 3) or not np.allclose(Q @ Q.T, np.eye(3), atol=1e-6) or np.linalg.det(Q) < 0:
        raise ValueError(f"rotation must be a proper 3x3 rotation matrix, got {Q.tolist()}")
    M = np.eye(4)
    M[:3, :3] = Q
    return M.T.reshape(-1).tolist()  # glTF matrices are column-major


class _GlbBuffer:
    """The binary chunk of a GLB with its buffer views and accessors."""

    def __init__(self):
        self.blob = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, data: bytes, target: int) -> int:
        self.views.append({"buffer": 0, "byteOffset": len(self.blob), "byteLength": len(data), "target": target})
        self.blob.extend(_pad4(data))  # keeps every view's offset a multiple of 4
        return len(self.views) - 1


def _glb_mesh(p: MeshPart, buffer: _GlbBuffer) -> dict:
    """The glTF mesh of a part with triangles; its POSITION, COLOR_0 and index accessors go to ``buffer``."""
    if len(p.vertices) > np.iinfo(np.uint32).max:
        raise ValueError(f"meshes: part {p.camera_id!r} has too many vertices for uint32 indices")
    pos = np.ascontiguousarray(p.vertices, dtype="<f4")
    rgba = np.empty((len(p.vertices), 4), dtype=np.uint8)
    rgba[:, :3], rgba[:, 3] = p.colours, 255
    idx = np.ascontiguousarray(p.faces, dtype="<u4")
    accessors = buffer.accessors
    a_pos = len(accessors)
    accessors.append({"bufferView": buffer.view(pos.tobytes(), _ARRAY_BUFFER), "componentType": _FLOAT,
                      "count": len(pos), "type": "VEC3",
                      "min": pos.min(axis=0).astype(float).tolist(), "max": pos.max(axis=0).astype(float).tolist()})
    accessors.append({"bufferView": buffer.view(rgba.tobytes(), _ARRAY_BUFFER), "componentType": _UNSIGNED_BYTE,
                      "normalized": True, "count": len(rgba), "type": "VEC4"})
    accessors.append({"bufferView": buffer.view(idx.tobytes(), _ELEMENT_ARRAY_BUFFER), "componentType": _UNSIGNED_INT,
                      "count": int(idx.size), "type": "SCALAR",
                      "min": [int(idx.min())], "max": [int(idx.max())]})
    return {"name": p.camera_id, "primitives": [{
        "attributes": {"POSITION": a_pos, "COLOR_0": a_pos + 1}, "indices": a_pos + 2,
        "material": 0, "mode": 4}]}


def _gltf(nodes: list[dict], matrix, meshes_json: list[dict], buffer: _GlbBuffer) -> dict:
    """The glTF JSON: scene 0 with the root node ``depfusion`` over the parts' nodes, the unlit material."""
    root = {"name": "depfusion", "children": list(range(1, len(nodes) + 1))}
    if matrix is not None:
        root["matrix"] = matrix
    if not nodes:
        del root["children"]
    gltf = {
        "asset": {"version": "2.0", "generator": "depfusion (Tylecek 2008, 3.8.5)"},
        "scene": 0,
        "scenes": [{"name": "depfusion", "nodes": [0]}],
        "nodes": [root] + nodes,
    }
    if meshes_json:
        gltf.update({
            "extensionsUsed": ["KHR_materials_unlit"],
            "materials": [{"name": "vertex colours", "doubleSided": True, "extensions": {"KHR_materials_unlit": {}},
                           "pbrMetallicRoughness": {"baseColorFactor": [1.0, 1.0, 1.0, 1.0],
                                                    "metallicFactor": 0.0, "roughnessFactor": 1.0}}],
            "meshes": meshes_json,
            "accessors": buffer.accessors,
            "bufferViews": buffer.views,
            "buffers": [{"byteLength": len(buffer.blob)}],
        })
    return gltf


def _obj_name(text: str) -> str:
    """An OBJ object name: one token, no whitespace or control characters."""
    return re.sub(r"[\s\x00-\x1f\x7f]", "_", text)


def write_obj(path, meshes) -> None:
    """Write the meshes as a Wavefront OBJ with per-vertex colours, one object per camera.

    Per part: ``o <camera id>`` (whitespace replaced by ``_``), its vertices
    as ``v x y z r g b`` (coordinates with 9 significant digits, colours
    ``value / 255`` with 6, enough to recover the uint8 exactly), then its
    faces ``f a b c`` with 1-based indices into the file's global vertex list
    (offset by the earlier parts' vertices). Comments give each part's camera
    number and sizes. No normals, texture coordinates or materials.

    Parameters
    ----------
    path : str or Path
    meshes : sequence of MeshPart
    """
    parts = _parts(meshes)
    text = [f"# depfusion mesh (Tylecek 2008, 3.8.5): {len(parts)} camera(s)\n",
            "# vertex colours: v x y z r g b, r g b in [0, 1]\n"]
    v0 = 0
    for p in parts:
        text.append(f"# camera {p.camera_number} {_comment(p.camera_id)}: {len(p.vertices)} vertices, {len(p.faces)} faces\n")
        text.append(f"o {_obj_name(p.camera_id)}\n")
        rows = np.concatenate([p.vertices, p.colours / 255.0], axis=1)
        text.append(_format_rows(rows, "v %.9g %.9g %.9g %.6g %.6g %.6g\n"))
        text.append(_format_rows(p.faces + (v0 + 1), "f %d %d %d\n"))
        v0 += len(p.vertices)
    atomic_write_bytes(Path(path), "".join(text).encode("utf-8"))


_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
              "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}
_PLY_HEADER_MAX = 1 << 20  # bytes


def _ply_header(path: Path, data: bytes):
    """(format, [(element, count, least bytes of one row)], header length) of a PLY file's header."""
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise MeshFileError(f"{path}: (header) = {data[:16]!r}: not a PLY file (no 'ply' ... 'end_header')")
    stop = data.find(b"\n", end)
    lines = data[:end].decode("ascii", "replace").splitlines()
    fmt, elements = None, []
    for no, line in enumerate(lines, 1):
        f = line.split()
        if f[:1] == ["format"] and len(f) >= 2:
            fmt = f[1]
        elif f[:1] == ["element"]:
            if len(f) != 3 or not f[2].isdigit():
                raise MeshFileError(f"{path}: header line {no}: element = {line.strip()[:60]!r}: expected 'element NAME COUNT'")
            elements.append([f[1], int(f[2]), 0])
        elif f[:1] == ["property"] and elements:
            # a list row holds at least its count; a scalar its type's size (ASCII: one character and a separator)
            size = _PLY_SIZES.get(f[2] if f[1:2] == ["list"] and len(f) > 2 else f[1] if len(f) > 1 else "", 0)
            elements[-1][2] += size if fmt != "ascii" else 2
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise MeshFileError(f"{path}: format = {fmt!r}: must be ascii, binary_little_endian or binary_big_endian")
    return fmt, elements, (stop + 1 if stop >= 0 else len(data))


def read_ply(path):
    """Read a PLY file (ASCII or binary, either byte order) with ``plyfile``: a mesh or a point cloud.

    The header's element counts are checked against the file's length before
    any element is read (a header cannot make it allocate more than the file
    holds). Faces (``vertex_indices`` or ``vertex_index``) with more than
    three corners are split into triangles as a fan; a file without faces is
    a point cloud.

    Returns
    -------
    vertices : (V, 3) float64
    faces : (F, 3) int64 (no rows for a point cloud)
    colors : (V, 3) uint8 or None
    """
    import plyfile

    path = Path(path)
    if not path.is_file():
        raise MeshFileError(f"{path}: file is missing")
    with open(path, "rb") as f:
        fmt, elements, start = _ply_header(path, f.read(_PLY_HEADER_MAX))
        held = os.fstat(f.fileno()).st_size - start
    need = sum(count * row for _, count, row in elements)
    if need > held:
        raise MeshFileError(f"{path}: (header) = {', '.join(f'{n} {c}' for n, c, _ in elements)}: needs at least "
                            f"{need} bytes of data, the file holds {held}")
    try:
        try:
            ply = plyfile.PlyData.read(str(path), mmap=False, known_list_len={"face": {"vertex_indices": 3}})
        except (plyfile.PlyParseError, ValueError, IndexError):  # faces that are not all triangles, or another name
            ply = plyfile.PlyData.read(str(path), mmap=False)
    except (plyfile.PlyParseError, ValueError, IndexError, TypeError, EOFError) as exc:
        raise MeshFileError(f"{path}: (PLY body) = unreadable: {str(exc)[:200]}") from None
    return _ply_arrays(path, ply)


def _ply_arrays(path: Path, ply):
    names = [e.name for e in ply.elements]
    if "vertex" not in names:
        raise MeshFileError(f"{path}: element vertex = missing: a PLY mesh or point cloud needs vertices")
    v = ply["vertex"].data
    if not all(k in v.dtype.names for k in "xyz"):
        raise MeshFileError(f"{path}: vertex properties = {list(v.dtype.names)}: needs x, y, z")
    V = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64)
    C = None
    if all(k in v.dtype.names for k in ("red", "green", "blue")):
        C = np.stack([v["red"], v["green"], v["blue"]], axis=1).astype(np.uint8)
    F = np.zeros((0, 3), np.int64)
    if "face" in names and len(ply["face"].data):
        d = ply["face"].data
        key = next((k for k in ("vertex_indices", "vertex_index") if k in d.dtype.names), None)
        if key is None:
            raise MeshFileError(f"{path}: face properties = {list(d.dtype.names)}: needs vertex_indices")
        F = _fan(path, d[key])
    return V, F, C


def _fan(path: Path, lists) -> np.ndarray:
    """Triangles of PLY face lists: rows of three as they are, longer polygons as fans."""
    if lists.dtype != object and lists.ndim == 2 and lists.shape[1] == 3:
        return lists.astype(np.int64)
    tris = []
    for k, poly in enumerate(lists):
        poly = np.asarray(poly, dtype=np.int64).reshape(-1)
        if len(poly) < 3:
            raise MeshFileError(f"{path}: face {k} = {poly.tolist()}: fewer than 3 vertices")
        tris.append(np.column_stack([np.full(len(poly) - 2, poly[0]), poly[1:-1], poly[2:]]))
    return np.concatenate(tris) if tris else np.zeros((0, 3), np.int64)
