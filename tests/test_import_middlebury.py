"""depfusion.storage.middlebury.import_middlebury: *_par.txt + images -> scene."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from depfusion.service.cli import main
from depfusion.storage.errors import InputError
from depfusion.storage.images import write_image
from depfusion.storage.middlebury import ImportOutputError, MiddleburyError, import_middlebury, read_bounding_box
from depfusion.storage.scene import load_scene
from depfusion.workers.geometry import project

from tests.conftest import MIDDLEBURY

K = np.array([[100.0, 0.0, 15.5], [0.0, 102.0, 11.0], [0.0, 0.0, 1.0]])


def _line(name, K, R, t):
    return " ".join([name, *(repr(float(v)) for v in (*K.ravel(), *R.ravel(), *t))])


def _rig(n=4):
    rots = Rotation.from_euler("xyz", [[0.1 * k, -0.2 + 0.15 * k, 0.05 * k] for k in range(n)]).as_matrix()
    ts = [np.array([0.01 * k, -0.02, 0.5 + 0.01 * k]) for k in range(n)]
    return rots, ts


@pytest.fixture
def small_set(tmp_path):
    """A par file with views 1..4, images for 1, 2 and 4, and a README with a box."""
    rots, ts = _rig()
    names = [f"toyR{k:04d}.png" for k in range(1, 5)]
    lines = [str(len(names))] + [_line(n, K, R, t) for n, R, t in zip(names, rots, ts)]
    d = tmp_path / "toy"
    d.mkdir()
    (d / "toy_par.txt").write_text("\n".join(lines) + "\n")
    rng = np.random.default_rng(0)
    for k in (1, 2, 4):
        write_image(d / f"toyR{k:04d}.png", rng.integers(0, 256, (24, 32, 3), dtype=np.uint8))
    (d / "README.txt").write_text(
        "toy data set\n\nThe (tight) bounding box for the toy model is\n(-0.1 -0.2 -0.3)\n(0.1 0.2 0.05)\n\n---\n"
    )
    return d, names, rots, ts


def test_known_cameras(small_set, tmp_path, caplog):
    d, names, rots, ts = small_set
    with caplog.at_level(logging.INFO, logger="depfusion.storage.middlebury"):
        scene = import_middlebury(d / "toy_par.txt", d, tmp_path / "scene")
    assert "skipped 1" in caplog.text
    assert scene.camera_ids == ("toyR0001", "toyR0002", "toyR0004")
    assert scene.pairs == ()
    for cam, k in zip(scene.cameras, (0, 1, 3)):
        np.testing.assert_allclose(cam.K, K)
        np.testing.assert_allclose(cam.R, rots[k], atol=1e-12)
        np.testing.assert_allclose(cam.C, -rots[k].T @ ts[k], atol=1e-12)
        assert (cam.width, cam.height) == (32, 24)
        assert cam.image == f"images/{cam.id}.png"
        assert (scene.root / cam.image).read_bytes() == (d / names[k]).read_bytes()
        # P = K [R | t] and our K R [I | -C] project a point identically
        X = np.array([[0.02, -0.01, 0.03]])
        x_h = K @ (rots[k] @ X[0] + ts[k])
        px, _ = project(cam.K, cam.R, cam.C, X)
        np.testing.assert_allclose(px[0], x_h[:2] / x_h[2], atol=1e-9)
    np.testing.assert_allclose(scene.bounds, [[-0.1, -0.2, -0.3], [0.1, 0.2, 0.05]])
    raw = json.loads((scene.root / "scene.json").read_text())
    assert "Seitz" in raw["credit"] and "CVPR 2006" in raw["credit"]
    assert "toy_par.txt" in raw["source"] and "1-2,4" in raw["source"]
    assert load_scene(scene.root).camera_ids == scene.camera_ids


def test_views_select_and_missing_view_is_an_error(small_set, tmp_path):
    d, *_ = small_set
    scene = import_middlebury(d / "toy_par.txt", d, tmp_path / "s1", views=[4, 1])
    assert scene.camera_ids == ("toyR0004", "toyR0001")
    with pytest.raises(MiddleburyError, match=r"toyR0003\.png.*view 3.*line 4.*missing"):
        import_middlebury(d / "toy_par.txt", d, tmp_path / "s2", views=[1, 3])
    with pytest.raises(MiddleburyError, match=r"toy_par\.txt: view 9: no line"):
        import_middlebury(d / "toy_par.txt", d, tmp_path / "s2", views=[9])
    assert not (tmp_path / "s2").exists()


def _write_par(tmp_path, rows):
    p = tmp_path / "bad_par.txt"
    p.write_text("\n".join([str(len(rows))] + rows) + "\n")
    return p


def test_parse_errors_name_file_line_and_value(small_set, tmp_path):
    d, names, rots, ts = small_set
    good = _line(names[0], K, rots[0], ts[0])
    p = _write_par(tmp_path, [good, good.replace(names[0], names[1]).rsplit(" ", 1)[0]])
    with pytest.raises(MiddleburyError, match=r"bad_par\.txt: line 3: .*21 fields, expected 22"):
        import_middlebury(p, d, tmp_path / "out")
    toks = good.replace(names[0], names[1]).split()
    toks[12] = "zero.five"
    p = _write_par(tmp_path, [good, " ".join(toks)])
    with pytest.raises(MiddleburyError, match=r"bad_par\.txt: line 3: field 13 = 'zero\.five': not a number"):
        import_middlebury(p, d, tmp_path / "out")
    p.write_text("3\n" + good + "\n")
    with pytest.raises(MiddleburyError, match=r"line 1: camera count = 3: the file has 1"):
        import_middlebury(p, d, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_rotation_repaired_or_refused(small_set, tmp_path, caplog):
    d, names, rots, ts = small_set
    noisy = rots[0] + 3e-6 * np.array([[1, -1, 0], [0, 1, 1], [1, 0, -1]])
    p = _write_par(tmp_path, [_line(names[0], K, noisy, ts[0])])
    with caplog.at_level(logging.WARNING, logger="depfusion.storage.middlebury"):
        scene = import_middlebury(p, d, tmp_path / "ok")
    assert "re-orthonormalised 1 rotation" in caplog.text
    R = scene.cameras[0].R
    assert np.abs(R.T @ R - np.eye(3)).max() < 1e-12 and np.linalg.det(R) > 0
    np.testing.assert_allclose(R, rots[0], atol=1e-5)
    np.testing.assert_allclose(scene.cameras[0].C, -R.T @ ts[0], atol=1e-14)
    for bad, what in ((rots[0] * 1.01, r"\|R\^T R - I\| = 2\.01e-02"), (-rots[0], r"det\(R\) = -1")):
        p = _write_par(tmp_path, [_line(names[0], K, bad, ts[0])])
        with pytest.raises(MiddleburyError, match=r"bad_par\.txt: line 2 \(toyR0001\.png\): R = .*not a rotation.*" + what):
            import_middlebury(p, d, tmp_path / "no")
    assert not (tmp_path / "no").exists()


def test_out_dir_refused_unless_overwrite(small_set, tmp_path):
    d, *_ = small_set
    out = tmp_path / "scene"
    out.mkdir()
    (out / "old.txt").write_text("keep")
    with pytest.raises(ImportOutputError, match="not empty") as e:
        import_middlebury(d / "toy_par.txt", d, out)
    assert isinstance(e.value, InputError) and (out / "old.txt").exists()
    # --overwrite replaces a depfusion scene only: a folder of the user's is never deleted
    assert main(["import", "middlebury", str(d / "toy_par.txt"), "--images", str(d), "--out", str(out),
                 "--overwrite"]) == 2
    assert (out / "old.txt").read_text() == "keep" and sorted(p.name for p in out.iterdir()) == ["old.txt"]
    (out / "old.txt").unlink()
    import_middlebury(d / "toy_par.txt", d, out)
    (out / "notes.txt").write_text("inside the scene")
    scene = import_middlebury(d / "toy_par.txt", d, out, overwrite=True)
    assert not (out / "notes.txt").exists() and len(scene.cameras) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene", "toy"]  # no temp folders left


def test_no_readme_no_bounds(small_set, tmp_path):
    d, *_ = small_set
    (d / "README.txt").unlink()
    scene = import_middlebury(d / "toy_par.txt", d, tmp_path / "s")
    assert scene.bounds is None
    assert read_bounding_box(d / "README.txt") is None


def test_real_temple_ring(tmp_path):
    src = MIDDLEBURY / "templeRing"
    scene = import_middlebury(src / "templeR_par.txt", src, tmp_path / "temple", views=[13, 14, 15])
    assert scene.camera_ids == ("templeR0013", "templeR0014", "templeR0015")
    np.testing.assert_allclose(scene.bounds, [[-0.023121, -0.038009, -0.091940], [0.078626, 0.121636, -0.017395]])
    lo, hi = scene.bounds
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    pts = np.vstack([corners, (lo + hi) / 2])
    rows = {ln.split()[0]: ln.split() for ln in (src / "templeR_par.txt").read_text().splitlines()[1:] if ln.strip()}
    for cam in scene.cameras:
        v = np.array(rows[f"{cam.id}.png"][1:], float)
        R, t = v[9:18].reshape(3, 3), v[18:21]
        np.testing.assert_allclose(cam.K, v[:9].reshape(3, 3))
        np.testing.assert_allclose(cam.R, R, atol=1e-12)
        np.testing.assert_allclose(cam.C, -R.T @ t, atol=1e-12)
        px, depth = project(cam.K, cam.R, cam.C, pts)
        assert np.all(depth > 0)
        assert np.all((px >= 0) & (px <= [cam.width - 1, cam.height - 1])), (cam.id, px)
        assert (cam.width, cam.height) == (640, 480)
        assert (scene.root / cam.image).read_bytes() == (src / f"{cam.id}.png").read_bytes()
