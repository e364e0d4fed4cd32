"""Dense matching on Middlebury templeRing (views 13..21, bundled in scenes/) against the known calibration.

Run as a script to measure all 18 neighbouring pairs::

    .venv/bin/python tests/test_match_templering.py [--no-bounds] [--processes N]
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

if __name__ == "__main__":  # script use: make the repo importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from depfusion.service.match import MatchOptionError, PairsFileError, match_scene, parse_pairs
from depfusion.storage.errors import InputError
from depfusion.storage.images import read_image
from depfusion.storage.scene import Camera, Pair, Scene, load_scene, read_matches, write_matches, write_scene
from depfusion.workers import geometry
from depfusion.workers.matching.silhouette import silhouette_mask

from tests.conftest import MIDDLEBURY

TEMPLE = MIDDLEBURY / "templeRing"
VIEWS = list(range(13, 22))  # the bundled subset
BOUNDS = np.array([[-0.023121, -0.038009, -0.091940], [0.078626, 0.121636, -0.017395]])  # README
TEST_PAIRS = [(13, 14), (17, 18), (20, 21)]


def _cid(view: int) -> str:
    return f"templeR{view:04d}"


def read_par(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """name -> (K, R, C) from a Middlebury *_par.txt (P = K [R | t], C = -R^T t)."""
    lines = path.read_text().split("\n")
    count = int(lines[0])
    out = {}
    for line in lines[1 : 1 + count]:
        f = line.split()
        v = np.array(f[1:22], dtype=np.float64)
        K, R, t = v[:9].reshape(3, 3), v[9:18].reshape(3, 3), v[18:21]
        out[Path(f[0]).stem] = (K, R, geometry.camera_centre_from_extrinsics(R, t))
    return out


def build_scene(root: Path, *, bounds: bool) -> Scene:
    par = read_par(TEMPLE / "templeR_par.txt")
    cams = []
    for v in VIEWS:
        cid = _cid(v)
        K, R, C = par[cid]
        (root / "images").mkdir(parents=True, exist_ok=True)
        shutil.copyfile(TEMPLE / f"{cid}.png", root / "images" / f"{cid}.png")
        cams.append(Camera(cid, f"images/{cid}.png", 640, 480, K, R, C))
    scene = Scene(root, tuple(cams), (), None, BOUNDS.copy() if bounds else None)
    write_scene(scene, root)
    return scene


def silhouettes() -> dict[str, np.ndarray]:
    """Middlebury recipe: threshold 0.19, dilate 10 px, erode 7 px."""
    return {_cid(v): silhouette_mask(read_image(TEMPLE / f"{_cid(v)}.png")) for v in VIEWS}


def pair_metrics(scene: Scene, pair: Pair, sils: dict[str, np.ndarray]) -> dict:
    """Matches, epipolar distances and silhouette consistency of one matched pair."""
    x1, x2 = read_matches(scene.root, pair)
    a, b = (scene.camera(c) for c in pair.cameras)
    F = geometry.fundamental_matrix(a.K, a.R, a.C, b.K, b.R, b.C)
    e = geometry.epipolar_distance(F, x1, x2)
    X = geometry.triangulate(geometry.projection_matrix(a.K, a.R, a.C), geometry.projection_matrix(b.K, b.R, b.C), x1, x2)
    inside_all = np.ones(len(X), dtype=bool)
    worst = 1.0
    for cam in scene.cameras:
        x, z = geometry.project(cam.K, cam.R, cam.C, X)
        c = np.rint(x).astype(np.int64)
        sil = sils[cam.id]
        h, w = sil.shape
        inframe = (z > 0) & (c[:, 0] >= 0) & (c[:, 1] >= 0) & (c[:, 0] < w) & (c[:, 1] < h)
        ok = np.ones(len(X), dtype=bool)  # outside the frame does not count against a view
        ok[inframe] = sil[c[inframe, 1], c[inframe, 0]]
        worst = min(worst, float(ok.mean()) if len(ok) else 0.0)
        inside_all &= ok
    return {
        "matches": len(x1),
        "median_epipolar": float(np.median(e)) if len(e) else np.inf,
        "within_1_5": float(np.mean(e <= 1.5)) if len(e) else 0.0,
        "inside_worst_view": worst,
        "inside_all_views": float(inside_all.mean()) if len(X) else 0.0,
    }


def _pairs_file(root: Path, pairs) -> Path:
    path = root / "pairs.txt"
    path.write_text("".join(f"{_cid(a)} {_cid(b)}\n" for a, b in pairs))
    return path


@pytest.fixture(scope="module")
def sils():
    return silhouettes()


@pytest.mark.parametrize("with_bounds", [True, False], ids=["bounds", "coarse"])
def test_templering_matches_agree_with_calibration(tmp_path, sils, with_bounds):
    scene = build_scene(tmp_path / "scene", bounds=with_bounds)
    # an earlier pair between 14 and 13 (other order) is replaced; one between 15 and 16 is kept
    old = np.zeros((3, 2), np.float32)
    write_matches(scene.root, "pairs/old.npz", old, old)
    write_matches(scene.root, "pairs/keep.npz", old, old)
    earlier = (Pair((_cid(14), _cid(13)), matches="pairs/old.npz"), Pair((_cid(15), _cid(16)), matches="pairs/keep.npz"))
    write_scene(scene.with_pairs(earlier), scene.root)
    report = match_scene(scene.root, pairs=_pairs_file(tmp_path, TEST_PAIRS))
    assert len(report.results) == len(TEST_PAIRS)
    assert "templeR0013-templeR0014" in str(report) and "median epipolar" in str(report)
    # the default dark mask finds Middlebury's black backdrop in every view's border
    views = {v for pair in TEST_PAIRS for v in pair}
    assert f"dark mask below 0.22 in {len(views)} of {len(views)} images" in str(report)
    scene = load_scene(scene.root)
    assert [p.cameras for p in scene.pairs] == [(_cid(15), _cid(16))] + [(_cid(a), _cid(b)) for a, b in TEST_PAIRS]
    scene = scene.with_pairs(scene.pairs[1:])
    for pair, res in zip(scene.pairs, report.results):
        assert res.range_source == ("bounds" if with_bounds else "coarse")
        m = pair_metrics(scene, pair, sils)
        assert m["matches"] >= 50_000, (pair.name, m)
        assert m["median_epipolar"] <= 0.5, (pair.name, m)
        assert m["within_1_5"] >= 0.90, (pair.name, m)
        assert m["inside_all_views"] >= 0.95, (pair.name, m)
        assert res.matches == m["matches"]


def test_pairs_file_errors_name_file_line_and_value(tmp_path):
    ids = ["a", "b", "c"]
    assert parse_pairs("# comment\na b\n\nc a  # trailing\n", file="p.txt", camera_ids=ids) == [("a", "b"), ("c", "a")]
    with pytest.raises(PairsFileError) as err:
        parse_pairs("a b\na x\nb\nc c\nb a\n", file="p.txt", camera_ids=ids)
    text = str(err.value)
    assert isinstance(err.value, InputError)
    assert "p.txt: line 2 = 'a x': unknown camera 'x'" in text
    assert "p.txt: line 3 = 'b'" in text and "two camera ids" in text
    assert "p.txt: line 4 = 'c c'" in text and "two different cameras" in text
    assert "p.txt: line 5 = 'b a': duplicate of line 1" in text
    with pytest.raises(PairsFileError, match="no pairs"):
        parse_pairs("# nothing\n", file="p.txt", camera_ids=ids)
    scene = build_scene(tmp_path / "scene", bounds=True)
    bad = tmp_path / "bad.txt"
    bad.write_text("templeR0013 templeR0099\n")
    with pytest.raises(PairsFileError, match="bad.txt: line 1 = 'templeR0013 templeR0099'"):
        match_scene(scene.root, pairs=bad)
    with pytest.raises(PairsFileError, match="missing"):
        match_scene(scene.root, pairs=tmp_path / "absent.txt")
    with pytest.raises(MatchOptionError, match="max-pairs-per-camera"):
        match_scene(scene.root, max_pairs_per_camera=0)
    assert load_scene(scene.root).pairs == ()  # nothing written on bad input


def main(argv=None) -> int:
    import argparse
    import tempfile
    import time

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--no-bounds", action="store_true", help="drop scene.bounds (coarse pass sets the range)")
    ap.add_argument("--processes", type=int, default=1)
    args = ap.parse_args(argv)
    sil = silhouettes()
    with tempfile.TemporaryDirectory() as tmp:
        scene = build_scene(Path(tmp) / "scene", bounds=not args.no_bounds)
        t0 = time.perf_counter()
        report = match_scene(scene.root, pairs="auto", processes=args.processes)
        wall = time.perf_counter() - t0
        print(report)
        scene = load_scene(scene.root)
        print(f"{'pair':>22} {'matches':>8} {'med.epi':>8} {'<=1.5px':>8} {'in sil (all views)':>18} {'worst view':>10} {'s':>5}")
        for pair, res in zip(scene.pairs, report.results):
            m = pair_metrics(scene, pair, sil)
            print(f"{pair.name:>22} {m['matches']:8d} {m['median_epipolar']:8.4f} {m['within_1_5']:8.4f} "
                  f"{m['inside_all_views']:18.4f} {m['inside_worst_view']:10.4f} {res.seconds:5.2f}")
        print(f"match_scene wall time {wall:.1f} s for {len(report.results)} pairs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
