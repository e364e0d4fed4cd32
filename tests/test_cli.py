"""End-to-end runs of the command line on a tiny synthetic scene with exact ground truth."""

import json
import subprocess
import sys

import numpy as np
import pytest

from depfusion.service.cli import build_parser, main
from depfusion.storage.store import open_store
from depfusion.workers import geometry


def test_every_subcommand_has_help():
    parser = build_parser()
    for argv in (["validate"], ["ingest"], ["import", "middlebury"], ["import", "colmap"], ["match"], ["synth"]):
        with pytest.raises(SystemExit) as info:
            parser.parse_args(argv + ["--help"])
        assert info.value.code == 0


def test_console_script_runs():
    out = subprocess.run([sys.executable, "-m", "depfusion.service.cli", "--help"], capture_output=True, text=True, check=True)
    assert "validate" in out.stdout and "synth" in out.stdout


def test_synth_validate_ingest_round_trip(tmp_path, capsys):
    scene = tmp_path / "castle"
    store = tmp_path / "castle.zarr"
    assert main(["synth", "castle", "--out", str(scene), "--width", "200", "--height", "150", "--num-cameras", "3"]) == 0
    assert main(["validate", str(scene)]) == 0
    out = capsys.readouterr().out
    assert "cameras      3" in out
    assert main(["ingest", str(scene), "--out", str(store)]) == 0
    assert main(["validate", str(store)]) == 0
    assert "valid (layout 1)" in capsys.readouterr().out
    # a second ingest without --overwrite is refused with exit code 2, the store intact
    assert main(["ingest", str(scene), "--out", str(store)]) == 2
    s = open_store(store)
    assert s.pair_names(), "the matcher produced no pairs"
    true = {c["id"]: np.array(c["C"]) for c in json.loads((scene / "gt/cameras_true.json").read_text())["cameras"]}
    cams = {c.id: c for c in s.cameras()}
    for name in s.pair_names():
        (a, b), xi, xj, X = s.read_pair(name)
        assert len(xi) > 1000
        # triangulated points agree with the exact depth maps of the ground truth
        gt = np.load(scene / f"gt/depth/{a}.npy")
        _, depth = geometry.project(cams[a].K, cams[a].R, true[a], X)
        col = np.clip(np.rint(xi[:, 0]).astype(int), 0, gt.shape[1] - 1)
        row = np.clip(np.rint(xi[:, 1]).astype(int), 0, gt.shape[0] - 1)
        ref = gt[row, col]
        ok = ref > 0
        rel = np.abs(depth[ok] - ref[ok]) / ref[ok]
        assert np.median(rel) < 0.01


def test_bad_input_exits_2_and_writes_nothing(tmp_path, capsys):
    assert main(["ingest", str(tmp_path / "nothing"), "--out", str(tmp_path / "o.zarr")]) == 2
    assert "scene.json is missing" in capsys.readouterr().err
    assert not (tmp_path / "o.zarr").exists()


WRITERS = (["import", "middlebury"], ["import", "colmap"], ["import", "colmap-dense"], ["import", "depth-maps"],
           ["ingest"], ["run"], ["submit"], ["synth"], ["export"], ["report"])


@pytest.mark.parametrize("verb", WRITERS, ids=lambda v: " ".join(v))
def test_every_writing_verb_takes_o_and_out(verb, capsys):
    with pytest.raises(SystemExit) as info:
        build_parser().parse_args(verb + ["--help"])
    assert info.value.code == 0
    assert "-o OUT, --out OUT" in capsys.readouterr().out
    positional = {"middlebury": ["p.txt", "--images", "i"], "colmap": ["m", "--images", "i"]}.get(verb[-1], ["x"])
    for spelling in ("-o", "--out", "--output"):
        assert build_parser().parse_args(verb + positional + [spelling, "dest"]).out is not None


def test_verbose_before_or_after_the_command():
    parse = build_parser().parse_args
    assert parse(["-v", "validate", "s"]).verbose and parse(["validate", "s", "-v"]).verbose
    assert parse(["import", "colmap", "m", "--images", "i", "-o", "s", "--verbose"]).verbose
    assert not parse(["validate", "s"]).verbose


def test_order_help_names_the_surface_models(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["run", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "0 constant" in text and "1 planar" in text and "2 quadratic" in text and "thesis 2.3" in text
