"""Mesh files, thesis 3.8.5: binary PLY and VRML 2.0 writers, and a PLY reader.

The input of both writers is a sequence of :class:`MeshPart`, one per main
camera (the output of ``workers.mesh.camera_mesh`` plus the camera's id and
number). Both files are written atomically (temporary file and rename).

* :func:`write_ply` -- one binary little-endian PLY with all cameras' meshes
  concatenated; every vertex carries ``red, green, blue`` and ``camera`` (the
  number of its source camera); the comments list the cameras.
* :func:`write_vrml` -- VRML 2.0 (VRML97) with one ``Shape`` holding an
  ``IndexedFaceSet`` per camera (thesis 3.8.5: Coordinate, coordIndex, Color),
  named by ``DEF`` and a comment. Colours are per vertex and there is no
  ``Material``, so viewers show the image colours unlit; ``solid FALSE`` keeps
  the surface visible from behind too.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .images import atomic_write_bytes

__all__ = ["MeshPart", "MeshFileError", "write_ply", "write_vrml", "read_ply"]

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
        v = np.asarray(self.vertices, dtype=np.float64)
        f = np.asarray(self.faces)
        c = np.asarray(self.colours)
        where = f"MeshPart {self.camera_id!r}"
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
        if c.shape != v.shape or c.dtype != np.uint8:
            raise ValueError(f"{where}: colours must be ({len(v)}, 3) uint8, got {c.shape} {c.dtype}")
        if not (isinstance(self.camera_number, (int, np.integer)) and 0 <= self.camera_number <= 0xFFFF):
            raise ValueError(f"{where}: camera_number must be an integer in [0, 65535], got {self.camera_number!r}")
        if not isinstance(self.camera_id, str) or not self.camera_id:
            raise ValueError(f"MeshPart: camera_id must be a non-empty string, got {self.camera_id!r}")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f.astype(np.int64, copy=False))
        object.__setattr__(self, "colours", c)
        object.__setattr__(self, "camera_number", int(self.camera_number))


def _parts(meshes) -> list[MeshPart]:
    parts = list(meshes)
    for k, part in enumerate(parts):
        if not isinstance(part, MeshPart):
            raise ValueError(f"meshes[{k}] must be a MeshPart, got {type(part).__name__}")
    return parts


def _comment(text: str) -> str:
    """One line of free text, safe inside a PLY or VRML comment."""
    return re.sub(r"[\x00-\x1f\x7f]", "_", text)


def write_ply(path, meshes, *, double=False) -> None:
    """Write all meshes into one binary little-endian PLY file.

    Elements: ``vertex`` with ``x, y, z`` (float32, or float64 with
    ``double=True``), ``red, green, blue`` (uchar) and ``camera`` (ushort, the
    source camera number); ``face`` with ``vertex_indices`` (list uchar int).
    Face indices are offset so they index the concatenated vertex list. One
    ``comment camera <number> <id> vertices <first> <count>`` line per part.

    Parameters
    ----------
    path : str or Path
    meshes : sequence of MeshPart
    double : bool
        Store coordinates as float64 (default float32).
    """
    parts = _parts(meshes)
    coord = "<f8" if double else "<f4"
    vdtype = np.dtype(
        [("x", coord), ("y", coord), ("z", coord), ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("camera", "<u2")]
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
    for p in parts:
        m, k = len(p.vertices), len(p.faces)
        sl = slice(v0, v0 + m)
        vert["x"][sl], vert["y"][sl], vert["z"][sl] = p.vertices.T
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


_PLY_TYPES = {"char": "i1", "uchar": "u1", "int8": "i1", "uint8": "u1", "short": "<i2", "ushort": "<u2",
              "int16": "<i2", "uint16": "<u2", "int": "<i4", "uint": "<u4", "int32": "<i4", "uint32": "<u4",
              "float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8"}


def read_ply(path):
    """Read a binary little-endian triangle PLY (as written by :func:`write_ply`).

    Returns
    -------
    vertices : (V, 3) float64
    faces : (F, 3) int64
    colors : (V, 3) uint8 or None
    """
    path = Path(path)
    if not path.is_file():
        raise MeshFileError(f"{path}: file is missing")
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise MeshFileError(f"{path}: not a PLY file")
    lines = data[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        raise MeshFileError(f"{path}: only binary_little_endian PLY is supported")
    elements, current = [], None
    for line in lines:
        parts = line.split()
        if parts[:1] == ["element"]:
            current = (parts[1], int(parts[2]), [])
            elements.append(current)
        elif parts[:1] == ["property"] and current is not None:
            current[2].append(parts[1:])
    offset = end + len(b"end_header\n")
    out = {}
    for name, count, props in elements:
        if props and props[0][0] == "list":
            if len(props) != 1 or props[0][1] not in ("uchar", "uint8"):
                raise MeshFileError(f"{path}: element {name}: unsupported list layout")
            dt = np.dtype([("n", "u1"), ("i", _PLY_TYPES[props[0][2]], (3,))])
            arr = np.frombuffer(data, dtype=dt, count=count, offset=offset)
            if count and np.any(arr["n"] != 3):
                raise MeshFileError(f"{path}: element {name}: only triangles are supported")
        else:
            dt = np.dtype([(p[1], _PLY_TYPES[p[0]]) for p in props])
            arr = np.frombuffer(data, dtype=dt, count=count, offset=offset)
        offset += dt.itemsize * count
        out[name] = arr
    if "vertex" not in out or "face" not in out:
        raise MeshFileError(f"{path}: needs vertex and face elements")
    v = out["vertex"]
    V = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64)
    F = out["face"]["i"].astype(np.int64)
    C = None
    if v.dtype.names and "red" in v.dtype.names:
        C = np.stack([v["red"], v["green"], v["blue"]], axis=1).astype(np.uint8)
    return V, F, C
