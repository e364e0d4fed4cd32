"""Depth maps of other tools as a scene's correspondences: `import colmap-dense` and `import depth-maps`,
the consistency kernel, and `synth --colmap / --colmap-dense`.

The workspaces are the project's own (``synth --colmap-dense``: the synthetic scene's true depth maps)
and every file is read back here by its format's spec (COLMAP's ``read_array`` and text model, MVSNet's
camera files, PFM), not by the readers under test.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from depfusion.service.cli import main
from depfusion.service.depth_import import import_colmap_dense, import_depth_maps
from depfusion.service.synth import make_synthetic, write_colmap_copies
from depfusion.storage.colmap_dense import DenseWorkspaceError, read_dense_workspace, read_mat
from depfusion.storage.images import write_pfm
from depfusion.storage.scene import load_scene, read_matches
from depfusion.storage.synth import read_gt_depth
from depfusion.workers import geometry
from depfusion.workers.depth_maps import consistent_matches, normal_map, one_way_matches


def _spec_mat(path):
    """COLMAP's scripts/python/read_write_dense.py read_array: W&H&C& then float32, (W, H, C) in Fortran order."""
    data = path.read_bytes()
    w, h, c = (int(v) for v in data.split(b"&", 3)[:3])
    start = len(b"&".join(data.split(b"&", 3)[:3])) + 1
    arr = np.frombuffer(data[start:], "<f4").reshape((w, h, c), order="F")
    return np.transpose(arr, (1, 0, 2)).squeeze()


def _spec_cameras_txt(path):
    """CAMERA_ID MODEL WIDTH HEIGHT PARAMS[] lines of a COLMAP cameras.txt."""
    out = {}
    for line in path.read_text().splitlines():
        if line and not line.startswith("#"):
            f = line.split()
            out[int(f[0])] = (f[1], int(f[2]), int(f[3]), [float(v) for v in f[4:]])
    return out


def _spec_images_txt(path):
    """IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, each followed by its POINTS2D line."""
    lines = [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]
    out = {}
    for head in lines[0::2]:
        f = head.split()
        out[f[9]] = (np.array(f[1:5], float), np.array(f[5:8], float), int(f[8]))
    return out


def _quat_R(q):
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


@pytest.fixture(scope="module")
def castle(tmp_path_factory):
    root = tmp_path_factory.mktemp("depthmaps")
    scene = make_synthetic("castle", root / "castle", width=160, height=120, num_cameras=4)
    write_colmap_copies(scene.root, colmap=root / "colmap", colmap_dense=root / "dense")
    return root, scene


# --- the kernel


def _plane_depth(K, R, C, n, d, shape):
    """z-depth of the plane n.X = d seen by camera (K, R, C), at the pixel centres."""
    H, W = shape
    y, x = np.mgrid[0:H, 0:W]
    rays = np.linalg.solve(K, np.stack([x.ravel(), y.ravel(), np.ones(x.size)])).T @ R  # world, camera z = 1
    lam = (d - n @ C) / (rays @ n)
    return lam.reshape(H, W)


def _turned(degrees):
    a = np.radians(degrees)
    return np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])


