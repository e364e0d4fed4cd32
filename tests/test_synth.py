"""Synthetic scenes: ray casting with known answers, exact ground truth, writing, matching end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest

from depfusion.service.cli import main
from depfusion.service.synth import SynthError, make_synthetic
from depfusion.workers.synthetic.scenes import SCENES, scene_spec
from depfusion.storage import images
from depfusion.storage.errors import InputError
from depfusion.storage.mesh import MeshPart, read_ply, write_ply
from depfusion.storage.scene import load_scene, read_matches
from depfusion.storage.synth import OutputExistsError, read_cameras_true, read_gt_depth, read_gt_info
from depfusion.workers import geometry
from depfusion.workers import synthetic as rd

W, H, N = 160, 120, 3


def _K(f, w, h):
    return np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    return {name: make_synthetic(name, root / name, width=W, height=H, num_cameras=N, match=False) for name in SCENES}


# ---------------------------------------------------------------------------
# ray casting: answers known by construction


def test_fronto_parallel_plane_depth_is_exact():
    d = 3.7
    slab = rd.box((-100.0, -100.0, d), (100.0, 100.0, d + 1.0))
    K = _K(50.0, 40, 30)
    depth = rd.depth_map([slab], K, np.eye(3), np.zeros(3), 40, 30)
    assert depth.shape == (30, 40)
    assert np.max(np.abs(depth - d)) < 1e-12


def test_sphere_depth_at_image_centre_and_on_surface():
    centre, r = np.array([0.2, -0.1, 5.0]), 1.0
    K = _K(60.0, 41, 31)
    C = np.zeros(3)
    R = rd.look_at(C, centre)
    depth = rd.depth_map([rd.Sphere(tuple(centre), r)], K, R, C, 41, 31)
    assert depth[15, 20] == pytest.approx(np.linalg.norm(centre) - r, rel=1e-12)
    assert np.all(depth[[0, 0, -1, -1], [0, -1, 0, -1]] == 0)  # corners miss the sphere
    ys, xs = np.nonzero(depth > 0)
    X = geometry.back_project(K, R, C, np.column_stack([xs, ys]), depth[ys, xs])
    assert np.max(np.abs(np.linalg.norm(X - centre, axis=1) - r)) < 1e-9


def test_nearest_hit_wins_and_background_is_zero():
    near = rd.box((-0.5, -0.5, 2.0), (0.5, 0.5, 2.5))
    far = rd.box((-10.0, -10.0, 6.0), (10.0, 0.0, 7.0))  # covers only the upper half (y < 0)
    K = _K(20.0, 21, 21)
    depth = rd.depth_map([far, near], K, np.eye(3), np.zeros(3), 21, 21)
    assert depth[10, 10] == pytest.approx(2.0, abs=1e-12)
    assert depth[2, 2] == pytest.approx(6.0, abs=1e-12)
    assert depth[18, 2] == 0.0


def _surface_residual(prim, X):
    if isinstance(prim, rd.Polyhedron):  # on the boundary of a convex set: max plane residual = 0
        return np.abs(np.max(X @ prim.normals.T - prim.offsets, axis=1))
    if isinstance(prim, rd.Sphere):
        return np.abs(np.linalg.norm(X - np.asarray(prim.centre), axis=1) - prim.radius)
    return np.abs(prim.value(X))


@pytest.mark.parametrize("name", SCENES)
def test_back_projected_depth_lies_on_the_analytic_surface(name):
    spec = scene_spec(name)
    K, R, C = rd.arc_cameras(spec.target, spec.distance, spec.elevation_deg, 3, width=W, height=H)[1]
    dirs = rd.pixel_rays(K, R, W, H).reshape(-1, 3)
    t, idx = rd.cast(spec.primitives, C, dirs)
    depth = rd.depth_map(spec.primitives, K, R, C, W, H)
    assert np.array_equal(depth.ravel() > 0, idx >= 0)
    hit = depth.ravel() > 0
    assert hit.mean() > 0.3
    ys, xs = np.nonzero(depth > 0)
    X = geometry.back_project(K, R, C, np.column_stack([xs, ys]), depth[ys, xs])
    res = np.zeros(len(X))
    for k, prim in enumerate(spec.primitives):
        sel = idx[hit] == k
        res[sel] = _surface_residual(prim, X[sel])
    assert np.max(res / depth[ys, xs]) < 1e-6


def test_implicit_intersection_matches_brute_force():
    spec = scene_spec("vase")
    K, R, C = rd.arc_cameras(spec.target, spec.distance, spec.elevation_deg, 3, width=W, height=H)[0]
    dirs = rd.pixel_rays(K, R, W, H).reshape(-1, 3)
    rng = np.random.default_rng(1)
    pick = rng.choice(len(dirs), 300, replace=False)
    t, idx = rd.cast(spec.primitives, C, dirs[pick])
    ts = np.linspace(0.5, 12.0, 23001)  # step 5e-4, then bisection
    for prim in spec.primitives[1:3]:  # the solid of revolution and the torus handle
        k = spec.primitives.index(prim)
        for j in np.nonzero(idx == k)[0][:40]:
            f = prim.value(C + ts[:, None] * dirs[pick[j]])
            first = np.argmax(f <= 0)
            assert f[first] <= 0
            a, b = ts[first - 1], ts[first]
            for _ in range(50):
                m = 0.5 * (a + b)
                a, b = (m, b) if prim.value((C + m * dirs[pick[j]])[None])[0] > 0 else (a, m)
            assert t[j] == pytest.approx(b, rel=1e-9)


@pytest.mark.parametrize("prim", [
    rd.box((0.0, 0.0, 0.0), (1.0, 2.0, 0.5)),
    rd.gable_roof((0.0, 0.0, 1.0), (1.0, 2.0), 0.4, axis=0),
    rd.gable_roof((0.0, 0.0, 1.0), (1.0, 2.0), 0.4, axis=1),
    rd.pyramid_roof((0.0, 0.0, 1.0), (1.0, 2.0), 0.4),
    rd.Sphere((0.0, 0.0, 0.0), 0.7),
    rd.Torus((0.1, 0.0, 0.3), (0.0, 1.0, 0.0), 0.3, 0.05),
    rd.Revolution((0.0, 0.0), 0.0, 1.4, 0.18, [(0.45, 0.25, 0.30), (1.1, 0.1, -0.06)]),
    rd.HeightField((-1.0, 1.0), (-1.0, 1.0), -0.5, 0.0, [(0.2, -0.1, 0.3, 0.25)], [(3.0, 1.0, 0.5, 0.03)]),
])
def test_mesh_vertices_on_surface_and_chords_within_tolerance(prim):
    tol = 5e-4
    V, F = prim.mesh(tol)
    assert F.min() >= 0 and F.max() < len(V)
    on = _surface_residual(prim, V)
    assert np.max(on) < 1e-9
    # closed and oriented outwards: every directed edge has its opposite, positive volume
    edges = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    directed = set(map(tuple, edges.tolist()))
    assert len(directed) == len(edges) and all((b, a) in directed for a, b in directed)
    volume = np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6
    if isinstance(prim, rd.Sphere):
        assert volume == pytest.approx(4 / 3 * np.pi * prim.radius**3, rel=1e-2)
    assert volume > 0
    # deviation of triangle centroids and edge midpoints from the surface, along the normal
    P = np.concatenate([V[F].mean(axis=1), 0.5 * (V[F[:, 0]] + V[F[:, 1]])])
    if isinstance(prim, rd.HeightField):
        dev = np.abs(P[:, 2] - prim.height(P[:, 0], P[:, 1])) / np.sqrt(1 + prim._slope**2)
        top = (P[:, 2] > prim.z_bottom + 1e-9) & (np.abs(P[:, 0]) < 1 - 1e-9) & (np.abs(P[:, 1]) < 1 - 1e-9)
        dev = dev[top]
    else:
        dev = _surface_residual(prim, P)
    assert np.max(dev) < tol


# ---------------------------------------------------------------------------
# the written scene


def test_scene_loads_and_has_all_ground_truth(scenes):
    for name, scene in scenes.items():
        again = load_scene(scene.root)
        assert len(again.cameras) == N and again.pairs == ()
        assert again.bounds is not None
        true = read_cameras_true(scene.root)
        assert list(true) == [c.id for c in again.cameras]
        for cam in again.cameras:
            np.testing.assert_array_equal(true[cam.id], cam.C)
            depth = read_gt_depth(scene.root, cam.id)
            assert depth.dtype == np.float32 and depth.shape == (H, W)
            ys, xs = np.nonzero(depth > 0)
            X = geometry.back_project(cam.K, cam.R, cam.C, np.column_stack([xs, ys]), depth[ys, xs])
            assert np.all(X >= again.bounds[0] - 1e-4) and np.all(X <= again.bounds[1] + 1e-4)
        assert (scene.root / "gt" / "mesh.ply").is_file()
        assert read_gt_info(scene.root)["name"] == name


def test_camera_rig_is_well_conditioned(scenes):
    for scene in scenes.values():
        cams = scene.cameras
        K = cams[0].K
        assert K[0, 0] == pytest.approx(1.2 * W)
        centre = scene.bounds.mean(axis=0)
        for a, b in zip(cams[:-1], cams[1:]):
            angle = geometry.triangulation_angle(a.C, b.C, centre[None])[0]
            assert 8.0 <= angle <= 15.0


def test_images_are_rgb_and_textured(scenes):
    from scipy.ndimage import uniform_filter, minimum_filter, maximum_filter

    seen_background = False
    for name, scene in scenes.items():
        for cam in scene.cameras:
            img = images.read_image(scene.root / cam.image)
            assert img.dtype == np.uint8 and img.shape == (H, W, 3)
            depth = read_gt_depth(scene.root, cam.id)
            grey = img.astype(float).mean(axis=2)
            var = uniform_filter(grey**2, 5) - uniform_filter(grey, 5) ** 2
            inner = minimum_filter(depth, 5) > 0
            smooth = maximum_filter(depth, 5) - minimum_filter(depth, 5) < 0.1 * depth
            surf = inner & smooth
            assert surf.mean() > 0.2, name
            assert np.median(np.sqrt(np.maximum(var[surf], 0))) > 6.0, name
            bg = maximum_filter(depth, 5) == 0  # away from antialiased silhouettes
            if bg.any():  # uniform black background, only noise
                assert grey[bg].mean() < 3.0 and grey[bg].max() < 20
            seen_background = seen_background or bg.sum() > 100
    assert seen_background


def test_gt_depth_agrees_with_gt_mesh(scenes):
    for name in ("castle", "vase"):
        scene = scenes[name]
        V, F, colours = read_ply(scene.root / "gt" / "mesh.ply")
        assert colours is not None and colours.shape == V.shape
        tol = read_gt_info(scene.root)["mesh_tolerance"]
        cam = scene.cameras[0]
        depth = read_gt_depth(scene.root, cam.id).astype(np.float64)
        ys, xs = np.nonzero(depth > 0)
        pick = np.random.default_rng(0).choice(len(xs), 150, replace=False)
        xs, ys = xs[pick], ys[pick]
        dirs = rd.pixel_rays(cam.K, cam.R, W, H).reshape(H, W, 3)[ys, xs]
        t_mesh, tri = _ray_mesh(cam.C, dirs, V[F])
        assert np.all(tri >= 0)
        diff = np.abs(t_mesh - depth[ys, xs])
        # the chord deviation is bounded along the surface normal: depth error * |cos(incidence)|
        n = np.cross(V[F[tri, 1]] - V[F[tri, 0]], V[F[tri, 2]] - V[F[tri, 0]])
        cos = np.abs(np.einsum("ij,ij->i", n, dirs)) / (np.linalg.norm(n, axis=1) * np.linalg.norm(dirs, axis=1))
        # float32 storage of depth and vertices: ~1e-6 relative
        limit = 1e-5 * depth[ys, xs] if name == "castle" else tol + 1e-5 * depth[ys, xs]
        assert np.mean(diff * cos <= limit) > 0.99, (name, np.sort(diff * cos)[-5:], limit.min())
        assert np.median(diff) < tol


def _ray_mesh(origin, dirs, tris):
    """Nearest ray parameter and triangle of each ray with a triangle soup (Moller-Trumbore)."""
    e1 = tris[:, 1] - tris[:, 0]
    e2 = tris[:, 2] - tris[:, 0]
    s = origin - tris[:, 0]
    q = np.cross(s, e1)
    out = np.full(len(dirs), np.inf)
    which = np.full(len(dirs), -1)
    for i, d in enumerate(dirs):
        p = np.cross(d, e2)
        det = np.einsum("ij,ij->i", e1, p)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            u = np.einsum("ij,ij->i", s, p) * inv
            v = (q @ d) * inv
            t = np.einsum("ij,ij->i", e2, q) * inv
        ok = (u >= -1e-9) & (v >= -1e-9) & (u + v <= 1 + 1e-9) & (t > 0) & np.isfinite(t)
        if ok.any():
            k = np.nonzero(ok)[0]
            which[i] = k[np.argmin(t[k])]
            out[i] = t[which[i]]
    return out, which


def test_same_seed_same_scene_other_seed_other_texture(tmp_path, scenes):
    a = make_synthetic("relief", tmp_path / "a", width=W, height=H, num_cameras=N, match=False)
    b = make_synthetic("relief", tmp_path / "b", seed=1, width=W, height=H, num_cameras=N, match=False)
    for cam in a.cameras:
        ref = scenes["relief"].root
        assert (a.root / cam.image).read_bytes() == (ref / cam.image).read_bytes()
        np.testing.assert_array_equal(read_gt_depth(a.root, cam.id), read_gt_depth(ref, cam.id))
        assert (b.root / cam.image).read_bytes() != (ref / cam.image).read_bytes()


def test_perturb_centres_moves_written_centres_only(tmp_path, scenes):
    frac = 0.03
    scene = make_synthetic("castle", tmp_path / "p", perturb_centres=frac, width=W, height=H, num_cameras=N,
                           match=False)
    info = read_gt_info(scene.root)
    depths = np.concatenate([read_gt_depth(scene.root, c.id).ravel() for c in scene.cameras])
    assert info["mean_depth"] == pytest.approx(float(depths[depths > 0].astype(np.float64).mean()), rel=1e-5)
    true = read_cameras_true(scene.root)
    unperturbed = scenes["castle"]
    moves = []
    for cam, ref in zip(scene.cameras, unperturbed.cameras):
        np.testing.assert_array_equal(true[cam.id], ref.C)
        np.testing.assert_array_equal(cam.R, ref.R)
        moves.append(cam.C - ref.C)
    lengths = np.linalg.norm(moves, axis=1)
    np.testing.assert_allclose(lengths, frac * info["mean_depth"], rtol=1e-9)
    assert np.linalg.matrix_rank(np.array(moves)) >= 2  # independent directions


def test_refuses_non_empty_out_and_overwrites_on_request(tmp_path):
    out = tmp_path / "busy"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    with pytest.raises(OutputExistsError) as info:
        make_synthetic("castle", out, width=32, height=24, num_cameras=2, match=False)
    assert str(out) in str(info.value)
    assert (out / "keep.txt").is_file()
    with pytest.raises(OutputExistsError, match="refusing to replace"):  # overwrite replaces a scene only
        make_synthetic("castle", out, width=32, height=24, num_cameras=2, match=False, overwrite=True)
    assert (out / "keep.txt").is_file()
    (out / "keep.txt").unlink()
    make_synthetic("castle", out, width=32, height=24, num_cameras=2, match=False)
    scene = make_synthetic("castle", out, width=32, height=24, num_cameras=2, match=False, overwrite=True)
    assert len(scene.cameras) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["busy"]


def test_failure_leaves_nothing_behind(tmp_path, monkeypatch):
    import depfusion.service.match
    def boom(*args, **kwargs):
        raise RuntimeError("matcher failed")

    monkeypatch.setattr(depfusion.service.match, "match_scene", boom)
    with pytest.raises(RuntimeError, match="matcher failed"):
        make_synthetic("castle", tmp_path / "s", width=32, height=24, num_cameras=2)
    assert list(tmp_path.iterdir()) == []


def test_bad_arguments_name_the_value(tmp_path):
    with pytest.raises(SynthError, match="'pyramid'"):
        make_synthetic("pyramid", tmp_path / "x", match=False)
    with pytest.raises(InputError, match="perturb_centres"):
        make_synthetic("castle", tmp_path / "x", perturb_centres=1.5, match=False)
    with pytest.raises(InputError, match="num_cameras"):
        make_synthetic("castle", tmp_path / "x", num_cameras=1, match=False)
    assert main(["synth", "pyramid", "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()


def test_focal_factor_is_checked_and_names_the_value(tmp_path):
    for bad in (0.0, -1.2, 0.05, 11.0, float("nan"), True, "0.7"):
        with pytest.raises(SynthError, match=r"focal_factor = .*must be a number in \[0.1, 10\]"):
            make_synthetic("castle", tmp_path / "f", width=64, height=48, num_cameras=2, match=False,
                           focal_factor=bad)
    assert not (tmp_path / "f").exists()


def test_smaller_focal_factor_shrinks_the_object_in_the_frame(tmp_path):
    w, h = 64, 48
    kw = dict(width=w, height=h, num_cameras=2, match=False, threads=1)
    default = make_synthetic("castle", tmp_path / "d", **kw)
    same = make_synthetic("castle", tmp_path / "s", focal_factor=1.2, **kw)  # arc_cameras' default
    wide = make_synthetic("castle", tmp_path / "w", focal_factor=0.6, **kw)
    for cd, cs, cw in zip(default.cameras, same.cameras, wide.cameras):
        assert cd.K[0, 0] == pytest.approx(1.2 * w) and cw.K[0, 0] == pytest.approx(0.6 * w)
        np.testing.assert_array_equal(cd.K, cs.K)
        np.testing.assert_array_equal(cd.C, cw.C)  # the same rig, only the focal length differs
        np.testing.assert_array_equal(images.read_image(default.root / cd.image), images.read_image(same.root / cs.image))
        nd = int(np.count_nonzero(read_gt_depth(default.root, cd.id) > 0))
        nw = int(np.count_nonzero(read_gt_depth(wide.root, cw.id) > 0))
        # at half the focal length every point projects to half its distance from the principal point: the
        # castle and its ground box (cut by the default frame, ~70% of it) cover about half as many pixels
        # (1107 of 2162 here), the rest is black background
        assert 0 < nw < 0.6 * nd
        assert nd > 0.5 * w * h


def test_ply_round_trip(tmp_path):
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.5]])
    F = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    C = np.arange(12, dtype=np.uint8).reshape(4, 3)
    write_ply(tmp_path / "m.ply", [MeshPart("gt", 0, V, F, C)])
    V2, F2, C2 = read_ply(tmp_path / "m.ply")
    np.testing.assert_array_equal(V2, V)
    np.testing.assert_array_equal(F2, F)
    np.testing.assert_array_equal(C2, C)
    with pytest.raises(ValueError, match="faces"):
        MeshPart("gt", 0, V, F + 4, C)


def test_end_to_end_matches_triangulate_on_the_true_surface(tmp_path):
    scene = make_synthetic("castle", tmp_path / "m", width=240, height=180, num_cameras=3)
    assert len(scene.pairs) >= 2
    doc = json.loads((scene.root / "scene.json").read_text())
    assert len(doc["pairs"]) == len(scene.pairs)
    for pair in scene.pairs:
        a, b = scene.camera(pair.cameras[0]), scene.camera(pair.cameras[1])
        xi, xj = read_matches(scene.root, pair)
        assert len(xi) > 5000
        X = geometry.triangulate(geometry.projection_matrix(a.K, a.R, a.C), geometry.projection_matrix(b.K, b.R, b.C), xi, xj)
        _, z = geometry.project(a.K, a.R, a.C, X)
        gt = read_gt_depth(scene.root, a.id)
        px = np.rint(xi).astype(int)
        g = gt[px[:, 1], px[:, 0]].astype(np.float64)
        on = g > 0
        assert on.mean() > 0.98  # the black background is not matched
        err = np.abs(z[on] - g[on]) / g[on]
        assert np.median(err) < 0.01
