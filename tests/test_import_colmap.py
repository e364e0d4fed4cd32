"""depfusion.storage.colmap.import_colmap: text and binary COLMAP models -> pinhole scenes."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from depfusion.storage.colmap import ColmapError, import_colmap, quat_to_rotation
from depfusion.storage.errors import InputError
from depfusion.storage.images import read_image, write_image
from depfusion.storage.importing import ImportOutputError
from depfusion.workers.geometry import project

MODEL_IDS = {
    "SIMPLE_PINHOLE": 0,
    "PINHOLE": 1,
    "SIMPLE_RADIAL": 2,
    "RADIAL": 3,
    "OPENCV": 4,
    "OPENCV_FISHEYE": 5,
    "FULL_OPENCV": 6,
    "FOV": 7,
}


# ---------------------------------------------------------------------------
# a tiny COLMAP model writer (both encodings) and COLMAP's own projection


def write_text_model(d: Path, cams, imgs, pts) -> None:
    d.mkdir(parents=True, exist_ok=True)
    lines = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    for cid, model, w, h, params in cams:
        lines.append(" ".join(str(x) for x in [cid, model, w, h, *[repr(float(p)) for p in params]]))
    (d / "cameras.txt").write_text("\n".join(lines) + "\n")
    lines = ["# Image list with two lines of data per image:", "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME"]
    for iid, q, t, cid, name, xys, pids in imgs:
        lines.append(" ".join([str(iid), *[repr(float(v)) for v in (*q, *t)], str(cid), name]))
        lines.append(" ".join(f"{x!r} {y!r} {int(p)}" for (x, y), p in zip(xys.tolist(), pids)))
    (d / "images.txt").write_text("\n".join(lines) + "\n")
    lines = ["# 3D point list"]
    for pid, xyz, track in pts:
        tr = " ".join(f"{i} {k}" for i, k in track)
        lines.append(f"{pid} {xyz[0]!r} {xyz[1]!r} {xyz[2]!r} 128 128 128 0.5 {tr}")
    (d / "points3D.txt").write_text("\n".join(lines) + "\n")


def write_binary_model(d: Path, cams, imgs, pts) -> None:
    d.mkdir(parents=True, exist_ok=True)
    b = struct.pack("<Q", len(cams))
    for cid, model, w, h, params in cams:
        b += struct.pack("<iiQQ", cid, MODEL_IDS.get(model, 99), w, h) + struct.pack(f"<{len(params)}d", *params)
    (d / "cameras.bin").write_bytes(b)
    b = struct.pack("<Q", len(imgs))
    for iid, q, t, cid, name, xys, pids in imgs:
        b += struct.pack("<idddddddi", iid, *q, *t, cid) + name.encode() + b"\x00"
        b += struct.pack("<Q", len(pids))
        for (x, y), p in zip(xys.tolist(), pids):
            b += struct.pack("<ddq", x, y, int(p))
    (d / "images.bin").write_bytes(b)
    b = struct.pack("<Q", len(pts))
    for pid, xyz, track in pts:
        b += struct.pack("<QdddBBBd", pid, *xyz, 128, 128, 128, 0.5) + struct.pack("<Q", len(track))
        for i, k in track:
            b += struct.pack("<ii", i, k)
    (d / "points3D.bin").write_bytes(b)


def colmap_project(model, params, Xc):
    """COLMAP's projection of camera-frame points (N, 3), COLMAP pixel convention."""
    u, v = Xc[:, 0] / Xc[:, 2], Xc[:, 1] / Xc[:, 2]
    p = np.asarray(params, float)
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        k = list(p[3:]) + [0.0, 0.0]
        k1, k2, p1, p2, k3, k4, k5, k6 = k[0], k[1], 0, 0, 0, 0, 0, 0
    else:
        fx, fy, cx, cy = p[:4]
        e = list(p[4:]) + [0.0] * 8
        k1, k2, p1, p2, k3, k4, k5, k6 = e[:8]
    if model == "OPENCV_FISHEYE":
        fk1, fk2, fk3, fk4 = p[4:8]
        r = np.hypot(u, v)
        th = np.arctan(r)
        thd = th * (1 + fk1 * th**2 + fk2 * th**4 + fk3 * th**6 + fk4 * th**8)
        s = np.where(r > 1e-15, thd / np.maximum(r, 1e-15), 1.0)
        ud, vd = u * s, v * s
    else:
        if model != "FULL_OPENCV":
            k3 = k4 = k5 = k6 = 0.0
        r2 = u * u + v * v
        radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
        ud = u * radial + 2 * p1 * u * v + p2 * (r2 + 2 * u * u)
        vd = v * radial + p1 * (r2 + 2 * v * v) + 2 * p2 * u * v
    return np.stack([fx * ud + cx, fy * vd + cy], axis=1)