def test_consistent_matches_of_a_plane_are_exact_and_a_disagreeing_map_gives_none():
    K = np.array([[80.0, 0, 31.5], [0, 80.0, 23.5], [0, 0, 1]])
    Ra, Ca = np.eye(3), np.zeros(3)
    Rb, Cb = _turned(-8), np.array([0.6, 0.0, 0.0])
    n, d = np.array([0.1, -0.05, 1.0]), 4.0
    da, db = _plane_depth(K, Ra, Ca, n, d, (48, 64)), _plane_depth(K, Rb, Cb, n, d, (48, 64))
    xa, xb = consistent_matches(da, (K, Ra, Ca), db, (K, Rb, Cb))
    assert len(xa) > 0.9 * 2 * da.size  # most pixels of both maps see the other's plane
    X = geometry.triangulate(geometry.projection_matrix(K, Ra, Ca), geometry.projection_matrix(K, Rb, Cb), xa, xb)
    assert np.abs(X @ n - d).max() < 1e-3  # every correspondence is a point of the plane
    # a's pixels come first, on the integer grid; b's come second
    a1, _ = one_way_matches(da, (K, Ra, Ca), db, (K, Rb, Cb))
    assert np.array_equal(xa[: len(a1)], a1) and np.all(a1 == np.round(a1))
    # b's map 3 % further away: beyond the 1 % tolerance everywhere
    none_a, _ = consistent_matches(da, (K, Ra, Ca), 1.03 * db, (K, Rb, Cb))
    assert len(none_a) == 0
    # within 5 % they agree again: with a short baseline (disparity 12 px, 3 % of it 0.36 px) the
    # reprojection check lets them pass; with a wide one (about 50 px, 3 % of it 1.5 px) it refuses most
    loose, _ = consistent_matches(da, (K, Ra, Ca), 1.03 * db, (K, Rb, Cb), depth_tolerance=0.05)
    assert len(loose) > 0.95 * len(xa)
    Rw, Cw = _turned(-30), np.array([2.3, 0.0, 0.0])
    dw = _plane_depth(K, Rw, Cw, n, d, (48, 64))
    exact, _ = consistent_matches(da, (K, Ra, Ca), dw, (K, Rw, Cw))
    far, _ = consistent_matches(da, (K, Ra, Ca), 1.03 * dw, (K, Rw, Cw), depth_tolerance=0.05)
    wide_open, _ = consistent_matches(da, (K, Ra, Ca), 1.03 * dw, (K, Rw, Cw), depth_tolerance=0.05,
                                      max_reprojection=10.0)
    assert len(exact) > 0.7 * 2 * da.size and len(far) < 0.5 * len(exact) and len(wide_open) > 0.95 * len(exact)
    # no depth (0, NaN) is never matched
    holes = da.copy()
    holes[:, :32] = 0
    holes[0, 40] = np.nan
    ha, _ = one_way_matches(holes, (K, Ra, Ca), db, (K, Rb, Cb))
    assert ha[:, 0].min() >= 32 and not np.any((ha == [40, 0]).all(axis=1))


def test_normal_map_of_a_plane_is_its_normal_facing_the_camera():
    K = np.array([[80.0, 0, 31.5], [0, 80.0, 23.5], [0, 0, 1]])
    n = np.array([0.2, -0.1, 1.0])
    depth = _plane_depth(K, np.eye(3), np.zeros(3), n, 3.0, (48, 64))
    depth[:, :5] = 0
    normals = normal_map(K, depth)
    want = -n / np.linalg.norm(n)  # towards the camera at the origin
    assert np.abs(normals[:, 5:] - want).max() < 1e-6
    assert np.all(normals[:, :5] == 0)


# --- COLMAP dense workspaces


def test_synth_writes_a_workspace_of_the_true_depth_maps_by_colmaps_spec(castle):
    root, scene = castle
    ws = root / "dense"
    cams = _spec_cameras_txt(ws / "sparse" / "cameras.txt")
    imgs = _spec_images_txt(ws / "sparse" / "images.txt")
    assert sorted(imgs) == [f"{c.id}.png" for c in scene.cameras]
    for c in scene.cameras:
        q, t, cam_id = imgs[f"{c.id}.png"]
        model, w, h, params = cams[cam_id]
        # the dense stages' convention: K as it is (no half pixel)
        assert (model, w, h) == ("PINHOLE", c.width, c.height)
        assert np.allclose(params, [c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2]], atol=1e-12)
        R = _quat_R(q)
        assert np.allclose(R, c.R, atol=1e-12) and np.allclose(-R.T @ t, c.C, atol=1e-12)
        depth = _spec_mat(ws / "stereo" / "depth_maps" / f"{c.id}.png.geometric.bin")
        assert np.array_equal(depth, read_gt_depth(scene.root, c.id))
        normals = _spec_mat(ws / "stereo" / "normal_maps" / f"{c.id}.png.geometric.bin")
        on = depth > 0
        assert normals.shape == depth.shape + (3,) and np.allclose(np.linalg.norm(normals[on], axis=1), 1, atol=1e-5)
        assert (ws / "images" / f"{c.id}.png").is_file()
    # COLMAP's text model, read back as COLMAP's sparse convention (+0.5) by `import colmap`
    sparse = _spec_cameras_txt(root / "colmap" / "sparse" / "cameras.txt")
    c = scene.cameras[0]
    assert np.allclose(sparse[1][3], [c.K[0, 0], c.K[1, 1], c.K[0, 2] + 0.5, c.K[1, 2] + 0.5], atol=1e-12)


