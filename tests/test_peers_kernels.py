"""Kernels and writers used by benchmarks/peers.py: the silhouette check and the COLMAP dense workspace.

(The round trip through pycolmap's own readers is an assertion inside the
benchmark, since pycolmap is an optional extra.)
"""

import numpy as np
import pytest

from depfusion.storage.colmap import quat_to_rotation, read_model_binary
from depfusion.storage.colmap_dense import mat_bytes, read_mat, rotation_to_quat, write_dense_workspace, write_mat
from depfusion.storage.scene import Camera
from depfusion.workers.matching.silhouette import silhouette_consistency


def _camera(cid, C, f=100.0, w=40, h=30):
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    return Camera(cid, f"images/{cid}.png", w, h, K, np.eye(3), np.asarray(C, float))


def test_silhouette_consistency_counts_points_inside_every_seeing_view():
    cam = _camera("a", (0, 0, 0))
    mask = np.zeros((30, 40), bool)
    mask[10:20, 10:30] = True  # object: columns 10..29, rows 10..19
    # points at depth 1 projecting to pixels (x, y) = f * X + c
    pix = np.array([[20, 15], [5, 15], [25, 12], [100, 15]])  # inside, outside, inside, outside the image
    X = np.column_stack([(pix[:, 0] - 19.5) / 100, (pix[:, 1] - 14.5) / 100, np.ones(4)])
    r = silhouette_consistency(X, [(cam.K, cam.R, cam.C)], [mask])
    assert r["seen"] == 3 and r["inside"] == 2
    assert r["share"] == pytest.approx(2 / 3)
    # a second view whose mask is empty everywhere makes every point it sees inconsistent
    cam2 = _camera("b", (0, 0, 0))
    empty = np.zeros((30, 40), bool)
    r2 = silhouette_consistency(X, [(cam.K, cam.R, cam.C), (cam2.K, cam2.R, cam2.C)], [mask, empty])
    assert r2["inside"] == 0 and r2["seen"] == 3 and r2["views_per_point"] == 2.0
    # behind the camera: not seen
    r3 = silhouette_consistency(-X, [(cam.K, cam.R, cam.C)], [mask])
    assert r3["seen"] == 0 and np.isnan(r3["share"])
    with pytest.raises(ValueError, match="masks"):
        silhouette_consistency(X, [(cam.K, cam.R, cam.C)], [])
    with pytest.raises(ValueError, match="vertices"):
        silhouette_consistency(X[:, :2], [(cam.K, cam.R, cam.C)], [mask])


def test_mat_files_are_channel_planar_and_round_trip(tmp_path):
    normals = np.arange(2 * 3 * 3, dtype=np.float32).reshape(2, 3, 3)  # (H=2, W=3, C=3)
    data = mat_bytes(normals)
    assert data.startswith(b"3&2&3&")
    body = np.frombuffer(data[len(b"3&2&3&"):], "<f4")
    assert np.array_equal(body[:6], normals[:, :, 0].ravel())  # the whole first channel comes first
    assert np.array_equal(body[6:12], normals[:, :, 1].ravel())
    write_mat(tmp_path / "n.bin", normals)
    assert np.array_equal(read_mat(tmp_path / "n.bin"), normals)
    depth = np.array([[1.5, 0.0], [2.0, 3.25]], np.float32)
    write_mat(tmp_path / "d.bin", depth)
    assert (tmp_path / "d.bin").read_bytes().startswith(b"2&2&1&")
    assert np.array_equal(read_mat(tmp_path / "d.bin"), depth)
    with pytest.raises(ValueError, match="array"):
        mat_bytes(np.zeros(3))


def test_rotation_to_quat_inverts_colmap_convention():
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = quat_to_rotation(q)
        q2 = rotation_to_quat(R)
        assert q2[0] >= 0
        assert np.allclose(quat_to_rotation(q2), R, atol=1e-12)


def test_dense_workspace_layout_and_sparse_model(tmp_path):
    a, b = _camera("a", (0, 0, 0)), _camera("b", (0.1, 0, 0))
    images = {c: np.full((30, 40, 3), 100, np.uint8) for c in "ab"}
    depth = np.full((30, 40), 2.0, np.float32)
    normal = np.zeros((30, 40, 3), np.float32)
    normal[..., 2] = -1
    points = np.array([[0.0, 0.0, 2.0], [0.05, 0.02, 2.0]])
    ws = write_dense_workspace(tmp_path / "ws", [a, b], images, {"a": depth}, {"a": normal}, points, [[0, 1], [0, 1]])
    assert (ws / "stereo" / "fusion.cfg").read_text() == "a.png\n"
    assert np.array_equal(read_mat(ws / "stereo" / "depth_maps" / "a.png.geometric.bin"), depth)
    assert np.array_equal(read_mat(ws / "stereo" / "normal_maps" / "a.png.geometric.bin"), normal)
    assert not (ws / "stereo" / "depth_maps" / "b.png.geometric.bin").exists()
    model = read_model_binary(ws / "sparse")
    assert len(model.points) == 2
    by_name = {im.name: im for im in model.images.values()}
    assert set(by_name) == {"a.png", "b.png"}
    im_b = by_name["b.png"]
    assert np.allclose(quat_to_rotation(im_b.qvec), np.eye(3))
    assert np.allclose(im_b.tvec, [-0.1, 0, 0])
    cam = model.cameras[im_b.camera_id]
    # K is written unchanged, without COLMAP's +0.5 (its dense stages use integer pixel coordinates)
    assert np.allclose(cam.params, [100, 100, 19.5, 14.5])
    with pytest.raises(ValueError, match="normal_maps"):
        write_dense_workspace(tmp_path / "ws2", [a, b], images, {"a": depth}, {}, points, [[0, 1], [0, 1]])
