"""Bad input of every kind ends in exit code 2 and ``FILE: FIELD = VALUE: why``, nothing written,
no traceback, and no allocation the file's own size does not justify."""

from __future__ import annotations

import io
import json
import logging
import os
import resource
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from depfusion.service.cli import main
from depfusion.storage import images
from depfusion.storage.scene import load_scene

from tests import inputs

MEMORY_LIMIT = 2 << 30  # bytes of address space for the command-line runs below


def run_limited(argv, cwd=None):
    """``depfusion ARGV`` in a child process limited to :data:`MEMORY_LIMIT` of address space."""

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))

    repo = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(repo))
    return subprocess.run([sys.executable, "-m", "depfusion.service.cli", *map(str, argv)], capture_output=True, text=True,
                          preexec_fn=limit, cwd=cwd or repo, env=env, timeout=120)


def _error(capsys_or_err) -> str:
    return capsys_or_err if isinstance(capsys_or_err, str) else capsys_or_err.readouterr().err


def _edit(root: Path, fn) -> None:
    raw = json.loads((root / "scene.json").read_text())
    fn(raw)
    (root / "scene.json").write_text(json.dumps(raw))


def png_claiming(width: int, height: int) -> bytes:
    """A complete, well-formed PNG whose header claims ``width`` x ``height`` pixels and holds a few bytes."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    return (images._PNG_MAGIC + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b""))


@pytest.fixture
def scene(tmp_path):
    return inputs.scene(tmp_path / "scene")


def test_the_inputs_are_valid(tmp_path, capsys):
    root = inputs.scene(tmp_path / "s")
    assert main(["validate", str(root)]) == 0
    model, imgs = inputs.colmap(tmp_path / "c", "binary")
    assert main(["import", "colmap", str(model), "--images", str(imgs), "--out", str(tmp_path / "c-scene")]) == 0
    par, imgs = inputs.middlebury(tmp_path / "m")
    assert main(["import", "middlebury", str(par), "--images", str(imgs), "--out", str(tmp_path / "m-scene")]) == 0


# ---------------------------------------------------------------- tracebacks and allocations


def test_garbage_npz_is_named_once_with_a_relative_scene_path(scene, capsys, monkeypatch):
    (scene / "pairs" / "cam00-cam01.npz").write_bytes(b"PK\x03\x04" + b"garbage" * 20)
    monkeypatch.chdir(scene.parent)
    assert main(["validate", "scene"]) == 2
    err = _error(capsys)
    assert "scene/pairs/cam00-cam01.npz: (file) = pairs/cam00-cam01.npz: not a readable .npz" in err
    assert "scene/scene/" not in err and "Traceback" not in err


def test_npz_whose_header_claims_2_40_rows_is_refused_without_allocating(scene):
    header = {"descr": "<f4", "fortran_order": False, "shape": (1 << 40, 2)}
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, header)
    member = buf.getvalue() + b"\0" * 64
    out = io.BytesIO()
    import zipfile

    with zipfile.ZipFile(out, "w") as zf:
        zf.writestr("xi.npy", member)
        zf.writestr("xj.npy", member)
    (scene / "pairs" / "cam00-cam01.npz").write_bytes(out.getvalue())
    r = run_limited(["validate", scene])
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "cam00-cam01.npz: (file)" in r.stderr and "needs 8796093022208 bytes" not in r.stderr


def test_string_dtype_disparity(scene, capsys):
    np.save(scene / "pairs" / "cam00-cam02.npy", np.array([["a", "b"], ["c", "d"]]))
    assert main(["validate", str(scene)]) == 2
    assert "cam00-cam02.npy: disparity = pairs/cam00-cam02.npy: cannot read .npy: dtype <U1: must be numeric" in _error(capsys)


def test_png_header_claiming_100000_squared_pixels(scene):
    (scene / "images" / "cam00.png").write_bytes(png_claiming(100000, 100000))
    r = run_limited(["validate", scene])
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "cam00.png: cameras[0] (cam00).image = images/cam00.png: the header says 100000x100000 pixels" in r.stderr


def test_png_header_of_another_size_is_not_decoded(scene, monkeypatch):
    (scene / "images" / "cam01.png").write_bytes(png_claiming(16000, 16000))  # 768 MB if decoded
    decoded = []
    real = cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda *a: decoded.append(1) or real(*a))
    with pytest.raises(images.InputError, match=r"cameras\[1\] \(cam01\).width/height = 64x48: image is 16000x16000"):
        load_scene(scene)
    assert len(decoded) == 2  # the two other images, once each


def test_every_image_is_decoded_once_during_validation(scene, monkeypatch):
    decoded = []
    real = cv2.imdecode
    monkeypatch.setattr(cv2, "imdecode", lambda *a: decoded.append(1) or real(*a))
    load_scene(scene)
    assert len(decoded) == 3


def test_deeply_nested_json(scene, capsys):
    (scene / "scene.json").write_text("[" * 100000 + "]" * 100000)
    assert main(["validate", str(scene)]) == 2
    assert "scene.json: (file)" in (err := _error(capsys)) and "nested too deeply" in err


def test_deeply_nested_config_and_store_metadata(scene, tmp_path, capsys):
    (tmp_path / "config.json").write_text("[" * 100000 + "]" * 100000)
    store = tmp_path / "s.zarr"
    assert main(["ingest", str(scene), "--out", str(store)]) == 0
    argv = ["run", str(store), "--out", str(store), "--scheduler", "sync", "--config", str(tmp_path / "config.json")]
    assert main(argv) == 2
    assert "config.json: (file)" in (err := _error(capsys)) and "nested too deeply" in err
    (store / "zarr.json").write_text('{"a": ' + "[" * 100000 + "]" * 100000 + "}")
    assert main(["validate", str(store)]) == 2
    assert "zarr.json: (file)" in _error(capsys)


def test_numbers_too_large_for_a_float_or_an_image(scene, capsys):
    text = (scene / "scene.json").read_text()
    raw = json.loads(text)
    big = "1" + "0" * 400
    first = json.dumps(raw["cameras"][0]["K"][0][0])
    text = text.replace('"width": 64', '"width": 1e400', 1).replace(first, big, 1)
    text = text.replace('"height": 48', '"height": ' + big, 1)
    (scene / "scene.json").write_text(text)
    assert main(["validate", str(scene)]) == 2
    err = _error(capsys)
    assert "cameras[0] (cam00).width = inf: must be a positive integer" in err
    assert "cameras[0] (cam00).height = 1000000" in err and "cameras[0] (cam00).K = " in err
    assert "Traceback" not in err


def test_calibration_numbers_beyond_1e15_are_refused_before_the_geometry_overflows(scene, tmp_path, capsys):
    _edit(scene, lambda r: r["cameras"][1]["C"].__setitem__(2, 1e300))
    assert main(["ingest", str(scene), "--out", str(tmp_path / "s.zarr")]) == 2
    assert "cameras[1] (cam01).C = [" in (err := _error(capsys)) and "a number beyond +-1e+15" in err
    model, imgs = inputs.colmap(tmp_path / "in", "text")
    lines = (model / "images.txt").read_text().splitlines()
    k = next(i for i, ln in enumerate(lines) if ln and not ln.startswith("#"))
    toks = lines[k].split()
    toks[1] = "1e300"  # QW
    lines[k] = " ".join(toks)
    (model / "images.txt").write_text("\n".join(lines) + "\n")
    assert main(["import", "colmap", str(model), "--images", str(imgs), "--out", str(tmp_path / "out")]) == 2
    assert "images.txt: line" in (err := _error(capsys)) and "QW = '1e300': not a finite number within" in err
    assert "Warning" not in err


@pytest.mark.parametrize("importer", ["colmap", "middlebury"])
def test_empty_image_in_an_importer(tmp_path, importer, capsys):
    if importer == "colmap":
        model, imgs = inputs.colmap(tmp_path / "in")
        argv = ["import", "colmap", model]
        empty = imgs / "b.png"
    else:
        par, imgs = inputs.middlebury(tmp_path / "in")
        argv = ["import", "middlebury", par]
        empty = imgs / "toyR0002.png"
    empty.write_bytes(b"")
    out = tmp_path / "out"
    assert main([*map(str, argv), "--images", str(imgs), "--out", str(out)]) == 2
    assert f"{empty}: image (camera " in (err := _error(capsys)) and "file is empty (0 bytes)" in err
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["in"]


def test_empty_image_in_a_scene(scene, capsys):
    (scene / "images" / "cam02.png").write_bytes(b"")
    assert main(["validate", str(scene)]) == 2
    assert "cameras[2] (cam02).image = images/cam02.png: file is empty (0 bytes)" in _error(capsys)


def test_colmap_points_count_of_2_40(tmp_path):
    model, imgs = inputs.colmap(tmp_path / "in", "binary")
    data = bytearray((model / "points3D.bin").read_bytes())
    data[:8] = struct.pack("<Q", 1 << 40)
    (model / "points3D.bin").write_bytes(bytes(data))
    r = run_limited(["import", "colmap", model, "--images", imgs, "--out", tmp_path / "out"])
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "points3D.bin: number of points = 1099511627776: needs at least" in r.stderr
    assert not (tmp_path / "out").exists()


def test_colmap_camera_larger_than_its_images_builds_no_maps(tmp_path):
    model, imgs = inputs.colmap(tmp_path / "in", "text")
    text = (model / "cameras.txt").read_text().replace("SIMPLE_RADIAL 64 48", "SIMPLE_RADIAL 200000 200000")
    (model / "cameras.txt").write_text(text)
    r = run_limited(["import", "colmap", model, "--images", imgs, "--out", tmp_path / "out"])
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "camera 1: width/height = 200000x200000: must be positive, at most 268435456 pixels" in r.stderr
    text = text.replace("200000 200000", "16000 16000")  # allowed, but not the images' size
    (model / "cameras.txt").write_text(text)
    r = run_limited(["import", "colmap", model, "--images", imgs, "--out", tmp_path / "out"])
    assert r.returncode == 2 and "a.png: image 1 (a.png): size = 64x48: camera 1" in r.stderr, r.stderr


# ---------------------------------------------------------------- messages


def test_field_labels_are_the_same_for_the_json_and_the_files(scene, capsys):
    _edit(scene, lambda r: r["cameras"][1].update(width=65))
    (scene / "images" / "cam02.png").write_bytes(b"not an image")
    _edit(scene, lambda r: r["cameras"][0]["K"][1].__setitem__(0, 0.5))
    assert main(["validate", str(scene)]) == 2
    err = _error(capsys)
    assert "cameras[0] (cam00).K" in err and "cameras[1] (cam01).width/height" in err
    assert "cameras[2] (cam02).image" in err and "cameras (" not in err


def test_a_string_where_a_number_belongs_says_so(scene, capsys):
    _edit(scene, lambda r: r["cameras"][0].update(width="64"))
    assert main(["validate", str(scene)]) == 2
    assert "cameras[0] (cam00).width = '64': is a string; must be a positive integer" in _error(capsys)


def test_import_into_a_non_empty_folder_names_the_option(tmp_path, capsys):
    par, imgs = inputs.middlebury(tmp_path / "in")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "thesis.tex").write_text("\\documentclass{book}")
    assert main(["import", "middlebury", str(par), "--images", str(imgs), "--out", str(tmp_path / "out")]) == 2
    err = _error(capsys)
    assert "--overwrite" in err and "overwrite=True" not in err
    assert main(["import", "middlebury", str(par), "--images", str(imgs), "--out", str(tmp_path / "out"),
                 "--overwrite"]) == 2
    assert "refusing to replace it" in _error(capsys)
    assert (tmp_path / "out" / "thesis.tex").read_text() == "\\documentclass{book}"


def test_libjpeg_warnings_do_not_reach_stderr(scene, capfd, caplog):
    ok, buf = cv2.imencode(".jpg", np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8))
    data = buf.tobytes()
    (scene / "images" / "cam00.jpg").write_bytes(data[:-2] + b"\x00\x01\x02" + data[-2:])  # junk before EOI
    _edit(scene, lambda r: r["cameras"][0].update(image="images/cam00.jpg"))
    with caplog.at_level(logging.WARNING, logger="depfusion.storage.images"):
        assert main(["validate", str(scene)]) == 0
    assert "Corrupt JPEG data" not in capfd.readouterr().err
    assert "cam00.jpg: the image decoder said: Corrupt JPEG data" in caplog.text


# ---------------------------------------------------------------- paths


@pytest.mark.parametrize("name", ["../secret/private.png", "/etc/passwd", "sub/../../secret/private.png"])
def test_middlebury_names_outside_the_images_folder(tmp_path, name, capsys):
    par, imgs = inputs.middlebury(tmp_path / "in")
    (tmp_path / "secret").mkdir()
    images.write_image(tmp_path / "secret" / "private.png", np.zeros((24, 32, 3), np.uint8))
    par.write_text(par.read_text().replace("toyR0002.png", name))
    out = tmp_path / "out"
    assert main(["import", "middlebury", str(par), "--images", str(imgs), "--out", str(out)]) == 2
    err = _error(capsys)
    assert f"toy_par.txt: line 3: image = {name!r}: " in err and "images folder" in err
    assert not out.exists()


def test_colmap_image_linked_outside_the_images_folder(tmp_path, capsys):
    model, imgs = inputs.colmap(tmp_path / "in", "binary")
    (tmp_path / "secret.png").write_bytes((imgs / "b.png").read_bytes())
    (imgs / "b.png").unlink()
    (imgs / "b.png").symlink_to(tmp_path / "secret.png")
    assert main(["import", "colmap", str(model), "--images", str(imgs), "--out", str(tmp_path / "out")]) == 2
    assert "NAME = 'b.png': path leaves the scene folder through a symbolic link" in _error(capsys)
    assert not (tmp_path / "out").exists()


def test_scene_files_linked_outside_the_scene(scene, tmp_path, capsys):
    outside = tmp_path / "outside"
    outside.mkdir()
    for rel in ("images/cam00.png", "pairs/cam01-cam02.npz"):
        os.replace(scene / rel, outside / Path(rel).name)
        (scene / rel).symlink_to(outside / Path(rel).name)
    assert main(["validate", str(scene)]) == 2
    err = _error(capsys)
    assert "cameras[0] (cam00).image = images/cam00.png: path leaves the scene folder through a symbolic link" in err
    assert "pairs[1].matches = pairs/cam01-cam02.npz: path leaves the scene folder" in err
    assert main(["ingest", str(scene), "--out", str(tmp_path / "s.zarr")]) == 2
    assert not (tmp_path / "s.zarr").exists()
    (scene / "kept").mkdir()
    for rel in ("images/cam00.png", "pairs/cam01-cam02.npz"):  # links inside the scene folder are fine
        (scene / rel).unlink()
        os.replace(outside / Path(rel).name, scene / "kept" / Path(rel).name)
        (scene / rel).symlink_to(Path("..") / "kept" / Path(rel).name)
    assert main(["validate", str(scene)]) == 0