def test_synth_colmap_model_imports_back_to_the_same_cameras(castle, tmp_path):
    root, scene = castle
    out = tmp_path / "back"
    assert main(["import", "colmap", str(root / "colmap" / "sparse"), "--images", str(root / "colmap" / "images"),
                 "-o", str(out)]) == 0
    back = load_scene(out)
    for a, b in zip(scene.cameras, back.cameras):
        assert a.id == b.id and np.allclose(a.K, b.K, atol=1e-12) and np.allclose(a.R, b.R, atol=1e-12)
        assert np.allclose(a.C, b.C, atol=1e-12)


def test_colmap_dense_import_gives_the_scene_and_consistent_matches(castle, tmp_path, capsys):
    root, scene = castle
    out = tmp_path / "cd"
    assert main(["import", "colmap-dense", str(root / "dense"), "--out", str(out)]) == 0
    assert "consistent correspondences" in capsys.readouterr().out
    got = load_scene(out)
    assert got.camera_ids == scene.camera_ids
    for a, b in zip(scene.cameras, got.cameras):
        assert np.allclose(a.K, b.K) and np.allclose(a.R, b.R) and np.allclose(a.C, b.C)
    # the pairs are the matcher's choice (depfusion.service.match.auto_pairs) among the cameras with depth maps
    assert sorted(p.cameras for p in got.pairs) == sorted(p.cameras for p in scene.pairs)
    for pair in got.pairs:
        xa, xb = read_matches(out, pair)
        assert len(xa) > 0.4 * 160 * 120
        ca, cb = (got.camera(c) for c in pair.cameras)
        X = geometry.triangulate(geometry.projection_matrix(ca.K, ca.R, ca.C), geometry.projection_matrix(cb.K, cb.R, cb.C), xa, xb)
        _, lam = geometry.project(ca.K, ca.R, ca.C, X)
        gt = read_gt_depth(scene.root, ca.id)
        col, row = np.rint(xa[:, 0]).astype(int), np.rint(xa[:, 1]).astype(int)
        ref = gt[row, col]
        rel = np.abs(lam[ref > 0] - ref[ref > 0]) / ref[ref > 0]
        assert np.all(ref > 0) and np.percentile(rel, 99) < 0.01
    assert "COLMAP dense workspace" in got.extra["source"]


def test_depth_kind_prefers_geometric_and_falls_back_to_photometric(castle, tmp_path):
    root, scene = castle
    ws = tmp_path / "ws"
    shutil.copytree(root / "dense", ws)
    maps = ws / "stereo" / "depth_maps"
    (maps / "cam01.png.geometric.bin").rename(maps / "cam01.png.photometric.bin")
    default = {v.name: v.depth.name for v in read_dense_workspace(ws).views}
    assert default["cam01.png"] == "cam01.png.photometric.bin" and default["cam00.png"] == "cam00.png.geometric.bin"
    geometric = read_dense_workspace(ws, "geometric").views
    assert [v.depth is None for v in geometric] == [False, True, False, False]
    assert [v.depth is None for v in read_dense_workspace(ws, "photometric").views] == [True, False, True, True]
    report = import_colmap_dense(ws, tmp_path / "geo", depth_kind="geometric")
    assert report.with_depth == 3 and all("cam01" not in p[:2] for p in report.pairs)


