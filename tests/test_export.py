"""Mesh writers, thesis 3.8.5: binary PLY and VRML 2.0, parsed back independently."""

from __future__ import annotations

import re

import numpy as np
import plyfile
import pytest

from depfusion.storage.mesh import MeshPart, write_ply, write_vrml
from depfusion.workers import mesh


def _parts():
    """Two cameras' meshes: a 4x5 grid of one camera, a single triangle of another."""
    K = np.array([[50.0, 0, 2.0], [0, 50.0, 1.5], [0, 0, 1]])
    rng = np.random.default_rng(0)
    depth = rng.uniform(1.0, 1.2, (4, 5))
    image = rng.integers(0, 256, (4, 5, 3), dtype=np.uint8)
    v, f, c = mesh.camera_mesh(K, np.eye(3), np.zeros(3), depth, np.ones((4, 5), bool), image)
    a = MeshPart("cam 00", 3, v, f, c)
    b = MeshPart(
        "view#7",
        12,
        np.array([[0.0, 0, 5], [1, 0, 5], [0, 1, 5.5]]),
        np.array([[0, 2, 1]]),
        np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], np.uint8),
    )
    return [a, b]


def test_ply_parses_back_with_plyfile(tmp_path):
    parts = _parts()
    path = tmp_path / "out" / "mesh.ply"
    write_ply(path, parts)
    ply = plyfile.PlyData.read(str(path))
    assert not ply.text and ply.byte_order == "<"
    vert, face = ply["vertex"].data, ply["face"].data
    nv = [len(p.vertices) for p in parts]
    assert len(vert) == sum(nv) == 23 and len(face) == sum(len(p.faces) for p in parts) == 25
    xyz = np.stack([vert["x"], vert["y"], vert["z"]], axis=1)
    assert vert["x"].dtype == np.float32
    np.testing.assert_allclose(xyz, np.concatenate([p.vertices for p in parts]), rtol=1e-6)
    rgb = np.stack([vert["red"], vert["green"], vert["blue"]], axis=1)
    np.testing.assert_array_equal(rgb, np.concatenate([p.colours for p in parts]))
    np.testing.assert_array_equal(vert["camera"], [3] * nv[0] + [12] * nv[1])
    faces = np.stack(face["vertex_indices"])
    np.testing.assert_array_equal(faces, np.concatenate([parts[0].faces, parts[1].faces + nv[0]]))
    assert "camera 3 cam 00 vertices 0 20" in ply.comments
    assert "camera 12 view#7 vertices 20 3" in ply.comments


def test_ply_layout_bytes_by_hand(tmp_path):
    parts = _parts()
    path = tmp_path / "mesh.ply"
    write_ply(path, parts, double=True)
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    assert header[:2] == ["ply", "format binary_little_endian 1.0"]
    assert "element vertex 23" in header and "element face 25" in header
    assert "property double x" in header and "property ushort camera" in header
    assert "property list uchar int vertex_indices" in header
    body = data[end:]
    assert len(body) == 23 * (3 * 8 + 3 + 2) + 25 * (1 + 3 * 4)
    vert = np.frombuffer(body[: 23 * 29], dtype=np.dtype([("xyz", "<f8", 3), ("rgb", "u1", 3), ("cam", "<u2")]))
    face = np.frombuffer(body[23 * 29 :], dtype=np.dtype([("n", "u1"), ("v", "<i4", 3)]))
    np.testing.assert_array_equal(vert["xyz"][-3:], parts[1].vertices)
    np.testing.assert_array_equal(vert["rgb"][-3:], parts[1].colours)
    assert set(vert["cam"][:20]) == {3} and set(vert["cam"][20:]) == {12}
    assert np.all(face["n"] == 3) and tuple(face["v"][-1]) == (20, 22, 21)


