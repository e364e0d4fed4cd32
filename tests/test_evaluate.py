"""``depfusion evaluate``: surface scores with answers known by construction, readers, CLI, end to end."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from depfusion.service.cli import main
from depfusion.service.evaluate import evaluate, format_table
from depfusion.storage.mesh import MeshPart, write_ply
from depfusion.storage.results import ResultFileError, read_glb, read_result_mesh
from depfusion.workers import evaluation as ev
from depfusion.workers import geometry

SQUARE_F = np.array([[0, 1, 2], [0, 2, 3]])


def square(x0=0.0, x1=1.0, y0=0.0, y1=1.0, z=0.0):
    return np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], float), SQUARE_F.copy()


def ply(path, vertices, faces):
    vertices = np.asarray(vertices, float)
    write_ply(path, [MeshPart("m", 0, vertices, faces, np.zeros((len(vertices), 3), np.uint8))], double=True)
    return path


def exact_scores(result, gt, taus, *, spacing=0.01, mask_fn=None):
    """The service's recipe on in-memory meshes: samples, exact distances, scores."""
    (rv, rf), (gv, gf) = result, gt
    r, r_id = ev.sample_surface(rv, rf, spacing=spacing, seed=1, return_faces=True)
    g, g_id = ev.sample_surface(gv, gf, spacing=spacing, seed=2, return_faces=True)
    d_rg = ev.surface_distances(r, g, reference_faces=g_id, vertices=gv, faces=gf)
    d_gr = ev.surface_distances(g, r, reference_faces=r_id, vertices=rv, faces=rf)
    mask = None if mask_fn is None else mask_fn(g)
    return ev.surface_scores(r, g, taus, gt_seen_mask=mask, distances=(d_rg, d_gr)), d_rg, d_gr, g


# ---------------------------------------------------------------------------
# kernels


def test_sample_surface_is_area_uniform_and_deterministic():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [3, 0, 1], [3, 3, 1], [0, 3, 1.0]])  # areas 0.5 and 4.5
    f = np.array([[0, 1, 2], [3, 4, 5]])
    p, fid = ev.sample_surface(v, f, spacing=0.05, seed=3, return_faces=True)
    assert len(p) == pytest.approx(5.0 / 0.05**2, abs=1)  # systematic rounding: total within 1
    counts = np.bincount(fid, minlength=2)
    assert abs(counts[0] - 200) <= 1 and abs(counts[1] - 1800) <= 1  # floor or ceil of each share
    small = p[fid == 0]
    assert np.all(small[:, 0] >= -1e-12) and np.all(small[:, 1] >= -1e-12) and np.all(small.sum(1) <= 1 + 1e-12)
    assert np.allclose(small[:, 2], 0) and np.allclose(p[fid == 1, 2], 1)
    # uniform in the triangle: the mean is the centroid (std of the mean ~ 0.24 / sqrt(200) = 0.017)
    assert np.allclose(small[:, :2].mean(0), [1 / 3, 1 / 3], atol=0.06)
    again = ev.sample_surface(v, f, spacing=0.05, seed=3)
    assert np.array_equal(p, again)
    assert not np.array_equal(p[:10], ev.sample_surface(v, f, spacing=0.05, seed=4)[:10])
    with pytest.raises(ValueError, match="spacing"):
        ev.sample_surface(v, f, spacing=0)


def test_point_triangle_distance_by_hand_and_against_brute_force():
    a, b, c = np.array([[0.0, 0, 0]]), np.array([[1.0, 0, 0]]), np.array([[0.0, 1, 0]])
    cases = {(0.2, 0.2, 0.5): 0.5, (-1, -1, 0): np.sqrt(2), (2, 0, 0): 1.0, (0.5, -2, 1): np.sqrt(5),
             (1, 1, 0): np.sqrt(0.5)}
    for p, d in cases.items():
        assert ev.point_triangle_distance(np.array([p], float), a, b, c)[0] == pytest.approx(d, abs=1e-12)
    rng = np.random.default_rng(0)
    A, B, C = rng.normal(size=(3, 300, 3))
    P = rng.normal(size=(300, 3)) * 2
    d = ev.point_triangle_distance(P, A, B, C)
    u = np.linspace(0, 1, 121)
    U, V = np.meshgrid(u, u)
    keep = U + V <= 1
    U, V = U[keep], V[keep]
    for i in range(0, 300, 7):
        dense = A[i] + np.outer(U, B[i] - A[i]) + np.outer(V, C[i] - A[i])
        brute = np.linalg.norm(dense - P[i], axis=1).min()
        assert d[i] <= brute + 1e-12 and d[i] >= brute - 0.02  # the grid is 1/120 of an edge


