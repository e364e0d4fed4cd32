"""The matcher's dark mask: on by itself only where an image's border is a uniform dark backdrop."""

from __future__ import annotations

import io

import numpy as np
import pytest

from depfusion.service.cli import build_parser, main
from depfusion.service.match import match_scene
from depfusion.service.synth import make_synthetic
from depfusion.storage.images import read_image, write_image
from depfusion.storage.scene import load_scene, read_matches
from depfusion.workers.matching.silhouette import dark_backdrop


def test_dark_backdrop_sees_a_black_frame_not_a_dark_textured_surface():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 12, (120, 160, 3)).astype(np.uint8)  # a black backdrop with sensor noise
    img[30:90, 40:120] = rng.integers(60, 250, (60, 80, 3))  # the object in the middle
    assert dark_backdrop(img)
    dark = rng.integers(10, 56, (120, 160, 3)).astype(np.uint8)  # dark but textured: 0.04..0.22 everywhere
    assert not dark_backdrop(dark)
    half = img.copy()
    half[:, 80:] = 150  # a lit wall along half the frame
    assert not dark_backdrop(half)
    assert not dark_backdrop(np.full((120, 160), 200, np.uint8))


@pytest.fixture(scope="module")
def dark_relief(tmp_path_factory):
    """The relief scene with its images darkened to 0.3: a dark but textured surface filling the frame."""
    root = tmp_path_factory.mktemp("dark")
    scene = make_synthetic("relief", root / "relief", width=160, height=120, num_cameras=3, match=False)
    for c in scene.cameras:
        path = scene.root / c.image
        write_image(path, (read_image(path) * 0.3).astype(np.uint8))
    return scene


def _matches(scene):
    return sum(len(read_matches(scene.root, p)[0]) for p in load_scene(scene.root).pairs)


def test_auto_matches_dark_textured_surfaces_a_fixed_threshold_drops(dark_relief, capsys):
    scene = dark_relief
    report = match_scene(scene.root, pairs="auto", dark_threshold=0.22)
    fixed = _matches(scene)
    assert main(["match", str(scene.root)]) == 0  # the default: auto
    out = capsys.readouterr().out
    assert "dark mask: off (no image's border is a uniform dark backdrop)" in out
    auto = _matches(scene)
    assert auto > 0.5 * 2 * 160 * 120 * 0.5 and fixed < 0.1 * auto, (auto, fixed, str(report))


def test_dark_threshold_default_is_shown_and_checked(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["match", "--help"])
    assert "'auto' (default)" in " ".join(capsys.readouterr().out.split())
    for bad in ("1.5", "dark"):
        with pytest.raises(SystemExit) as info:
            build_parser().parse_args(["match", "s", "--dark-threshold", bad])
        assert info.value.code == 2


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_match_draws_a_bar_on_a_terminal_only(dark_relief, monkeypatch):
    monkeypatch.setattr("sys.stderr", _Terminal())
    assert main(["match", str(dark_relief.root)]) == 0
    import sys

    assert "match" in sys.stderr.getvalue() and "pair" in sys.stderr.getvalue()
    monkeypatch.setattr("sys.stderr", io.StringIO())  # a pipe or a log file: nothing drawn
    assert main(["match", str(dark_relief.root)]) == 0
    assert sys.stderr.getvalue() == ""
