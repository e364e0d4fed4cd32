"""Mesh export formats (PLY, GLB, OBJ, VRML) parsed back by independent readers, and simplification."""

from __future__ import annotations

import json
import re
import struct

import numpy as np
import plyfile
import pygltflib
import pytest
import trimesh

from depfusion.service.cli import main
from depfusion.service.fusion import run_fusion
from depfusion.service.synth import make_synthetic
from depfusion.storage.mesh import MeshPart, write_glb, write_obj, write_ply, write_vrml
from depfusion.service.ingest import ingest
from depfusion.workers.geometry import up_rotation
from depfusion.workers.options import FusionOptions
from depfusion.workers.simplify import simplify_mesh


def _parts():
    """Two cameras: a unit square of two triangles, a single triangle; distinct known colours."""
    a = MeshPart(
        "cam 00",
        3,
        np.array([[0.0, 0, 1], [1, 0, 1], [0, 1, 1], [1, 1, 1.25]]),
        np.array([[0, 2, 1], [1, 2, 3]]),
        np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 20, 30]], np.uint8),
    )
    b = MeshPart(
        "view#7",
        12,
        np.array([[0.0, 0, 5], [1.5, 0, 5], [0, -2, 5.5]]),
        np.array([[0, 2, 1]]),
        np.array([[1, 2, 3], [128, 129, 254], [77, 0, 200]], np.uint8),
    )
    return [a, b]


def _glb_chunks(data: bytes):
    magic, version, length = struct.unpack_from("<III", data)
    assert (magic, version, length) == (0x46546C67, 2, len(data))
    jlen, jtype = struct.unpack_from("<II", data, 12)
    assert jtype == 0x4E4F534A and jlen % 4 == 0
    gltf = json.loads(data[20 : 20 + jlen])
    blen, btype = struct.unpack_from("<II", data, 20 + jlen)
    assert btype == 0x004E4942 and blen % 4 == 0
    return gltf, data[28 + jlen : 28 + jlen + blen]


def test_glb_parses_back_with_pygltflib(tmp_path):
    parts = _parts()
    path = tmp_path / "mesh.glb"
    write_glb(path, parts)
    g = pygltflib.GLTF2().load(str(path))
    assert g.asset.version == "2.0"
    assert [n.name for n in g.nodes] == ["depfusion", "cam 00", "view#7"]
    assert g.scenes[g.scene].nodes == [0] and g.nodes[0].children == [1, 2] and g.nodes[0].matrix is None
    assert [m.name for m in g.meshes] == ["cam 00", "view#7"]
    assert [g.nodes[k].extras["camera_number"] for k in (1, 2)] == [3, 12]
    assert "KHR_materials_unlit" in g.extensionsUsed and g.materials[0].doubleSided
    blob = g.binary_blob()
    assert len(blob) % 4 == 0
    for node, part in zip(g.nodes[1:], parts):
        prim = g.meshes[node.mesh].primitives[0]
        assert prim.mode == pygltflib.TRIANGLES
        acc = {k: g.accessors[i] for k, i in (("pos", prim.attributes.POSITION), ("col", prim.attributes.COLOR_0),
                                              ("idx", prim.indices))}

        def read(a, dtype, width):
            view = g.bufferViews[a.bufferView]
            assert view.byteOffset % 4 == 0 and (a.byteOffset or 0) % 4 == 0
            return np.frombuffer(blob, dtype=dtype, count=a.count * width, offset=view.byteOffset).reshape(a.count, width)

        assert acc["pos"].componentType == pygltflib.FLOAT and acc["pos"].type == "VEC3"
        pos = read(acc["pos"], "<f4", 3)
        np.testing.assert_array_equal(pos, part.vertices.astype(np.float32))
        assert acc["pos"].min == pos.min(axis=0).tolist() and acc["pos"].max == pos.max(axis=0).tolist()
        assert acc["col"].componentType == pygltflib.UNSIGNED_BYTE and acc["col"].normalized and acc["col"].type == "VEC4"
        col = read(acc["col"], "u1", 4)
        np.testing.assert_array_equal(col[:, :3], part.colours)
        assert np.all(col[:, 3] == 255)
        assert acc["idx"].componentType == pygltflib.UNSIGNED_INT and acc["idx"].type == "SCALAR"
        np.testing.assert_array_equal(read(acc["idx"], "<u4", 1).reshape(-1, 3), part.faces)
        assert acc["idx"].min == [int(part.faces.min())] and acc["idx"].max == [int(part.faces.max())]
        assert g.bufferViews[acc["idx"].bufferView].target == pygltflib.ELEMENT_ARRAY_BUFFER


