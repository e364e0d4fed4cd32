"""Visualisation kernels, thesis 3.8: redundancy, back-projection, triangulation, texturing."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import look_at
from depfusion.workers import geometry, mesh


def _K(f=100.0, w=40, h=30):
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])


def _faces_set(faces):
    return {tuple(int(i) for i in f) for f in faces}


def _plane_depth(K, R, C, shape, normal, offset):
    """Depth map of the plane n.X = offset seen by camera (K, R, C), by ray intersection."""
    H, W = shape
    yy, xx = np.mgrid[0:H, 0:W]
    pix = np.stack([xx.ravel(), yy.ravel()], axis=1).astype(float)
    rays = geometry.back_project(K, R, C, pix, np.ones(len(pix))) - C  # point at depth 1, minus centre
    lam = (offset - normal @ C) / (rays @ normal)
    return lam.reshape(H, W)


# --- grid size, eq. (3.29) -----------------------------------------------------------------


def test_grid_size_and_focal_length():
    K = np.array([[100.0, 0, 5], [0, 300.0, 5], [0, 0, 1]])
    assert mesh.focal_length(K) == 200.0
    g = mesh.grid_size(np.array([[2.0, 4.0], [0.0, np.nan]]), 200.0)
    np.testing.assert_allclose(g[0], [0.01, 0.02])
    assert np.isnan(g[1]).all()  # no surface: no grid size
    with pytest.raises(ValueError, match="focal"):
        mesh.grid_size(1.0, 0.0)
    with pytest.raises(ValueError, match="K"):
        mesh.focal_length(np.eye(2))


# --- triangulation, 3.8.3 / Figure 3.15 ------------------------------------------------------
# 2x2 patch: pixel indices l1 = 0 (top-left), l2 = 1 (top-right), l3 = 2 (bottom-left), l4 = 3.


def test_scheme_a_splits_along_l1_l4_when_that_diagonal_is_flatter():
    depth = np.array([[1.0, 2.0], [3.0, 1.1]])  # |l1-l4| = 0.1 < |l2-l3| = 1
    faces = mesh.triangulate_grid(depth, np.ones((2, 2), bool))
    assert _faces_set(faces) == {(0, 2, 3), (0, 3, 1)}


def test_scheme_b_splits_along_l2_l3_otherwise():
    depth = np.array([[1.0, 2.0], [2.1, 5.0]])  # |l1-l4| = 4 > |l2-l3| = 0.1
    faces = mesh.triangulate_grid(depth, np.ones((2, 2), bool))
    assert _faces_set(faces) == {(0, 2, 1), (1, 2, 3)}
    # equal differences: not "<", so scheme b)
    flat = mesh.triangulate_grid(np.ones((2, 2)), np.ones((2, 2), bool))
    assert _faces_set(flat) == {(0, 2, 1), (1, 2, 3)}


@pytest.mark.parametrize(
    "missing, triangle",
    [(0, (1, 2, 3)), (1, (0, 2, 3)), (2, (0, 3, 1)), (3, (0, 2, 1))],
)
def test_one_missing_corner_gives_the_triangle_of_the_other_three(missing, triangle):
    visible = np.ones(4, bool)
    visible[missing] = False
    faces = mesh.triangulate_grid(np.array([[1.0, 2.0], [3.0, 4.0]]), visible.reshape(2, 2))
    assert faces.shape == (1, 3) and tuple(faces[0]) == triangle


def test_two_or_more_missing_corners_give_nothing():
    depth = np.ones((2, 2))
    for visible in ([[1, 1], [0, 0]], [[1, 0], [0, 1]], [[0, 0], [0, 1]], [[0, 0], [0, 0]]):
        assert mesh.triangulate_grid(depth, np.array(visible)).shape == (0, 3)
    # invalid depths are not vertices either, even if marked visible
    depth = np.array([[1.0, np.nan], [0.0, 1.0]])
    assert mesh.triangulate_grid(depth, np.ones((2, 2), bool)).shape == (0, 3)


def test_discontinuity_pixel_excludes_its_triangles():
    depth = np.ones((3, 3))
    visible = np.ones((3, 3), bool)
    assert len(mesh.triangulate_grid(depth, visible)) == 8
    disc = np.zeros((3, 3), bool)
    disc[1, 1] = True  # pixel 4, a corner of all four squares
    faces = mesh.triangulate_grid(depth, visible, discontinuity=disc)
    # each square keeps the one triangle of its other three corners, in its winding
    assert _faces_set(faces) == {(0, 3, 1), (1, 5, 2), (3, 6, 7), (5, 7, 8)}


def test_max_depth_jump_drops_triangles_across_a_step():
    depth = np.array([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [5.0, 5.0, 5.0]])
    visible = np.ones((3, 3), bool)
    assert len(mesh.triangulate_grid(depth, visible)) == 8
    faces = mesh.triangulate_grid(depth, visible, max_depth_jump=0.1)
    assert len(faces) == 4 and faces.max() <= 5  # only the flat top row of squares
    assert len(mesh.triangulate_grid(depth, visible, max_depth_jump=0.0)) == 8  # 0 = off
    with pytest.raises(ValueError, match="max_depth_jump"):
        mesh.triangulate_grid(depth, visible, max_depth_jump=-1.0)


def test_triangulation_is_a_consistently_oriented_manifold():
    rng = np.random.default_rng(1)
    depth = rng.uniform(1.0, 2.0, (30, 40))
    visible = rng.random((30, 40)) > 0.15
    faces = mesh.triangulate_grid(depth, visible)
    assert faces.dtype == np.int64 and faces.ndim == 2 and faces.shape[1] == 3
    assert np.all(visible.reshape(-1)[faces])  # only visible vertices
    # consistent winding: no directed edge twice; every edge in at most two triangles
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    assert len(np.unique(directed, axis=0)) == len(directed)
    undirected, counts = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)
    assert counts.max() <= 2
    # corners of a triangle are grid neighbours (within one square)
    x, y = faces % 40, faces // 40
    assert np.ptp(x, axis=1).max() == 1 and np.ptp(y, axis=1).max() == 1


def test_normals_face_the_camera():
    K = _K()
    C = np.array([0.3, -0.2, -3.0])
    R = look_at(C, (0.1, 0.0, 0.0))
    for normal in (np.array([0.0, 0.0, 1.0]), np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])):
        depth = _plane_depth(K, R, C, (30, 40), normal, 0.0)
        image = np.zeros((30, 40, 3), np.uint8)
        vertices, faces, _ = mesh.camera_mesh(K, R, C, depth, np.ones((30, 40), bool), image)
        assert len(faces) == 2 * 29 * 39
        a, b, c = (vertices[faces[:, k]] for k in range(3))
        n = np.cross(b - a, c - a)
        to_camera = C - (a + b + c) / 3
        assert np.all(np.sum(n * to_camera, axis=1) > 0)
    # and fronto-parallel in the camera frame: normal = -z_camera
    depth = np.full((30, 40), 2.5)
    vertices, faces, _ = mesh.camera_mesh(K, R, C, depth, np.ones((30, 40), bool), image)
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    np.testing.assert_allclose(n, np.tile(-R[2], (len(n), 1)), atol=1e-9)


# --- back-projection 3.8.2, texturing 3.8.4, camera mesh ----------------------------------


def test_back_projection_round_trip():
    rng = np.random.default_rng(2)
    K = _K()
    C = np.array([1.0, 0.5, -4.0])
    R = look_at(C, (0, 0, 0))
    depth = rng.uniform(2.0, 6.0, (30, 40)).astype(np.float32)
    visible = rng.integers(0, 3, (30, 40), dtype=np.uint8)  # a visibility map: > 0 is surface
    points, index = mesh.back_project_depth_map(K, R, C, depth, visible)
    np.testing.assert_array_equal(index, np.flatnonzero(visible > 0))
    pixels, lam = geometry.project(K, R, C, points)
    np.testing.assert_allclose(pixels[:, 0], index % 40, atol=1e-9)
    np.testing.assert_allclose(pixels[:, 1], index // 40, atol=1e-9)
    np.testing.assert_allclose(lam, depth.reshape(-1)[index], rtol=1e-12)


def test_colours_come_from_the_pixel_of_origin():
    H, W = 5, 7
    yy, xx = np.mgrid[0:H, 0:W]
    image = np.stack([xx, yy, xx + 10 * yy], axis=-1).astype(np.uint8)
    index = np.array([0, 6, 7, 34])
    np.testing.assert_array_equal(
        mesh.colours_from_image(image, index), [[0, 0, 0], [6, 0, 6], [0, 1, 10], [6, 4, 46]]
    )
    with pytest.raises(ValueError, match="pixel_index"):
        mesh.colours_from_image(image, np.array([35]))
    with pytest.raises(ValueError, match="image"):
        mesh.colours_from_image(image.astype(float), index)


def test_camera_mesh_reindexes_faces_into_compact_vertices():
    K = _K(w=6, h=5)
    R, C = np.eye(3), np.zeros(3)
    depth = np.full((5, 6), 2.0)
    visible = np.zeros((5, 6), bool)
    visible[1:3, 1:4] = True  # a 2x3 block: 2 squares, 4 triangles
    visible[4, 5] = True  # isolated pixel
    rng = np.random.default_rng(3)
    image = rng.integers(0, 256, (5, 6, 3), dtype=np.uint8)
    vertices, faces, colours = mesh.camera_mesh(K, R, C, depth, visible, image)
    assert vertices.shape == (6, 3) and colours.shape == (6, 3) and faces.shape == (4, 3)
    pix_faces = mesh.triangulate_grid(depth, visible)
    pts, index = mesh.back_project_depth_map(K, R, C, depth, visible)
    lookup = dict(zip(index.tolist(), range(len(index))))
    np.testing.assert_allclose(vertices[faces], pts[np.vectorize(lookup.get)(pix_faces)])
    np.testing.assert_array_equal(colours, image.reshape(-1, 3)[np.flatnonzero(visible)[:-1]])
    v2, f2, c2 = mesh.camera_mesh(K, R, C, depth, visible, image, keep_isolated=True)
    assert len(v2) == 7 and len(c2) == 7 and np.array_equal(f2, faces)
    with pytest.raises(ValueError, match="image"):
        mesh.camera_mesh(K, R, C, depth, visible, image[:4])


# --- redundancy removal, 3.8.1 -----------------------------------------------------------------


def _two_view_redundancy(C_a, C_b, shape=(30, 40)):
    """Cameras number 0 (at C_a) and 1 (at C_b) look at the plane z = 0; all their data is v = 2.

    The correspondences of each camera are its back-projected pixels that the other camera
    sees, with g_jq from their depth in the other camera. Returns, per camera, the
    (visibility after steps 1-3, ratio, best competitor) and the mask of its shared pixels.
    """
    H, W = shape
    K = _K(w=W, h=H)
    f = mesh.focal_length(K)
    cams = []
    for C in (np.asarray(C_a, float), np.asarray(C_b, float)):
        R = look_at(C, (0.0, 0.0, 0.0))
        cams.append((R, C, _plane_depth(K, R, C, shape, np.array([0.0, 0.0, 1.0]), 0.0)))
    results, shared = [], []
    for i, j in ((0, 1), (1, 0)):
        R_i, C_i, depth_i = cams[i]
        R_j, C_j, _ = cams[j]
        X, p = mesh.back_project_depth_map(K, R_i, C_i, depth_i, np.ones(shape, bool))
        x, lam_j = geometry.project(K, R_j, C_j, X)
        q = np.round(x)
        inside = (q[:, 0] >= 0) & (q[:, 0] < W) & (q[:, 1] >= 0) & (q[:, 1] < H) & (lam_j > 0)
        p, g_j = p[inside], mesh.grid_size(lam_j[inside], f)
        ratio, best = mesh.redundancy_ratio(depth_i, f, p, g_j, np.full(len(p), j))
        visibility = mesh.remove_redundancy(np.full(shape, 2, np.uint8), ratio, i, best)
        results.append((visibility, ratio, best))
        mask = np.zeros(H * W, bool)
        mask[p] = True
        shared.append(mask.reshape(shape))
    return results, shared


def test_nearer_camera_keeps_the_data_in_the_shared_region():
    (res_a, res_b), (shared_a, shared_b) = _two_view_redundancy((0.2, 0.0, -2.0), (-0.3, 0.1, -4.0))
    vis_a, ratio_a, best_a = res_a
    vis_b, ratio_b, best_b = res_b
    # a is twice as near: twice the resolution (r > 1 means "this camera represents it")
    assert np.nanmin(ratio_a) > 1.5 and np.nanmax(ratio_b) < 0.7
    assert np.all(best_a[shared_a] == 1) and np.all(best_b[shared_b] == 0)
    assert np.all(vis_a == 2)  # the near camera keeps everything
    assert shared_b.sum() > 100 and np.all(vis_b[shared_b] == 1)  # far camera: shared data removed
    assert (~shared_b).sum() > 100 and np.all(vis_b[~shared_b] == 2)  # what only it sees stays


def test_similar_resolution_higher_camera_number_keeps_the_data():
    (res_a, res_b), (shared_a, shared_b) = _two_view_redundancy((0.4, 0.0, -3.0), (-0.4, 0.0, -3.0))
    vis_a, ratio_a, _ = res_a
    vis_b, ratio_b, _ = res_b
    assert np.nanmin(ratio_a) > 0.9 and np.nanmax(ratio_a) < 1.1
    assert shared_a.sum() > 100 and np.all(vis_a[shared_a] == 1)  # camera 0 yields
    assert np.all(vis_b == 2)  # camera 1 (the higher number) keeps its data


def test_redundancy_ratio_takes_the_best_competitor_per_pixel():
    depth = np.full((2, 3), 2.0)  # g_i = 0.02 with f = 100
    p = np.array([4, 4, 4, 1])
    g = np.array([0.03, 0.01, 0.01, 0.02])
    cam = np.array([5, 2, 3, 7])
    ratio, best = mesh.redundancy_ratio(depth, 100.0, p, g, cam)
    assert ratio[1, 1] == pytest.approx(0.5) and best[1, 1] == 3  # smallest g; tie -> higher number
    assert ratio[0, 1] == pytest.approx(1.0) and best[0, 1] == 7
    assert np.isnan(ratio[0, 0]) and best[0, 0] == -1
    vis = np.array([[2, 2, 1], [0, 2, 2]], np.uint8)
    out = mesh.remove_redundancy(vis, ratio, 4, best)
    np.testing.assert_array_equal(out, [[2, 1, 1], [0, 1, 2]])  # (0,1): tie, 4 < 7; (1,1): r < 0.9
    np.testing.assert_array_equal(mesh.remove_redundancy(vis, ratio, 8, best), [[2, 2, 1], [0, 1, 2]])
    assert vis[0, 1] == 2  # input untouched


def test_redundancy_argument_errors_name_the_argument():
    depth = np.ones((2, 2))
    with pytest.raises(ValueError, match="pixel_index"):
        mesh.redundancy_ratio(depth, 1.0, np.array([4]), np.array([1.0]), np.array([1]))
    with pytest.raises(ValueError, match="other_grid"):
        mesh.redundancy_ratio(depth, 1.0, np.array([0]), np.array([1.0, 2.0]), np.array([1]))
    with pytest.raises(ValueError, match="ratio"):
        mesh.remove_redundancy(np.ones((2, 2), np.uint8), np.ones((3, 2)), 0, np.ones((2, 2), int))
    with pytest.raises(ValueError, match="redundancy_low"):
        mesh.remove_redundancy(
            np.ones((2, 2), np.uint8), np.ones((2, 2)), 0, np.ones((2, 2), int), redundancy_low=1.2
        )
    with pytest.raises(ValueError, match="visible"):
        mesh.triangulate_grid(depth, np.ones((3, 3), bool))


# --- data fill (ours, after 3.8.2) and overlap seams (ours, after 3.8.1) -------------------
def test_data_fill_adds_hidden_data_pixels_and_replaces_far_off_vertices():
    depth = np.full((3, 4), 10.0)
    depth[1, 1] = 0.0  # hidden (e.g. a discontinuity line pixel): no fused depth
    mask = depth > 0
    data = np.zeros((3, 4))
    data[1, 1] = 10.02  # hidden pixel with correspondences -> filled
    data[0, 0] = 10.2  # vertex 2% off its data -> replaced at tolerance 1%
    data[0, 1] = 10.05  # 0.5% off -> kept at tolerance 1%
    data[2, 3] = 11.0  # would be replaced, but fill only, tolerance 0 -> kept
    fill = np.ones((3, 4), bool)
    out, m, filled, replaced = mesh.data_fill(depth, mask, data, fill=fill, replace_tolerance=0.01)
    assert m.all()
    assert np.argwhere(filled).tolist() == [[1, 1]] and out[1, 1] == pytest.approx(10.02)
    assert sorted(np.argwhere(replaced).tolist()) == [[0, 0], [2, 3]]
    assert out[0, 0] == pytest.approx(10.2) and out[0, 1] == 10.0 and out[2, 3] == pytest.approx(11.0)
    assert depth[1, 1] == 0.0  # input untouched
    # without fill and with tolerance 0: the thesis' vertices exactly
    out, m, filled, replaced = mesh.data_fill(depth, mask, data, fill=None, replace_tolerance=0)
    assert np.array_equal(m, mask) and not filled.any() and not replaced.any() and np.array_equal(out, depth)
    # fill restricted: a pixel outside ``fill`` stays out
    out, m, filled, _ = mesh.data_fill(depth, mask, data, fill=np.zeros((3, 4), bool))
    assert not m[1, 1] and not filled.any()


def test_data_fill_argument_errors_name_the_argument():
    d = np.ones((2, 2))
    with pytest.raises(ValueError, match="mask"):
        mesh.data_fill(d, np.ones((3, 2), bool), d)
    with pytest.raises(ValueError, match="data_depth"):
        mesh.data_fill(d, d > 0, np.ones(4))
    with pytest.raises(ValueError, match="replace_tolerance"):
        mesh.data_fill(d, d > 0, d, replace_tolerance=-1)


def test_keep_overlap_restores_a_seam_next_to_the_kept_surface():
    before = np.array([[2, 2, 1, 2, 2, 0]] * 2, np.uint8)
    after = np.array([[2, 2, 0, 0, 0, 0]] * 2, np.uint8)  # columns 2.. given to another camera
    out = mesh.keep_overlap(before, after, radius_px=2)
    # columns 2, 3 are within 2 px of the kept columns 0, 1 and get their old label; 4 is too far; 5 was hidden
    assert out[0].tolist() == [2, 2, 1, 2, 0, 0] and np.array_equal(out[0], out[1])
    assert np.array_equal(mesh.keep_overlap(before, after, radius_px=0), after)
    with pytest.raises(ValueError, match="radius_px"):
        mesh.keep_overlap(before, after, radius_px=-1)
    with pytest.raises(ValueError, match="after"):
        mesh.keep_overlap(before, after[:, :3])


def test_max_depth_jump_drops_only_the_triangles_across_the_jump():
    depth = np.array([[10.0, 10.0, 12.0], [10.0, 10.0, 12.0]])  # a 20% jump between columns 1 and 2
    faces = mesh.triangulate_grid(depth, depth > 0)
    assert len(faces) == 4
    kept = mesh.triangulate_grid(depth, depth > 0, max_depth_jump=0.02)
    assert len(kept) == 2 and set(np.unique(kept)) == {0, 1, 3, 4}