def test_surface_distances_are_exact_on_a_bumpy_mesh():
    n = 12
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    z = 0.1 * np.sin(6 * x) * np.cos(5 * y)
    v = np.stack([x.ravel(), y.ravel(), z.ravel()], 1)
    i = np.arange(n * n).reshape(n, n)
    q = np.stack([i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, 1:].ravel(), i[1:, :-1].ravel()], 1)
    f = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    s, sid = ev.sample_surface(v, f, spacing=0.02, return_faces=True)
    rng = np.random.default_rng(5)
    p = np.column_stack([rng.uniform(-0.1, 1.1, (400, 2)), rng.uniform(-0.2, 0.2, 400)])
    d = ev.surface_distances(p, s, reference_faces=sid, vertices=v, faces=f)
    brute = np.min([ev.point_triangle_distance(p, *(np.broadcast_to(v[f[k, j]], p.shape) for j in range(3)))
                    for k in range(len(f))], axis=0)
    assert np.allclose(d, brute, atol=1e-12)
    near = ev.surface_distances(p, s)  # nearest sample only: an upper bound
    assert np.all(near >= brute - 1e-12) and near.mean() > d.mean()
    capped = ev.surface_distances(p, s, reference_faces=sid, vertices=v, faces=f, max_distance=0.05)
    far = near > 0.05
    assert np.all(np.isinf(capped[far])) and np.allclose(capped[~far], d[~far])


def test_plane_offset_by_d_has_accuracy_d_and_a_precision_step():
    d = 0.02
    scores, d_rg, d_gr, _ = exact_scores(square(z=d), square(), [0.015, 0.025])
    assert np.allclose(d_rg, d, atol=1e-12) and np.allclose(d_gr, d, atol=1e-12)
    assert scores["accuracy_mean"] == pytest.approx(d, abs=1e-12)
    assert scores["accuracy_median"] == pytest.approx(d, abs=1e-12)
    assert scores["accuracy_p90"] == pytest.approx(d, abs=1e-12)
    assert scores["precision"] == [0.0, 1.0] and scores["recall"] == [0.0, 1.0]
    assert scores["fscore"] == [0.0, 1.0]


def test_half_square_recalls_half_plus_tau():
    """Result = the left half of the true unit square: every result point is exact (P = 1); the true
    points within tau are those with x < 0.5 + tau. With 10,000 samples the share's std is 0.005;
    the tolerance 0.02 is 4 std."""
    tau = 0.01
    scores, d_rg, _, g = exact_scores(square(x1=0.5), square(), [tau], spacing=0.01)
    assert scores["precision"] == [1.0] and scores["accuracy_mean"] == pytest.approx(0.0, abs=1e-12)
    assert scores["gt_samples"] == pytest.approx(10_000, abs=1)
    assert scores["recall"][0] == pytest.approx(0.5 + tau, abs=0.02)
    assert scores["recall"][0] == pytest.approx(np.mean(g[:, 0] < 0.5 + tau), abs=1e-12)  # exact per sample
    R = scores["recall"][0]
    assert scores["fscore"][0] == pytest.approx(2 * R / (1 + R))
    # true-to-result distances: 0 on the left half, x - 0.5 (uniform on [0, 0.5]) on the right half
    assert scores["completeness_mean"] == pytest.approx(0.125, abs=0.01)
    assert scores["completeness_p90"] == pytest.approx(0.4, abs=0.02)


def test_fscore_formula_and_seen_mask_by_hand():
    d_rg = [0.0, 0.0, 1.0, 1.0]  # precision 0.5 at tau 0.5
    d_gr = [0.0, 1.0, 1.0, 1.0]  # recall 0.25 over all
    s = ev.scores_from_distances(d_rg, d_gr, [0.5, 2.0])
    assert s["precision"] == [0.5, 1.0] and s["recall"] == [0.25, 1.0]
    assert s["fscore"][0] == pytest.approx(2 * 0.5 * 0.25 / 0.75) and s["fscore"][1] == 1.0
    assert s["completeness"] == s["recall"]
    m = ev.scores_from_distances(d_rg, d_gr, [0.5], gt_seen_mask=[True, True, False, False])
    assert m["recall"] == [0.5] and m["gt_seen_samples"] == 2 and m["fscore"] == [0.5]
    none = ev.scores_from_distances([], d_gr, [0.5])
    assert none["precision"] == [0.0] and none["fscore"] == [0.0] and np.isnan(none["accuracy_mean"])
    with pytest.raises(ValueError, match="taus"):
        ev.scores_from_distances(d_rg, d_gr, [0.0])
    with pytest.raises(ValueError, match="gt_seen_mask"):
        ev.scores_from_distances(d_rg, d_gr, [0.5], gt_seen_mask=[True])