def look_at(C, target=(0.0, 0.0, 0.0)):
    """World-to-camera R of a camera at C looking at target, y down."""
    z = np.asarray(target, float) - C
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, -1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def make_model(cam_specs, centres, names, points, *, cam_of_image=None):
    """cams, imgs, pts lists for the writers, observations from COLMAP's own projection."""
    cams = [(i + 1, m, w, h, list(p)) for i, (m, w, h, p) in enumerate(cam_specs)]
    imgs, tracks = [], {k: [] for k in range(len(points))}
    for j, (C, name) in enumerate(zip(centres, names)):
        C = np.asarray(C, float)
        R = look_at(C)
        xyzw = Rotation.from_matrix(R).as_quat()
        q = np.array([xyzw[3], *xyzw[:3]])
        t = -R @ C
        cid = (cam_of_image[j] if cam_of_image else 0) + 1
        _, model, w, h, params = cams[cid - 1]
        xys = colmap_project(model, params, (points - C) @ R.T)
        pids = np.arange(len(points), dtype=np.int64)
        for k in range(len(points)):
            tracks[k].append((j + 1, k))
        imgs.append((j + 1, q, t, cid, name, xys, pids))
    pts = [(k, points[k].tolist(), tracks[k]) for k in range(len(points))]
    return cams, imgs, pts


def noise_images(d: Path, names, w, h, seed=0):
    rng = np.random.default_rng(seed)
    for name in names:
        p = d / name
        p.parent.mkdir(parents=True, exist_ok=True)
        write_image(p, rng.integers(0, 256, (h, w, 3), dtype=np.uint8))


CENTRES = [(0.3, -0.2, -4.0), (-0.5, 0.1, -4.2), (1.0, 0.3, -3.8)]
RNG_POINTS = np.random.default_rng(1).uniform(-0.6, 0.6, (40, 3))


@pytest.fixture
def pinhole_model(tmp_path):
    names = ["a.png", "sub/b-2.png", "c.png"]
    cams, imgs, pts = make_model(
        [("PINHOLE", 64, 48, [70.0, 72.0, 32.3, 23.9]), ("SIMPLE_PINHOLE", 64, 48, [66.0, 31.5, 24.5])],
        CENTRES,
        names,
        RNG_POINTS,
        cam_of_image=[0, 1, 0],
    )
    noise_images(tmp_path / "imgs", names, 64, 48)
    return tmp_path, cams, imgs, pts


def _camera_K(model, p):
    if model == "SIMPLE_PINHOLE":
        return np.array([[p[0], 0, p[1]], [0, p[0], p[2]], [0, 0, 1.0]])
    return np.array([[p[0], 0, p[2]], [0, p[1], p[3]], [0, 0, 1.0]])


