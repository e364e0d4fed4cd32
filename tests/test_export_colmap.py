"""`depfusion export --format colmap-dense` and `--points`, read back by the formats' specs.

COLMAP's ``.bin`` arrays as COLMAP's scripts/python/read_write_dense.py reads them, its text model as
scripts/python/read_write_model.py does, the point cloud with plyfile. (pycolmap, the bench extra, reads
the same workspace in benchmarks/peers.py.)
"""

from __future__ import annotations

import io

import numpy as np
import plyfile
import pytest

from depfusion.service.cli import main
from depfusion.service.depth_import import import_colmap_dense
from depfusion.service.export import fused_mesh
from depfusion.service.state import cameras_at
from depfusion.storage.scene import load_scene
from depfusion.storage.store import open_store
from depfusion.storage.synth import read_gt_depth
from tests.fusion_runs import OPTIONS, fuse_small_castle
from depfusion.workers import geometry
from tests.test_import_depth_maps import _quat_R, _spec_cameras_txt, _spec_images_txt, _spec_mat


@pytest.fixture(scope="module")
def fused(tmp_path_factory):
    root = tmp_path_factory.mktemp("export_colmap")
    scene, store, result, _ = fuse_small_castle(root, OPTIONS)
    return scene, store, result


def _points3d(path):
    """POINT3D_ID X Y Z R G B ERROR TRACK[] lines: the ids and the (image id, 2D index) tracks."""
    out = {}
    for line in path.read_text().splitlines():
        if line and not line.startswith("#"):
            f = line.split()
            out[int(f[0])] = (np.array(f[1:4], float), np.array(f[8:], int).reshape(-1, 2))
    return out


def test_colmap_dense_export_by_colmaps_spec(fused, tmp_path):
    scene, store, result = fused
    ws = tmp_path / "ws"
    assert main(["export", str(store), "--format", "colmap-dense", "-o", str(ws)]) == 0
    s = open_store(store)
    it = result.iterations
    cams = cameras_at(s, it)
    sparse = _spec_cameras_txt(ws / "sparse" / "cameras.txt")
    images = _spec_images_txt(ws / "sparse" / "images.txt")
    assert sorted(images) == sorted(f"{c}.png" for c in s.camera_ids)
    for c in s.camera_ids:
        q, t, cid = images[f"{c}.png"]
        model, w, h, params = sparse[cid]
        K = cams[c].K
        assert (model, w, h) == ("PINHOLE", cams[c].width, cams[c].height)
        assert np.allclose(params, [K[0, 0], K[1, 1], K[0, 2], K[1, 2]], atol=1e-12)  # COLMAP's dense convention
        R = _quat_R(q)
        assert np.allclose(R, cams[c].R, atol=1e-12) and np.allclose(-R.T @ t, cams[c].C, atol=1e-12)
        assert (ws / "images" / f"{c}.png").is_file()
    parts = {p.camera_id: p for p in fused_mesh(store, redundancy_removal=False).parts}
    for c in result.main:
        depth = _spec_mat(ws / "stereo" / "depth_maps" / f"{c}.png.geometric.bin")
        on = depth > 0
        # the surface the mesh export triangulates (without 3.8.1): each vertex's depth at its pixel
        x, z = geometry.project(cams[c].K, cams[c].R, cams[c].C, parts[c].vertices)
        col, row = np.rint(x).astype(int).T
        assert on.sum() >= len(z) > 0.3 * on.size
        assert np.allclose(depth[row, col], z, rtol=1e-5)
        gt = read_gt_depth(scene.root, c)
        both = on & (gt > 0)
        assert np.median(np.abs(depth[both] - gt[both]) / gt[both]) < 0.01
        normals = _spec_mat(ws / "stereo" / "normal_maps" / f"{c}.png.geometric.bin")
        assert np.allclose(np.linalg.norm(normals[on], axis=1), 1, atol=1e-5) and np.all(normals[~on] == 0)
        H, W = depth.shape
        y, x = np.mgrid[0:H, 0:W]
        rays = np.stack([x, y, np.ones_like(x)], -1) @ np.linalg.inv(cams[c].K).T
        assert np.all(np.sum(normals[on] * rays[on], axis=1) < 0)  # facing the camera
    points = _points3d(ws / "sparse" / "points3D.txt")
    assert len(points) > 100 and all(track.shape == (2, 2) for _, track in points.values())
    assert (ws / "stereo" / "fusion.cfg").read_text().split() == [f"{c}.png" for c in result.main]