def _camera(width=64, height=48):
    K = np.array([[50.0, 0, (width - 1) / 2], [0, 50.0, (height - 1) / 2], [0, 0, 1]])
    return K, np.eye(3), np.zeros(3), width, height


def test_rasterize_depth_is_exact_on_planes_and_keeps_the_nearest():
    K, R, C, W, H = _camera()
    slanted = np.array([[-10, -10, 3], [10, -10, 7], [10, 10, 7], [-10, 10, 3.0]])  # z = 5 + 0.2 x
    d = ev.rasterize_depth(slanted, SQUARE_F, K, R, C, W, H)
    ys, xs = np.nonzero(d > 0)
    assert len(xs) == W * H  # the plane fills the view
    X = geometry.back_project(K, R, C, np.stack([xs, ys], 1).astype(float), d[ys, xs])
    assert np.allclose(X[:, 2], 5 + 0.2 * X[:, 0], atol=1e-9)
    v_occ, f_occ = square(-0.3, 0.3, -0.3, 0.3, z=3.0)
    both_v = np.concatenate([slanted, v_occ])
    both_f = np.concatenate([SQUARE_F, f_occ + 4])
    d2 = ev.rasterize_depth(both_v, both_f, K, R, C, W, H)
    x = (np.arange(W) - K[0, 2]) / 50.0 * 3.0  # occluder footprint at z = 3
    y = (np.arange(H) - K[1, 2]) / 50.0 * 3.0
    inside = (np.abs(y)[:, None] <= 0.3 - 1e-9) & (np.abs(x)[None, :] <= 0.3 - 1e-9)
    assert np.allclose(d2[inside], 3.0) and np.allclose(d2[~inside], d[~inside])
    assert np.all(ev.rasterize_depth(both_v, both_f, K, R, C - [0, 0, 10], W, H) >= 0)


def test_seen_mask_from_a_camera_hides_what_the_occluder_covers():
    K, R, C, W, H = _camera()
    back_v, back_f = square(-3, 3, -3, 3, z=6.0)
    occ_v, occ_f = square(-0.5, 0.5, -0.5, 0.5, z=3.0)
    gt_depth = ev.rasterize_depth(np.concatenate([back_v, occ_v]), np.concatenate([back_f, occ_f + 4]), K, R, C, W, H)
    pts = ev.sample_surface(back_v, back_f, spacing=0.05, seed=0)
    seen = ev.seen_in_view(pts, K, R, C, gt_depth)
    x, _ = geometry.project(K, R, C, pts)
    in_image = np.all((x >= -0.5) & (x <= [W - 0.5, H - 0.5]), axis=1)
    behind = np.all(np.abs(pts[:, :2] / 2.0) < 0.5, axis=1)  # the ray meets the occluder (z = 3) at half way
    clear = np.all(np.abs(np.abs(pts[:, :2] / 2.0) - 0.5) > 0.05, axis=1)  # away from its silhouette
    assert np.array_equal(seen[clear], (in_image & ~behind)[clear])
    assert seen.sum() > 100 and (in_image & behind).sum() > 30
    occ_pts = ev.sample_surface(occ_v, occ_f, spacing=0.05)
    assert ev.seen_in_view(occ_pts, K, R, C, gt_depth).all()
    assert not ev.seen_in_view(pts, K, R, C, np.zeros((H, W))).any()  # no surface anywhere
    with pytest.raises(ValueError, match="gt_depth"):
        ev.seen_in_view(pts, K, R, C, np.zeros(5))


def test_centre_errors():
    e = ev.centre_errors([[0, 0, 0], [1, 1, 1]], [[3, 4, 0], [1, 1, 1]])
    assert e.tolist() == [5.0, 0.0]
    with pytest.raises(ValueError, match="true_centres"):
        ev.centre_errors([[0, 0, 0]], [[0, 0]])


# ---------------------------------------------------------------------------
# readers