def test_glb_layout_by_hand(tmp_path):
    path = tmp_path / "mesh.glb"
    write_glb(path, _parts())
    gltf, blob = _glb_chunks(path.read_bytes())
    assert gltf["buffers"] == [{"byteLength": len(blob)}]
    assert all(v["byteOffset"] % 4 == 0 for v in gltf["bufferViews"])
    # 4 vertices: 48 B positions, 16 B colours, 24 B indices; 3 vertices: 36 + 12 + 12
    assert [v["byteLength"] for v in gltf["bufferViews"]] == [48, 16, 24, 36, 12, 12]


def test_glb_parses_back_with_trimesh(tmp_path):
    parts = _parts()
    path = tmp_path / "mesh.glb"
    write_glb(path, parts)
    scene = trimesh.load(str(path), process=False)
    assert isinstance(scene, trimesh.Scene)
    assert set(scene.geometry) == {"cam 00", "view#7"}
    assert set(scene.graph.nodes_geometry) == {"cam 00", "view#7"}
    for part in parts:
        m = scene.geometry[part.camera_id]
        np.testing.assert_allclose(m.vertices, part.vertices, rtol=1e-7)
        np.testing.assert_array_equal(m.faces, part.faces)
        # with materials loaded (pillow present) trimesh keeps COLOR_0 as a vertex attribute
        rgba = m.visual.vertex_attributes["color"] if m.visual.kind == "texture" else m.visual.vertex_colors
        np.testing.assert_array_equal(np.asarray(rgba)[:, :3], part.colours)
    plain = trimesh.load(str(path), process=False, skip_materials=True)
    for part in parts:
        np.testing.assert_array_equal(plain.geometry[part.camera_id].visual.vertex_colors[:, :3], part.colours)


def test_glb_rotation_puts_the_camera_up_on_y(tmp_path):
    # cameras looking along +z with image y down: world up is -y; a second one tilted
    t = np.radians(20)
    tilt = np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])
    Q = up_rotation(np.stack([np.eye(3), tilt]))
    assert np.allclose(Q @ Q.T, np.eye(3)) and np.isclose(np.linalg.det(Q), 1)
    up = -(np.eye(3)[1] + tilt[1]) / 2
    np.testing.assert_allclose(Q @ (up / np.linalg.norm(up)), [0, 1, 0], atol=1e-12)
    path = tmp_path / "up.glb"
    write_glb(path, _parts(), rotation=Q)
    g = pygltflib.GLTF2().load(str(path))
    np.testing.assert_allclose(np.array(g.nodes[0].matrix).reshape(4, 4).T[:3, :3], Q)
    scene = trimesh.load(str(path), process=False)
    world = scene.to_geometry()  # node transforms applied
    np.testing.assert_allclose(
        np.sort(world.vertices, axis=0), np.sort(np.concatenate([p.vertices for p in _parts()]) @ Q.T, axis=0), atol=1e-6
    )
    with pytest.raises(ValueError, match="rotation"):
        write_glb(tmp_path / "bad.glb", _parts(), rotation=np.diag([1.0, 1, -1]))
    assert not (tmp_path / "bad.glb").exists()


def test_glb_empty_part_is_a_node_without_mesh(tmp_path):
    empty = MeshPart("none", 1, np.empty((0, 3)), np.empty((0, 3), int), np.empty((0, 3), np.uint8))
    path = tmp_path / "e.glb"
    write_glb(path, [empty, _parts()[1]])
    g = pygltflib.GLTF2().load(str(path))
    assert [n.name for n in g.nodes] == ["depfusion", "none", "view#7"]
    assert g.nodes[1].mesh is None and g.nodes[2].mesh == 0
    write_glb(tmp_path / "none.glb", [])
    gltf = json.loads(pygltflib.GLTF2().load(str(tmp_path / "none.glb")).to_json())
    assert gltf["nodes"][0]["name"] == "depfusion" and not gltf.get("meshes")


