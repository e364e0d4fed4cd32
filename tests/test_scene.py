"""Scene format depfusion-scene/1: every validation error names file, field and value."""

import json

import numpy as np
import pytest

from depfusion.service.cli import main
from depfusion.storage import images
from depfusion.storage.scene import SceneError, load_scene, read_matches, write_scene


def _edit(scene, fn):
    path = scene.root / "scene.json"
    raw = json.loads(path.read_text())
    fn(raw)
    path.write_text(json.dumps(raw))


def _problems(root):
    with pytest.raises(SceneError) as info:
        load_scene(root)
    return info.value.problems


def _one(root, field_part, message_part):
    problems = _problems(root)
    hits = [p for p in problems if field_part in p.field and message_part in p.message]
    assert hits, "\n".join(map(str, problems))
    return hits[0]


def test_valid_scene_round_trips(tiny_scene):
    loaded = load_scene(tiny_scene.root)
    assert loaded.camera_ids == tiny_scene.camera_ids
    np.testing.assert_allclose(loaded.camera("cam01").C, tiny_scene.camera("cam01").C)
    assert [p.cameras for p in loaded.pairs] == [("cam00", "cam01"), ("cam01", "cam02")]
    np.testing.assert_allclose(loaded.bounds, [[-1, -1, -1], [1, 1, 1]])
    write_scene(loaded, loaded.root)
    assert json.loads((loaded.root / "scene.json").read_text()) == loaded.to_json()


def test_unknown_format_version(tiny_scene):
    _edit(tiny_scene, lambda r: r.update(format="depfusion-scene/9"))
    p = _one(tiny_scene.root, "format", "unknown format version")
    assert p.value == "depfusion-scene/9" and p.file.endswith("scene.json")