def write_glb(path, positions, indices, *, translation=(0, 0, 0), magic=b"glTF"):
    pos = np.asarray(positions, "<f4").tobytes()
    idx = np.asarray(indices, "<u2").tobytes()
    pad = (4 - len(idx) % 4) % 4
    binary = idx + b"\0" * pad + pos
    doc = {
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"children": [1], "translation": list(translation)}, {"mesh": 0, "scale": [2, 2, 2]}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 1}, "indices": 0}]}],
        "buffers": [{"byteLength": len(binary)}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": len(idx)},
                        {"buffer": 0, "byteOffset": len(idx) + pad, "byteLength": len(pos)}],
        "accessors": [{"bufferView": 0, "componentType": 5123, "count": int(np.size(indices)), "type": "SCALAR"},
                      {"bufferView": 1, "componentType": 5126, "count": len(positions), "type": "VEC3"}],
    }
    js = json.dumps(doc).encode()
    js += b" " * ((4 - len(js) % 4) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(binary), 0x004E4942) + binary
    path.write_bytes(magic + struct.pack("<II", 2, 12 + len(body)) + body)
    return path


def test_glb_reader_applies_the_node_transforms(tmp_path):
    v, f = square()
    path = write_glb(tmp_path / "m.glb", v, f.ravel(), translation=(1, 2, 3))
    V, F = read_glb(path)
    assert np.allclose(V, 2 * v + [1, 2, 3]) and np.array_equal(F, f)
    assert np.array_equal(read_result_mesh(path)[1], f)
    with pytest.raises(ResultFileError, match="magic"):
        read_glb(write_glb(tmp_path / "bad.glb", v, f.ravel(), magic=b"xxxx"))
    with pytest.raises(ResultFileError, match="indices"):
        read_glb(write_glb(tmp_path / "idx.glb", v, [0, 1, 7]))


def test_ply_reader_errors_name_the_file(tmp_path):
    (tmp_path / "junk.ply").write_bytes(b"hello")
    with pytest.raises(ResultFileError, match="junk.ply"):
        read_result_mesh(tmp_path / "junk.ply")
    good = ply(tmp_path / "sq.ply", *square())
    (tmp_path / "cut.ply").write_bytes(good.read_bytes()[:-20])
    with pytest.raises(ResultFileError, match="cut.ply"):
        read_result_mesh(tmp_path / "cut.ply")


def _plyfile(path, vertices, faces=None, *, text=False, byte_order="<", quads=False):
    """A PLY written by plyfile (not by depfusion): ASCII or binary, either byte order, triangles or quads."""
    import plyfile

    v = np.array([tuple(p) for p in vertices], dtype=[("x", "f8"), ("y", "f8"), ("z", "f8")])
    elements = [plyfile.PlyElement.describe(v, "vertex")]
    if faces is not None:
        width = 4 if quads else 3
        f = np.empty(len(faces), dtype=[("vertex_indices", "i4", (width,))])
        f["vertex_indices"] = faces
        elements.append(plyfile.PlyElement.describe(f, "face"))
    plyfile.PlyData(elements, text=text, byte_order=byte_order).write(str(path))
    return path


def test_gt_in_ascii_big_endian_quads_or_points_gives_the_same_scores(tmp_path):
    """--gt is read by plyfile: every PLY encoding, polygons split into triangles, a point cloud's vertices
    as its samples."""
    res = ply(tmp_path / "res.ply", *square(x1=0.5, z=0.004))
    ref = evaluate(res, ply(tmp_path / "gt.ply", *square()), taus=[0.002, 0.02], spacing=0.01)
    v, f = square()
    for name, kw in (("ascii", {"text": True}), ("big", {"byte_order": ">"})):
        r = evaluate(res, _plyfile(tmp_path / f"{name}.ply", v, f, **kw), taus=[0.002, 0.02], spacing=0.01)
        assert r["precision"] == ref["precision"] and r["recall"] == ref["recall"], name
    quad = _plyfile(tmp_path / "quad.ply", v, [[0, 1, 2, 3]], text=True, quads=True)
    r = evaluate(res, quad, taus=[0.002, 0.02], spacing=0.01)
    assert r["precision"] == ref["precision"] and r["recall"][1] == pytest.approx(ref["recall"][1], abs=0.02)
    g = np.stack(np.meshgrid(np.linspace(0, 1, 101), np.linspace(0, 1, 101)), -1).reshape(-1, 2)
    cloud = _plyfile(tmp_path / "cloud.ply", np.column_stack([g, np.zeros(len(g))]), text=True)
    r = evaluate(res, cloud, taus=[0.002, 0.02], spacing=0.01)
    assert r["gt_faces"] == 0 and r["precision"] == [0.0, 1.0]
    assert r["recall"][1] == pytest.approx(ref["recall"][1], abs=0.03)
    # distances to the nearest of the grid's points: at least the offset 0.004, at most with half a cell's diagonal
    assert 0.004 - 1e-9 <= r["accuracy_mean"] <= np.hypot(0.004, 0.01 / np.sqrt(2))