def test_empty_mesh_list_is_a_valid_ply(tmp_path):
    path = tmp_path / "empty.ply"
    write_ply(path, [])
    ply = plyfile.PlyData.read(str(path))
    assert len(ply["vertex"].data) == 0 and len(ply["face"].data) == 0
    empty = MeshPart("c", 0, np.empty((0, 3)), np.empty((0, 3), int), np.empty((0, 3), np.uint8))
    write_vrml(tmp_path / "empty.wrl", [empty])
    assert (tmp_path / "empty.wrl").read_text().count("Shape {") == 1


def _parse_vrml(text):
    """Tiny parser for what write_vrml emits: per Shape its DEF name, points, colours, coordIndex."""
    shapes = []
    for m in re.finditer(r"DEF (\S+) Shape \{(.*?)\n\}\n", text, re.S):
        body = m.group(2)
        point = re.search(r"coord Coordinate \{\s*point \[(.*?)\]", body, re.S).group(1)
        colour = re.search(r"color Color \{\s*color \[(.*?)\]", body, re.S).group(1)
        index = re.search(r"coordIndex \[(.*?)\]", body, re.S).group(1)
        floats = lambda s: np.array([float(t) for t in re.split(r"[\s,]+", s.strip()) if t])  # noqa: E731
        ints = [int(t) for t in re.split(r"[\s,]+", index.strip()) if t]
        shapes.append(
            dict(
                name=m.group(1),
                points=floats(point).reshape(-1, 3),
                colours=floats(colour).reshape(-1, 3),
                index=np.array(ints, dtype=int),
                per_vertex="colorPerVertex TRUE" in body,
            )
        )
    return shapes


def test_vrml_parses_back(tmp_path):
    parts = _parts()
    path = tmp_path / "mesh.wrl"
    write_vrml(path, parts)
    text = path.read_text(encoding="utf-8")
    assert text.startswith("#VRML V2.0 utf8\n")
    assert text.count("Shape {") == 2 and text.count("IndexedFaceSet {") == 2
    assert "# camera 3 cam 00: 20 vertices, 24 faces" in text
    shapes = _parse_vrml(text)
    assert [s["name"] for s in shapes] == ["camera3_cam_00", "camera12_view_7"]
    for s, p in zip(shapes, parts):
        assert s["per_vertex"]
        np.testing.assert_allclose(s["points"], p.vertices, rtol=1e-8)
        assert len(s["colours"]) == len(s["points"])
        np.testing.assert_allclose(s["colours"] * 255, p.colours, atol=0.02)
        assert len(s["index"]) % 4 == 0 and np.all(s["index"][3::4] == -1)  # triples ended by -1
        np.testing.assert_array_equal(s["index"].reshape(-1, 4)[:, :3], p.faces)  # per-shape indices


def test_invalid_input_writes_nothing(tmp_path):
    path = tmp_path / "mesh.ply"
    write_ply(path, _parts())
    before = path.read_bytes()
    with pytest.raises(ValueError, match=r"meshes\[1\]"):
        write_ply(path, [_parts()[0], "not a mesh"])
    with pytest.raises(ValueError, match=r"meshes\[0\]"):
        write_vrml(tmp_path / "mesh.wrl", [None])
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mesh.ply"]


def test_meshpart_checks_name_the_field():
    v = np.zeros((3, 3))
    c = np.zeros((3, 3), np.uint8)
    f = np.array([[0, 1, 2]])
    with pytest.raises(ValueError, match="faces"):
        MeshPart("c", 0, v, np.array([[0, 1, 3]]), c)
    with pytest.raises(ValueError, match="colours"):
        MeshPart("c", 0, v, f, c.astype(float))
    with pytest.raises(ValueError, match="vertices"):
        MeshPart("c", 0, np.full((3, 3), np.nan), f, c)
    with pytest.raises(ValueError, match="camera_number"):
        MeshPart("c", 70000, v, f, c)
    with pytest.raises(ValueError, match="camera_id"):
        MeshPart("", 0, v, f, c)