@pytest.mark.parametrize("encoding", ["text", "binary"])
def test_round_trip(pinhole_model, encoding):
    tmp, cams, imgs, pts = pinhole_model
    writer = write_text_model if encoding == "text" else write_binary_model
    writer(tmp / "model", cams, imgs, pts)
    scene = import_colmap(tmp / "model", tmp / "imgs", tmp / "scene")
    assert scene.camera_ids == ("a", "c", "sub_b_2")  # sorted by name, sanitised
    by_name = {"a": imgs[0], "sub_b_2": imgs[1], "c": imgs[2]}
    shift = np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
    for cam in scene.cameras:
        iid, q, t, cid, name, xys, pids = by_name[cam.id]
        _, model, w, h, params = cams[cid - 1]
        assert (cam.width, cam.height) == (w, h)
        np.testing.assert_allclose(cam.K, _camera_K(model, params) - shift, atol=1e-12)
        R = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
        np.testing.assert_allclose(cam.R, R, atol=1e-12)
        np.testing.assert_allclose(cam.C, -R.T @ np.asarray(t), atol=1e-12)
        px, depth = project(cam.K, cam.R, cam.C, RNG_POINTS[pids])
        assert np.all(depth > 0)
        np.testing.assert_allclose(px, xys - 0.5, atol=1e-6)
        # pinhole images are byte copies
        assert (scene.root / cam.image).read_bytes() == (tmp / "imgs" / name).read_bytes()
    # bounds: percentile box of the points, padded, contains the central points
    lo, hi = scene.bounds
    assert np.all(lo < np.percentile(RNG_POINTS, 1, axis=0)) and np.all(hi > np.percentile(RNG_POINTS, 99, axis=0))
    assert np.all(hi - lo < 1.2 * (RNG_POINTS.max(0) - RNG_POINTS.min(0)))
    raw = json.loads((scene.root / "scene.json").read_text())
    assert raw["pairs"] == [] and "COLMAP" in raw["source"] and encoding in raw["source"]


def test_text_and_binary_give_the_same_scene(pinhole_model):
    tmp, cams, imgs, pts = pinhole_model
    write_text_model(tmp / "mt", cams, imgs, pts)
    write_binary_model(tmp / "mb", cams, imgs, pts)
    st = import_colmap(tmp / "mt", tmp / "imgs", tmp / "st")
    sb = import_colmap(tmp / "mb", tmp / "imgs", tmp / "sb")
    jt = json.loads((st.root / "scene.json").read_text())
    jb = json.loads((sb.root / "scene.json").read_text())
    jt.pop("source"), jb.pop("source")
    assert jt["cameras"] == jb["cameras"]  # text floats are written with repr: exact
    np.testing.assert_allclose(st.bounds, sb.bounds, rtol=0, atol=0)


def test_quaternion_matches_scipy():
    rng = np.random.default_rng(3)
    for q in rng.normal(size=(20, 4)):
        expected = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
        np.testing.assert_allclose(quat_to_rotation(q), expected, atol=1e-12)


def _blob_image(w, h, centres, sigma=1.6):
    """Dark image with Gaussian blobs at `centres` (our pixel convention)."""
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.zeros((h, w))
    for cx, cy in centres:  # one vectorised image per blob, a few dozen blobs
        img += np.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / (2 * sigma**2))
    return np.repeat(np.clip(20 + 220 * img, 0, 255).round().astype(np.uint8)[:, :, None], 3, axis=2)


def _centroid(img, x, y, r=5):
    g = img[:, :, 0].astype(np.float64) - 20.0
    x0, y0 = int(round(x)), int(round(y))
    win = g[y0 - r : y0 + r + 1, x0 - r : x0 + r + 1].clip(min=0)
    ys, xs = np.mgrid[y0 - r : y0 + r + 1, x0 - r : x0 + r + 1]
    return np.array([(win * xs).sum() / win.sum(), (win * ys).sum() / win.sum()])