def test_a_ply_header_claiming_more_than_the_file_holds_is_refused(tmp_path, capsys):
    head = b"ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\nproperty float x\n" \
           b"property float y\nproperty float z\nend_header\n"
    (tmp_path / "huge.ply").write_bytes(head + b"\0" * 36)
    with pytest.raises(ResultFileError, match="needs at least 48000000000 bytes"):
        read_result_mesh(tmp_path / "huge.ply")
    res = ply(tmp_path / "res.ply", *square())
    assert main(["evaluate", str(res), "--gt", str(tmp_path / "huge.ply"), "--tau", "0.1"]) == 2
    assert "huge.ply" in capsys.readouterr().err


# ---------------------------------------------------------------------------
# service and CLI


def test_evaluate_mesh_files_without_cameras(tmp_path):
    gt = ply(tmp_path / "gt.ply", *square())
    res = ply(tmp_path / "res.ply", *square(x1=0.5, z=0.004))
    r = evaluate(res, gt, taus=[0.002, 0.02], spacing=0.01)
    assert r["seen"] is None and r["gt_seen_samples"] == r["gt_samples"]
    assert r["accuracy_mean"] == pytest.approx(0.004, abs=1e-9)
    assert r["precision"] == [0.0, 1.0]
    assert r["recall"][1] == pytest.approx(0.52, abs=0.02)
    assert r["per_view"] is None and r["centres"] is None
    glb = write_glb(tmp_path / "res.glb", square(x1=0.5, z=0.004)[0] / 2, SQUARE_F.ravel())  # scale 2 in the file
    r2 = evaluate(glb, gt, taus=[0.002, 0.02], spacing=0.01)
    assert r2["precision"] == r["precision"] and r2["recall"][1] == pytest.approx(r["recall"][1], abs=0.02)
    assert "precision" in format_table(r)
    with pytest.raises(ResultFileError):
        evaluate(tmp_path / "none.ply", gt, taus=[0.1])