def test_hostile_and_bad_workspaces_exit_2_and_write_nothing(castle, tmp_path, capsys):
    root, _ = castle
    ws = tmp_path / "ws"
    shutil.copytree(root / "dense", ws)
    bad = ws / "stereo" / "depth_maps" / "cam00.png.geometric.bin"
    bad.write_bytes(b"16000&16000&1&" + b"\0" * 16)  # 2.56e8 pixels declared, 4 values held
    with pytest.raises(DenseWorkspaceError, match="needs 1024000000 bytes of data, the file holds 16"):
        read_mat(bad)
    bad.write_bytes(b"100000&100000&1&" + b"\0" * 16)  # beyond 2^28 pixels: refused by the header alone
    with pytest.raises(DenseWorkspaceError, match="at most 268435456 pixels"):
        read_mat(bad)
    bad.write_bytes(b"160&120&3&" + b"\0" * (4 * 160 * 120 * 3))  # a normal map where a depth map belongs
    with pytest.raises(DenseWorkspaceError, match="3 channel"):
        read_mat(bad, channels=1)
    bad.write_bytes(b"not a map")
    out = tmp_path / "scene"
    assert main(["import", "colmap-dense", str(ws), "--out", str(out)]) == 2
    assert "cam00.png.geometric.bin: header" in capsys.readouterr().err
    assert not out.exists() and not list(tmp_path.glob(".scene*"))
    # a camera that is not undistorted
    shutil.copytree(root / "dense", tmp_path / "ws2")
    cams = tmp_path / "ws2" / "sparse" / "cameras.txt"
    lines = cams.read_text().splitlines()
    k = next(i for i, ln in enumerate(lines) if ln.startswith("2 PINHOLE"))
    f = lines[k].split()
    lines[k] = " ".join(["2", "SIMPLE_RADIAL", f[2], f[3], f[4], f[6], f[7], "0.01"])
    cams.write_text("\n".join(lines) + "\n")
    assert main(["import", "colmap-dense", str(tmp_path / "ws2"), "--out", str(out)]) == 2
    assert "camera 2: model = 'SIMPLE_RADIAL': a dense workspace has undistorted PINHOLE" in capsys.readouterr().err
    assert not out.exists()
    # no sparse/: not a workspace; an existing folder of the user's is kept
    assert main(["import", "colmap-dense", str(tmp_path / "nothing"), "--out", str(out)]) == 2
    assert "sparse/ = missing" in capsys.readouterr().err
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    assert main(["import", "colmap-dense", str(root / "dense"), "--out", str(mine), "--overwrite"]) == 2
    assert (mine / "notes.txt").read_text() == "keep"
    assert main(["import", "colmap-dense", str(root / "dense"), "--out", str(out), "--depth-tolerance", "2"]) == 2


# --- MVSNet-style folders


def _write_mvsnet(scene, folder, *, half=False, npy=()):
    (folder / "images").mkdir(parents=True)
    (folder / "cams").mkdir()
    (folder / "depths").mkdir()
    for c in scene.cameras:
        shutil.copy(scene.root / c.image, folder / "images" / f"{c.id}.png")
        E = np.eye(4)
        E[:3, :3], E[:3, 3] = c.R, -c.R @ c.C
        lines = ["extrinsic"] + [" ".join(repr(float(v)) for v in row) for row in E] + ["", "intrinsic"]
        lines += [" ".join(repr(float(v)) for v in row) for row in c.K] + ["", "4.0 0.01 192 5.92"]
        (folder / "cams" / f"{c.id}_cam.txt").write_text("\n".join(lines) + "\n")
        depth = read_gt_depth(scene.root, c.id)
        if half:  # every second pixel: the depth map of a network that works at half resolution
            depth = depth[::2, ::2]
        if c.id in npy:
            np.save(folder / "depths" / f"{c.id}.npy", depth)
        else:
            write_pfm(folder / "depths" / f"{c.id}.pfm", depth)


def _spec_pfm(path):
    with open(path, "rb") as f:
        assert f.readline().strip() == b"Pf"
        w, h = (int(v) for v in f.readline().split())
        scale = float(f.readline())
        data = np.frombuffer(f.read(), "<f4" if scale < 0 else ">f4").reshape(h, w)
    return data[::-1]


def test_depth_maps_folder_imports_with_pfm_and_npy(castle, tmp_path):
    root, scene = castle
    folder = tmp_path / "mvs"
    _write_mvsnet(scene, folder, npy=("cam02",))
    assert np.array_equal(_spec_pfm(folder / "depths" / "cam00.pfm"), read_gt_depth(scene.root, "cam00"))
    out = tmp_path / "scene"
    assert main(["import", "depth-maps", str(folder), "-o", str(out)]) == 0
    got = load_scene(out)
    # the same depth maps as the COLMAP workspace's: the same correspondences
    cd = import_colmap_dense(root / "dense", tmp_path / "cd")
    assert [p[2] for p in import_depth_maps(folder, tmp_path / "again").pairs] == [p[2] for p in cd.pairs]
    for a, b in zip(scene.cameras, got.cameras):
        assert np.allclose(a.K, b.K) and np.allclose(a.R, b.R, atol=1e-12) and np.allclose(a.C, b.C, atol=1e-12)