def test_colmap_dense_export_imports_back(fused, tmp_path):
    scene, store, result = fused
    ws = tmp_path / "ws"
    assert main(["export", str(store), "--format", "colmap-dense", "-o", str(ws)]) == 0
    report = import_colmap_dense(ws, tmp_path / "back")
    assert report.with_depth == len(result.main) and all(n > 1000 for _, _, n in report.pairs)
    back = load_scene(tmp_path / "back")
    cams = cameras_at(open_store(store), result.iterations)
    for c in back.cameras:
        assert np.allclose(c.C, cams[c.id].C, atol=1e-12) and np.allclose(c.K, cams[c.id].K)


def test_colmap_dense_output_rules(fused, tmp_path, capsys):
    scene, store, _ = fused
    folder = tmp_path / "ws"
    assert main(["export", str(store), "-o", str(folder)]) == 2  # no suffix and no --format
    assert "--format colmap-dense for a folder" in capsys.readouterr().err
    assert main(["export", str(store), "--format", "colmap-dense", "-o", str(tmp_path / "m.ply")]) == 2
    assert main(["export", str(store), "--format", "colmap-dense", "--points", "-o", str(folder)]) == 2
    assert not folder.exists() and not (tmp_path / "m.ply").exists()
    assert main(["export", str(store), "--format", "colmap-dense", "-o", str(folder)]) == 0
    assert main(["export", str(store), "--format", "colmap-dense", "-o", str(folder)]) == 2  # kept
    assert main(["export", str(store), "--format", "colmap-dense", "-o", str(folder), "--overwrite"]) == 0
    mine = tmp_path / "mine"
    (mine / "stereo").mkdir(parents=True)
    (mine / "stereo" / "fusion.cfg").write_text("a COLMAP workspace of the user's\n")
    assert main(["export", str(store), "--format", "colmap-dense", "-o", str(mine), "--overwrite"]) == 2
    assert (mine / "stereo" / "fusion.cfg").read_text() == "a COLMAP workspace of the user's\n"


def test_points_export_has_normals_and_colours_and_no_faces(fused, tmp_path):
    scene, store, result = fused
    out = tmp_path / "points.ply"
    assert main(["export", str(store), "--points", "-o", str(out)]) == 0
    ply = plyfile.PlyData.read(str(out))
    v = ply["vertex"].data
    assert {"x", "y", "z", "nx", "ny", "nz", "red", "green", "blue", "camera"} <= set(v.dtype.names)
    assert ply["face"].count == 0
    mesh = fused_mesh(store)
    assert len(v) >= sum(len(p.vertices) for p in mesh.parts)  # every surface pixel, the mesh's and more
    X = np.stack([v["x"], v["y"], v["z"]], 1).astype(float)
    n = np.stack([v["nx"], v["ny"], v["nz"]], 1).astype(float)
    assert np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-5)
    cams = cameras_at(open_store(store), result.iterations)
    for k, c in enumerate(result.main):
        mine = v["camera"] == k
        assert mine.any()
        assert np.all(np.sum(n[mine] * (X[mine] - cams[c].C), axis=1) < 0)  # facing its camera
    assert np.ptp(np.stack([v["red"], v["green"], v["blue"]], 1), axis=0).max() > 50  # the images' colours
    assert main(["export", str(store), "--points", "--format", "glb", "-o", str(tmp_path / "p.glb")]) == 2
    assert main(["export", str(store), "--points", "-o", str(out)]) == 2  # an existing file is kept


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_long_steps_draw_progress_bars_on_a_terminal_only(fused, tmp_path, monkeypatch):
    scene, store, _ = fused
    commands = {
        "ingest images": ["ingest", str(scene.root), "-o", str(tmp_path / "s.zarr")],
        "mesh": ["export", str(store), "-o", str(tmp_path / "m.ply")],
        "report figures": ["report", str(store), "-o", str(tmp_path / "r"), "--no-3d"],
        "evaluate": ["evaluate", str(store), "--scene", str(scene.root)],
    }
    for bar, argv in commands.items():
        for terminal in (True, False):
            err = _Terminal() if terminal else io.StringIO()
            monkeypatch.setattr("sys.stderr", err)
            assert main(argv + ["--overwrite"] * (argv[0] in ("ingest", "export"))) == 0
            assert (bar in err.getvalue()) == terminal, (bar, terminal, err.getvalue()[-300:])