def test_obj_parses_back_with_trimesh(tmp_path):
    parts = _parts()
    path = tmp_path / "mesh.obj"
    write_obj(path, parts)
    text = path.read_text()
    assert re.findall(r"^o (\S+)$", text, re.M) == ["cam_00", "view#7"]
    merged = trimesh.load(str(path), process=False, maintain_order=True)
    np.testing.assert_allclose(merged.vertices, np.concatenate([p.vertices for p in parts]), rtol=1e-9)
    np.testing.assert_array_equal(merged.faces, np.concatenate([parts[0].faces, parts[1].faces + 4]))
    np.testing.assert_array_equal(merged.visual.vertex_colors[:, :3], np.concatenate([p.colours for p in parts]))
    scene = trimesh.load(str(path), process=False, maintain_order=True, split_objects=True, group_material=False,
                         force="scene")
    assert set(scene.geometry) == {"cam_00", "view#7"}
    np.testing.assert_array_equal(scene.geometry["view#7"].faces, parts[1].faces + 4)  # global 1-based in file
    # the face lines by hand: 1-based global indices
    faces = np.array([[int(t) for t in line.split()[1:]] for line in text.splitlines() if line.startswith("f ")])
    np.testing.assert_array_equal(faces, np.concatenate([parts[0].faces, parts[1].faces + 4]) + 1)


def test_ply_and_vrml_parse_back(tmp_path):
    parts = _parts()
    write_ply(tmp_path / "m.ply", parts)
    vert = plyfile.PlyData.read(str(tmp_path / "m.ply"))["vertex"].data
    np.testing.assert_array_equal(np.stack([vert["red"], vert["green"], vert["blue"]], 1),
                                  np.concatenate([p.colours for p in parts]))
    write_vrml(tmp_path / "m.wrl", parts)
    text = (tmp_path / "m.wrl").read_text()
    assert re.findall(r"DEF (\S+) Shape", text) == ["camera3_cam_00", "camera12_view_7"]
    assert text.count("colorPerVertex TRUE") == 2


def _bump_grid(n=41, seed=0):
    """A flat n x n grid with a Gaussian bump around (30, 30); colour red left of x=20, blue right."""
    y, x = np.mgrid[0:n, 0:n].astype(float)
    z = 4.0 * np.exp(-((x - 30) ** 2 + (y - 30) ** 2) / 12.0)
    V = np.stack([x.ravel(), y.ravel(), z.ravel()], 1)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    F = np.concatenate([np.stack([a, c, d], 1), np.stack([a, d, b], 1)])
    C = np.where((x.ravel() < 20)[:, None], [[220, 10, 10]], [[10, 10, 220]]).astype(np.uint8)
    return V, F, C


def test_simplify_thins_the_flat_region_first_and_keeps_colours():
    V, F, C = _bump_grid()
    P, T, CC = simplify_mesh(V, F, C, ratio=0.25)
    assert abs(len(T) - round(0.25 * len(F))) <= 0.02 * len(F)
    assert T.min() >= 0 and T.max() == len(P) - 1 and CC.shape == (len(P), 3) and CC.dtype == np.uint8
    r_flat = np.hypot(V[:, 0] - 10, V[:, 1] - 10) < 6  # same-size disks, flat and on the bump
    r_bump = np.hypot(V[:, 0] - 30, V[:, 1] - 30) < 6
    k_flat = (np.hypot(P[:, 0] - 10, P[:, 1] - 10) < 6).sum()
    k_bump = (np.hypot(P[:, 0] - 30, P[:, 1] - 30) < 6).sum()
    assert k_bump > 0.5 * r_bump.sum()  # the bump keeps most of its vertices
    assert k_flat < 0.2 * r_flat.sum() and k_flat < k_bump / 4  # the plane is thinned much more
    # the flat part stays flat, the bump keeps its height
    assert np.all(np.abs(P[np.hypot(P[:, 0] - 30, P[:, 1] - 30) > 12, 2]) < 1e-4)  # bump height there < 3e-5
    assert P[:, 2].max() > 3.8
    # colours: only the two input colours far from the colour edge at x = 20
    left, right = P[:, 0] < 17, P[:, 0] > 23
    assert {tuple(c) for c in CC[left]} == {(220, 10, 10)} and {tuple(c) for c in CC[right]} == {(10, 10, 220)}


def test_simplify_edge_cases():
    V, F, C = _bump_grid(n=6)
    P, T, CC = simplify_mesh(V, F, C, ratio=1.0)
    np.testing.assert_array_equal(T, F)
    np.testing.assert_array_equal(CC, C)
    for bad in (0.0, 1.5, np.nan):
        with pytest.raises(ValueError, match="ratio"):
            simplify_mesh(V, F, C, ratio=bad)
    with pytest.raises(ValueError, match="colours"):
        simplify_mesh(V, F, C.astype(float), ratio=0.5)
    with pytest.raises(ValueError, match="faces"):
        simplify_mesh(V, F + len(V), C, ratio=0.5)