def test_half_resolution_depth_maps_give_matches_in_image_pixels(castle, tmp_path):
    root, scene = castle
    folder = tmp_path / "half"
    _write_mvsnet(scene, folder, half=True)
    report = import_depth_maps(folder, tmp_path / "scene")
    got = load_scene(tmp_path / "scene")
    assert all(n > 0.08 * 160 * 120 for _, _, n in report.pairs)
    pair = got.pairs[0]
    xa, xb = read_matches(got.root, pair)
    ca, cb = (got.camera(c) for c in pair.cameras)
    X = geometry.triangulate(geometry.projection_matrix(ca.K, ca.R, ca.C), geometry.projection_matrix(cb.K, cb.R, cb.C), xa, xb)
    _, lam = geometry.project(ca.K, ca.R, ca.C, X)
    gt = read_gt_depth(scene.root, ca.id)
    ref = gt[np.rint(xa[:, 1]).astype(int), np.rint(xa[:, 0]).astype(int)]
    ok = ref > 0
    assert ok.mean() > 0.95 and np.median(np.abs(lam[ok] - ref[ok]) / ref[ok]) < 0.01


def test_bad_cameras_file_names_the_file_line_and_value(castle, tmp_path, capsys):
    root, scene = castle
    folder = tmp_path / "mvs"
    _write_mvsnet(scene, folder)
    cam = folder / "cams" / "cam01_cam.txt"
    lines = cam.read_text().splitlines()
    lines[2] = lines[2].replace(lines[2].split()[1], "zero", 1)
    cam.write_text("\n".join(lines) + "\n")
    assert main(["import", "depth-maps", str(folder), "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err
    assert "cam01_cam.txt: line 3: extrinsic = 'zero': not a number" in err
    assert not (tmp_path / "s").exists()
    # a PFM whose header claims more than it holds
    _write_mvsnet(scene, tmp_path / "mvs2")
    (tmp_path / "mvs2" / "depths" / "cam03.pfm").write_bytes(b"Pf\n16000 16000\n-1.0\n" + b"\0" * 64)
    assert main(["import", "depth-maps", str(tmp_path / "mvs2"), "--out", str(tmp_path / "s")]) == 2
    assert "needs 1024000000 bytes of data, the file holds 64" in capsys.readouterr().err


# --- the fusion from COLMAP's depth maps against the fusion from depfusion's own matches


def _fused_median(scene_root, gt_root, store):
    from depfusion.service.fusion import run_fusion
    from depfusion.service.state import read_state
    from depfusion.service.ingest import ingest
    from depfusion.storage.store import open_store
    from depfusion.workers.evaluation import depth_quality
    from depfusion.workers.options import FusionOptions

    ingest(scene_root, store)
    result = run_fusion(store, FusionOptions(num_iterations=2, min_iterations=2), scheduler="sync")
    s = open_store(store)
    q = [depth_quality(read_state(s, 2, c, "depth"), read_state(s, 2, c, "visibility_discontinuity") >= 1,
                       read_gt_depth(gt_root, c)) for c in result.main]
    return float(np.median([x["median"] for x in q])), float(np.mean([x["coverage"] for x in q]))


def test_fusion_of_noisy_colmap_depth_maps_is_at_least_as_accurate_as_of_the_matcher(castle, tmp_path):
    """Depth maps with 0.5 % relative noise per pixel (about what patch-match stereo leaves): the fused
    median relative depth error was 0.29 to 0.30 of the matcher's on this 160x120 castle (seeds 0-2),
    0.41 to 0.44 on relief, and 0.67 to 0.96 at 320x240 (castle, relief); the coverage of the true
    surface 0.89 to 0.96 against 0.72 to 0.89. The bound is the worst of those ratios, rounded up to 1."""
    root, scene = castle
    write_colmap_copies(scene.root, colmap_dense=tmp_path / "noisy", depth_noise=0.005)
    import_colmap_dense(tmp_path / "noisy", tmp_path / "cd")
    matcher, matcher_cover = _fused_median(scene.root, scene.root, tmp_path / "matcher.zarr")
    dense, dense_cover = _fused_median(tmp_path / "cd", scene.root, tmp_path / "cd.zarr")
    assert dense <= 1.0 * matcher, (dense, matcher)
    assert dense_cover >= matcher_cover, (dense_cover, matcher_cover)