def test_cli_json_and_error_exits(tmp_path, capsys):
    gt = ply(tmp_path / "gt.ply", *square())
    res = ply(tmp_path / "res.ply", *square(z=0.01))
    assert main(["evaluate", str(res), "--gt", str(gt), "--tau", "0.005", "--tau", "0.02", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("tau", "precision", "recall", "fscore", "completeness"):
        assert isinstance(out[key], list) and len(out[key]) == 2
    for key in ("accuracy_mean", "accuracy_median", "accuracy_p90"):
        assert out[key] == pytest.approx(0.01, abs=1e-9)
    assert out["tau"] == [0.005, 0.02] and out["precision"] == [0.0, 1.0]
    assert main(["evaluate", str(res), "--gt", str(gt), "--tau", "0.02"]) == 0
    assert "F-score" in capsys.readouterr().out
    cases = [
        (["evaluate", str(tmp_path / "missing.ply"), "--gt", str(gt), "--tau", "1"], "missing.ply"),
        (["evaluate", str(res), "--gt", str(tmp_path / "nogt.ply"), "--tau", "1"], "nogt.ply"),
        (["evaluate", str(res), "--gt", str(gt), "--tau", "0"], "--tau = '0'"),
        (["evaluate", str(res), "--gt", str(gt), "--tau", "-1"], "--tau = '-1'"),
        (["evaluate", str(res), "--gt", str(gt), "--tau", "abc"], "--tau = 'abc'"),
        (["evaluate", str(res), "--gt", str(gt)], "--tau = default"),  # no cameras: no mean depth
        (["evaluate", str(res), "--gt", str(gt), "--tau", "1%"], "--tau = '1%'"),
        (["evaluate", str(res), "--gt", str(gt), "--tau", "1", "--min-views", "0"], "--min-views (min_views) = 0"),
        (["evaluate", str(tmp_path), "--gt", str(gt), "--tau", "1"], "zarr.json"),
        (["evaluate", str(res), "--gt", str(gt), "--tau", "1", "--scene", str(tmp_path)], "scene.json"),
    ]
    (tmp_path / "junk.ply").write_bytes(b"ply\nformat ascii 1.0\nend_header\n")
    cases.append((["evaluate", str(tmp_path / "junk.ply"), "--gt", str(gt), "--tau", "1"], "junk.ply"))
    for argv, text in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert text in err, (argv, err)


# ---------------------------------------------------------------------------
# end to end on a tiny synthetic scene


@pytest.fixture(scope="module")
def fused_castle(tmp_path_factory):
    from depfusion.service.fusion import run_fusion
    from depfusion.service.synth import make_synthetic
    from depfusion.service.ingest import ingest
    from depfusion.workers.options import FusionOptions

    root = tmp_path_factory.mktemp("evaluate")
    scene = make_synthetic("castle", root / "castle", width=128, height=96, num_cameras=3, perturb_centres=0.002)
    store = ingest(scene.root, root / "castle.zarr")
    run_fusion(store, FusionOptions(num_iterations=2, min_iterations=2), scheduler="sync")
    return scene, store, root


def test_fused_store_against_its_true_surface(fused_castle, tmp_path, capsys):
    scene, store, root = fused_castle
    gt = scene.root / "gt" / "mesh.ply"
    r = evaluate(store, gt, taus=["1%", "2%"], spacing=0.04)
    assert r["scene"] == str(scene.root.resolve()) and r["seen"] == "gt/depth"
    assert 0.05 < r["gt_seen_share"] < 0.9  # the slab's underside and hidden faces are not seen
    assert r["tau_relative"] == pytest.approx([0.01, 0.02])
    assert r["tau"][0] == pytest.approx(0.01 * r["mean_depth"])
    assert all(0 < f <= 1 for f in r["fscore"]) and r["fscore"][1] >= r["fscore"][0]
    assert r["precision"][1] > 0.8 and r["accuracy_median"] < r["tau"][0]
    views = {v["camera"]: v for v in r["per_view"]}
    assert set(views) and all(v["source"] == "store" and v["median"] < 0.02 for v in views.values())
    c = r["centres"]
    assert [e["camera"] for e in c["cameras"]] == ["cam00", "cam01", "cam02"]
    assert c["mean_initial"] == pytest.approx(0.002 * r["mean_depth"], rel=1e-6)  # the perturbation length
    assert np.isfinite(c["mean_final"]) and c["iteration"] == 2
    # the exported PLY scores the same (float32 coordinates, same samples)
    assert main(["export", str(store), "-o", str(tmp_path / "m.ply")]) == 0
    capsys.readouterr()
    p = evaluate(tmp_path / "m.ply", gt, taus=["1%", "2%"], spacing=0.04, scene=scene.root)
    assert p["result_faces"] == r["result_faces"]
    assert p["precision"] == pytest.approx(r["precision"], abs=2e-3)
    assert p["recall"] == pytest.approx(r["recall"], abs=2e-3)
    assert p["centres"] is None and all(v["source"] == "rasterized result" for v in p["per_view"])
    assert len(p["per_view"]) == 3  # every scene camera, not only the main ones
    assert main(["evaluate", str(store), "--tau", "2%", "--json"]) == 0  # --gt from the store's scene
    out = json.loads(capsys.readouterr().out)
    assert out["gt"] == str(gt.resolve()) and len(out["fscore"]) == 1


def test_without_true_depth_maps_the_true_mesh_is_rasterized(fused_castle, tmp_path, capsys):
    import shutil

    from depfusion.service.ingest import ingest

    scene, store, _ = fused_castle
    bare = tmp_path / "bare"  # the scene's cameras only: no gt/depth, no info.json
    bare.mkdir()
    shutil.copy(scene.root / "scene.json", bare / "scene.json")
    gt = scene.root / "gt" / "mesh.ply"
    with_depth = evaluate(store, gt, taus=[0.1], spacing=0.05, scene=scene.root)
    r = evaluate(store, gt, taus=[0.1], spacing=0.05, scene=bare)
    assert r["seen"] == "rasterized gt mesh" and r["per_view"] is None and r["centres"] is None
    assert r["gt_seen_share"] == pytest.approx(with_depth["gt_seen_share"], abs=0.03)
    assert r["mean_depth"] == pytest.approx(with_depth["mean_depth"], rel=0.01)
    assert r["precision"] == with_depth["precision"]
    unfused = ingest(scene.root, tmp_path / "unfused.zarr")
    assert main(["evaluate", str(unfused), "--gt", str(gt), "--tau", "0.1"]) == 2
    assert "commits/fusion" in capsys.readouterr().err