def test_missing_and_truncated_and_foreign_images(tiny_scene):
    root = tiny_scene.root
    (root / "images/cam00.png").unlink()
    data = (root / "images/cam01.png").read_bytes()
    (root / "images/cam01.png").write_bytes(data[: len(data) // 2])
    (root / "images/cam02.png").write_bytes(b"hello, not an image")
    problems = _problems(root)
    text = "\n".join(map(str, problems))
    assert "cam00.png" in text and "missing" in text
    assert "cam01.png" in text and "truncated" in text
    assert "cam02.png" in text and "not a PNG or JPEG" in text
    assert len(problems) == 3  # every problem at once


def test_truncated_jpeg(tiny_scene):
    root = tiny_scene.root
    images.write_image(root / "images/cam00.jpg", np.zeros((48, 64, 3), np.uint8))
    data = (root / "images/cam00.jpg").read_bytes()
    (root / "images/cam00.jpg").write_bytes(data[:-10])
    _edit(tiny_scene, lambda r: r["cameras"][0].update(image="images/cam00.jpg"))
    _one(root, "image", "JPEG is truncated")


def test_image_size_differs(tiny_scene):
    _edit(tiny_scene, lambda r: r["cameras"][1].update(width=65))
    p = _one(tiny_scene.root, "width/height", "image is 64x48")
    assert p.value == "65x48"


def test_bad_K(tiny_scene):
    def bad(r):
        r["cameras"][0]["K"][1][0] = 0.5
        r["cameras"][1]["K"][1][1] = -10.0

    _edit(tiny_scene, bad)
    _one(tiny_scene.root, "cameras[0] (cam00).K", "upper-triangular")
    _one(tiny_scene.root, "cameras[1] (cam01).K", "focal lengths")


def test_bad_R(tiny_scene):
    def bad(r):
        r["cameras"][0]["R"][0][0] += 1e-4
        r["cameras"][1]["R"] = (-np.asarray(r["cameras"][1]["R"])).tolist()

    _edit(tiny_scene, bad)
    _one(tiny_scene.root, "cameras[0] (cam00).R", "|R^T R - I|")
    _one(tiny_scene.root, "cameras[1] (cam01).R", "det(R)")


def test_non_finite(tiny_scene):
    _edit(tiny_scene, lambda r: r["cameras"][0].update(C=[float("nan"), 0.0, 1.0]))
    _one(tiny_scene.root, "cameras[0] (cam00).C", "non-finite")


def test_pair_problems(tiny_scene):
    def bad(r):
        r["pairs"].append({"cameras": ["cam00", "camXX"], "matches": "pairs/x.npz"})
        r["pairs"].append({"cameras": ["cam02", "cam02"], "matches": "pairs/y.npz"})
        r["pairs"].append({"cameras": ["cam01", "cam00"], "matches": "pairs/cam00-cam01.npz"})

    _edit(tiny_scene, bad)
    _one(tiny_scene.root, "pairs[2].cameras", "unknown camera 'camXX'")
    _one(tiny_scene.root, "pairs[3].cameras", "two different cameras")
    _one(tiny_scene.root, "pairs[4].cameras", "duplicate of pairs[0]")


def test_paths_may_not_escape(tiny_scene):
    def bad(r):
        r["cameras"][0]["image"] = "../outside.png"
        r["pairs"][0]["matches"] = "/etc/passwd"

    _edit(tiny_scene, bad)
    _one(tiny_scene.root, "cameras[0] (cam00).image", "escapes the scene folder")
    _one(tiny_scene.root, "pairs[0].matches", "relative to the scene folder")


def test_matches_outside_image(tiny_scene):
    pair = tiny_scene.pairs[0]
    xi, xj = read_matches(tiny_scene.root, pair)
    xj = xj.copy()
    xj[5] = [64.2, 10.0]  # x beyond width - 0.5
    np.savez(tiny_scene.root / pair.matches, xi=xi, xj=xj)
    p = _one(tiny_scene.root, "xj", "outside image cam01")
    assert p.value == pytest.approx([64.2, 10.0], abs=1e-4)
    assert p.file.endswith("pairs/cam00-cam01.npz")


def test_matches_shape_dtype_length(tiny_scene):
    p0, p1 = tiny_scene.pairs
    np.savez(tiny_scene.root / p0.matches, xi=np.zeros((5, 2), np.float32), xj=np.zeros((4, 2), np.float32))
    np.savez(tiny_scene.root / p1.matches, xi=np.zeros((5, 3), np.float32), xj=np.zeros((5, 2), np.float64))
    _one(tiny_scene.root, "xi/xj", "same length")
    _one(tiny_scene.root, "xi", "shape (N, 2)")
    _one(tiny_scene.root, "xj", "float32")


def test_npz_pickles_refused(tiny_scene):
    pair = tiny_scene.pairs[0]
    np.savez(tiny_scene.root / pair.matches, xi=np.array([{"a": 1}], dtype=object), xj=np.zeros((1, 2), np.float32))
    _one(tiny_scene.root, "(file)", "without pickles")


def test_cli_validate_exit_codes(tiny_scene, capsys):
    assert main(["validate", str(tiny_scene.root)]) == 0
    out = capsys.readouterr().out
    assert "cameras      3" in out and "cam00-cam01" in out
    # exact matches: epipolar distance ~0
    line = next(l for l in out.splitlines() if l.strip().startswith("cam00-cam01"))
    assert float(line.split()[2]) < 1e-3
    _edit(tiny_scene, lambda r: r["cameras"][2].update(height=0))
    (tiny_scene.root / "images/cam00.png").unlink()
    assert main(["validate", str(tiny_scene.root)]) == 2
    err = capsys.readouterr().err
    assert "cameras[2] (cam02).height = 0" in err
    assert "cam00.png" in err and "missing" in err


def test_missing_scene_json(tmp_path, capsys):
    assert main(["validate", str(tmp_path)]) == 2
    assert "has neither scene.json nor zarr.json" in capsys.readouterr().err