@pytest.fixture(scope="module")
def fused_store(tmp_path_factory):
    root = tmp_path_factory.mktemp("export_formats")
    scene = make_synthetic("castle", root / "castle", width=96, height=72, num_cameras=3)
    store = ingest(scene.root, root / "castle.zarr")
    result = run_fusion(store, FusionOptions(num_iterations=1, min_iterations=1), scheduler="sync")
    return store, result


def test_cli_export_every_format(fused_store, tmp_path, capsys):
    store, result = fused_store
    out = {f: tmp_path / f"m.{f}" for f in ("ply", "glb", "obj", "wrl")}
    for f, path in out.items():
        assert main(["export", str(store), "--format", f, "-o", str(path)]) == 0
    n_ply = plyfile.PlyData.read(str(out["ply"]))["face"].count
    assert n_ply > 1000
    g = pygltflib.GLTF2().load(str(out["glb"]))
    assert [n.name for n in g.nodes[1:]] == list(result.main)
    glb = trimesh.load(str(out["glb"]), process=False)
    assert sum(len(m.faces) for m in glb.geometry.values()) == n_ply
    obj = trimesh.load(str(out["obj"]), process=False)
    assert len(obj.faces) == n_ply
    assert re.findall(r"^o (\S+)$", out["obj"].read_text(), re.M) == list(result.main)
    assert out["wrl"].read_text().count("IndexedFaceSet") == len(result.main)
    # simplified GLB with the up rotation: fewer triangles, colours kept
    assert main(["export", str(store), "--format", "glb", "--simplify", "0.3", "--y-up", "-o", str(tmp_path / "s.glb")]) == 0
    assert "simplified to 0.3" in capsys.readouterr().out
    s = trimesh.load(str(tmp_path / "s.glb"), process=False)
    n_s = sum(len(m.faces) for m in s.geometry.values())
    assert 0.25 * n_ply < n_s < 0.4 * n_ply
    assert pygltflib.GLTF2().load(str(tmp_path / "s.glb")).nodes[0].matrix is not None


def test_cli_export_takes_the_format_from_the_suffix_and_keeps_existing_files(fused_store, tmp_path, capsys):
    store, _ = fused_store
    glb = tmp_path / "mesh.glb"
    assert main(["export", str(store), "-o", str(glb)]) == 0
    assert glb.read_bytes()[:4] == b"glTF" and pygltflib.GLTF2().load(str(glb)).nodes
    before = glb.read_bytes()
    assert main(["export", str(store), "-o", str(glb)]) == 2  # an existing file is kept ...
    assert "exists; pass --overwrite" in capsys.readouterr().err and glb.read_bytes() == before
    mine = tmp_path / "notes.ply"
    mine.write_text("my notes")
    assert main(["export", str(store), "--format", "ply", "-o", str(mine)]) == 2 and mine.read_text() == "my notes"
    assert main(["export", str(store), "-o", str(mine), "--overwrite"]) == 0  # ... unless asked
    assert mine.read_bytes().startswith(b"ply\n")
    assert main(["export", str(store), "--format", "ply", "-o", str(tmp_path / "m.glb")]) == 2
    assert "--format = 'ply': the file's suffix '.glb' says glb" in capsys.readouterr().err
    assert main(["export", str(store), "-o", str(tmp_path / "m.txt")]) == 2
    assert "names no mesh format" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mesh.glb", "notes.ply"]


@pytest.mark.parametrize("value", ["0", "2", "-0.5", "abc"])
def test_cli_rejects_a_bad_simplify_ratio(fused_store, tmp_path, capsys, value):
    store, _ = fused_store
    with pytest.raises(SystemExit) as exc:
        main(["export", str(store), "--format", "glb", "--simplify", value, "-o", str(tmp_path / "x.glb")])
    assert exc.value.code == 2
    assert "--simplify" in capsys.readouterr().err
    assert not (tmp_path / "x.glb").exists()


def test_export_mesh_api_names_a_bad_simplify(fused_store, tmp_path):
    from depfusion.service.export import export_mesh

    store, _ = fused_store
    with pytest.raises(ValueError, match="simplify"):
        export_mesh(store, tmp_path / "x.glb", format="glb", simplify=0)
    summary = export_mesh(store, tmp_path / "y.glb", format="glb")
    assert summary.format == "glb" and summary.faces > 1000 and (tmp_path / "y.glb").is_file()