@pytest.mark.parametrize(
    "model, params",
    [
        ("SIMPLE_RADIAL", [150.0, 100.5, 75.5, -0.22]),
        ("RADIAL", [150.0, 99.0, 76.0, -0.2, 0.04]),
        ("OPENCV", [150.0, 152.0, 101.0, 74.5, -0.25, 0.05, 1e-3, -8e-4]),
        ("FULL_OPENCV", [150.0, 152.0, 101.0, 74.5, -0.2, 0.03, 5e-4, 2e-4, 0.01, 0.02, 0.0, 0.001]),
        ("OPENCV_FISHEYE", [140.0, 141.0, 100.5, 75.5, -0.05, 0.01, 0.0, 0.0]),
    ],
)
def test_radial_model_is_undistorted(tmp_path, model, params):
    w, h = 200, 150
    C = np.array([0.2, -0.1, -4.0])
    R = look_at(C)
    # points whose distorted observations form a grid well inside the image
    gx, gy = np.meshgrid(np.linspace(25, 175, 6), np.linspace(22, 128, 5))
    obs_target = np.stack([gx.ravel(), gy.ravel()], 1)
    # back-project the grid through the distortion by fixed-point iteration (test-side inverse)
    fx, fy = params[0], params[1] if model not in ("SIMPLE_RADIAL", "RADIAL") else params[0]
    cx, cy = (params[1], params[2]) if model in ("SIMPLE_RADIAL", "RADIAL") else (params[2], params[3])
    n = np.stack([(obs_target[:, 0] - cx) / fx, (obs_target[:, 1] - cy) / fy], 1)
    und = n.copy()
    for _ in range(200):
        d = colmap_project(model, params, np.hstack([und, np.ones((len(und), 1))]))
        und += (obs_target - d) / np.array([fx, fy])
    depth = 4.0 + np.linspace(-0.3, 0.3, len(und))
    Xc = np.hstack([und * depth[:, None], depth[:, None]])
    X = Xc @ R + C
    obs = colmap_project(model, params, (X - C) @ R.T)
    np.testing.assert_allclose(obs, obs_target, atol=1e-9)
    cams, imgs, pts = make_model([(model, w, h, params)], [C], ["img.png"], X)
    (tmp_path / "imgs").mkdir()
    write_image(tmp_path / "imgs" / "img.png", _blob_image(w, h, obs - 0.5))
    write_binary_model(tmp_path / "model", cams, imgs, pts)
    scene = import_colmap(tmp_path / "model", tmp_path / "imgs", tmp_path / "scene")
    cam = scene.cameras[0]
    assert cam.image.endswith(".png") and (cam.width, cam.height) == (w, h)
    assert cam.K[0, 1] == 0 and cam.K[2, 2] == 1
    np.testing.assert_allclose(cam.R, R, atol=1e-12)
    np.testing.assert_allclose(cam.C, C, atol=1e-12)
    px, _ = project(cam.K, cam.R, cam.C, X)
    img = read_image(scene.root / cam.image)
    inside = (px[:, 0] > 8) & (px[:, 0] < w - 9) & (px[:, 1] > 8) & (px[:, 1] < h - 9)
    assert inside.sum() >= 15
    found = np.array([_centroid(img, x, y) for x, y in px[inside]])
    err = np.linalg.norm(found - px[inside], axis=1)
    assert err.max() < 0.2, err
    # and the distortion really moved the blobs: the plain pinhole K would miss them
    if model != "OPENCV_FISHEYE":
        shift = np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
        K0 = _camera_K("PINHOLE", [fx, fy, cx, cy]) - shift
        naive, _ = project(K0, R, C, X)
        corner = np.argmax(np.linalg.norm(obs - [cx, cy], axis=1))
        assert np.linalg.norm(naive[corner] - (obs[corner] - 0.5)) > 3.0


# ---------------------------------------------------------------------------
# errors


def test_unknown_model_text_names_file_camera_and_model(pinhole_model):
    tmp, cams, imgs, pts = pinhole_model
    cams = [(1, "WEIRD_MODEL", 64, 48, [70.0, 32.0, 24.0]), cams[1]]
    write_text_model(tmp / "m", cams, imgs, pts)
    with pytest.raises(ColmapError) as e:
        import_colmap(tmp / "m", tmp / "imgs", tmp / "out")
    msg = str(e.value)
    assert "cameras.txt" in msg and "line 3" in msg and "camera 1" in msg and "WEIRD_MODEL" in msg
    assert not (tmp / "out").exists()


def test_unknown_model_binary_and_unsupported_model(pinhole_model):
    tmp, cams, imgs, pts = pinhole_model
    bad = [(1, "NOPE", 64, 48, [70.0, 32.0, 24.0]), cams[1]]
    write_binary_model(tmp / "m", bad, imgs, pts)
    with pytest.raises(ColmapError, match=r"cameras\.bin.*camera 1.*id 99"):
        import_colmap(tmp / "m", tmp / "imgs", tmp / "out")
    fov = [(1, "FOV", 64, 48, [70.0, 70.0, 32.0, 24.0, 0.9]), cams[1]]
    write_text_model(tmp / "f", fov, imgs, pts)
    with pytest.raises(ColmapError, match=r"cameras\.txt.*camera 1.*'FOV'.*not supported"):
        import_colmap(tmp / "f", tmp / "imgs", tmp / "out")
    assert not (tmp / "out").exists()


def test_bad_text_number_names_file_line_and_value(pinhole_model):
    tmp, cams, imgs, pts = pinhole_model
    write_text_model(tmp / "m", cams, imgs, pts)
    lines = (tmp / "m" / "images.txt").read_text().splitlines()
    toks = lines[2].split()
    toks[5] = "1.2.3"
    lines[2] = " ".join(toks)
    (tmp / "m" / "images.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(ColmapError, match=r"images\.txt: line 3: TX = '1\.2\.3'"):
        import_colmap(tmp / "m", tmp / "imgs", tmp / "out")


def test_truncated_binary(pinhole_model):
    tmp, cams, imgs, pts = pinhole_model
    write_binary_model(tmp / "m", cams, imgs, pts)
    data = (tmp / "m" / "images.bin").read_bytes()
    (tmp / "m" / "images.bin").write_bytes(data[:-10])
    with pytest.raises(ColmapError, match=r"images\.bin.*truncated"):
        import_colmap(tmp / "m", tmp / "imgs", tmp / "out")


def test_missing_image_wrong_size_and_missing_camera(pinhole_model):
    tmp, cams, imgs, pts = pinhole_model
    write_text_model(tmp / "m", cams, imgs, pts)
    (tmp / "imgs" / "c.png").unlink()
    with pytest.raises(ColmapError, match=r"c\.png.*missing"):
        import_colmap(tmp / "m", tmp / "imgs", tmp / "out")
    write_image(tmp / "imgs" / "c.png", np.zeros((40, 64, 3), np.uint8))
    with pytest.raises(ColmapError, match=r"c\.png.*size = 64x40.*64x48"):
        import_colmap(tmp / "m", tmp / "imgs", tmp / "out")
    imgs2 = [imgs[0][:3] + (7,) + imgs[0][4:]] + imgs[1:]
    write_text_model(tmp / "m2", cams, imgs2, pts)
    with pytest.raises(ColmapError, match=r"images\.txt: line 3: image 1 \(a\.png\): CAMERA_ID = 7: no such camera"):
        import_colmap(tmp / "m2", tmp / "imgs", tmp / "out")
    with pytest.raises(ColmapError, match="neither"):
        import_colmap(tmp / "imgs", tmp / "imgs", tmp / "out")
    assert not (tmp / "out").exists()
    assert [p.name for p in tmp.iterdir() if p.name.startswith(".")] == []  # no temp folders left


def test_refuses_non_empty_out_dir_unless_overwrite(pinhole_model):
    tmp, cams, imgs, pts = pinhole_model
    write_text_model(tmp / "m", cams, imgs, pts)
    (tmp / "out").mkdir()
    (tmp / "out" / "keep.txt").write_text("x")
    with pytest.raises(ImportOutputError, match="not empty") as e:
        import_colmap(tmp / "m", tmp / "imgs", tmp / "out")
    assert isinstance(e.value, InputError)
    assert (tmp / "out" / "keep.txt").read_text() == "x"
    with pytest.raises(ImportOutputError, match="is not one depfusion wrote"):  # a user's folder is never replaced
        import_colmap(tmp / "m", tmp / "imgs", tmp / "out", overwrite=True)
    assert (tmp / "out" / "keep.txt").read_text() == "x"
    (tmp / "out" / "keep.txt").unlink()
    import_colmap(tmp / "m", tmp / "imgs", tmp / "out")
    scene = import_colmap(tmp / "m", tmp / "imgs", tmp / "out", overwrite=True)  # a scene folder is
    assert len(scene.cameras) == 3
    (tmp / "empty").mkdir()
    assert len(import_colmap(tmp / "m", tmp / "imgs", tmp / "empty").cameras) == 3


def test_duplicate_stems_made_unique_and_no_points(tmp_path):
    names = ["x/img.png", "y/img.png", "img.png"]
    cams, imgs, pts = make_model([("PINHOLE", 32, 24, [30.0, 30.0, 16.0, 12.0])], CENTRES, names, RNG_POINTS[:5])
    noise_images(tmp_path / "imgs", names, 32, 24)
    write_text_model(tmp_path / "m", cams, imgs, [])
    (tmp_path / "m" / "points3D.txt").unlink()
    scene = import_colmap(tmp_path / "m", tmp_path / "imgs", tmp_path / "s")
    assert scene.camera_ids == ("img", "x_img", "y_img")
    assert scene.bounds is None
