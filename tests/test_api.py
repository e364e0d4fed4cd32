"""The Python API (depfusion.fuse / export / open_result) and the README's example, run exactly as written."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import depfusion
from depfusion.service.synth import make_synthetic
from depfusion.storage.errors import InputError

README = Path(__file__).resolve().parents[1] / "README.md"


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("api")
    make_synthetic("castle", root / "scene_dir", width=160, height=120, num_cameras=4)
    return root


def readme_example() -> str:
    """The README's Python example: the first ```python block after the heading that names the API."""
    text = README.read_text()
    section = text[text.index("## Python API"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_readme_example_runs_as_written(scene_dir):
    code = readme_example()
    assert "depfusion.fuse(" in code and len(code.strip().splitlines()) <= 8
    out = subprocess.run([sys.executable, "-c", code], cwd=scene_dir, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    iterations, shape = out.stdout.splitlines()[0], out.stdout.splitlines()[-1]
    assert int(iterations.split()[0]) >= 1 and shape == "(120, 160)"
    assert (scene_dir / "mesh.ply").stat().st_size > 10_000  # a mesh, not a header


def test_fuse_export_open_result(scene_dir, tmp_path):
    result = depfusion.fuse(scene_dir / "scene_dir", tmp_path / "out.zarr", iterations=2, client="sync")
    assert isinstance(result, depfusion.Result) and result.iterations == 2 and len(result.main) == 4
    maps = depfusion.open_result(result)
    assert maps.iteration == 2 and maps.main == result.main
    for c in maps.main:
        d, v = maps.depth[c], maps.visibility[c]
        assert d.shape == v.shape == (120, 160)
        assert set(np.unique(v)) <= {0, 1, 2} and (v == 2).mean() > 0.2  # data-supported pixels
        assert np.all(d[v >= 1] > 0)
    assert set(maps.cameras) >= set(maps.main) and maps.cameras[maps.main[0]].K.shape == (3, 3)
    written = depfusion.export(result, tmp_path / "mesh.obj")
    assert written == tmp_path / "mesh.obj" and written.read_text().count("\nf ") > 1000
    with pytest.raises(InputError, match="exists"):  # nothing of the user's is overwritten unasked
        depfusion.export(tmp_path / "out.zarr", tmp_path / "mesh.obj")


def test_options_as_a_mapping_are_checked(scene_dir, tmp_path):
    with pytest.raises(ValueError, match="surface_order"):
        depfusion.fuse(scene_dir / "scene_dir", tmp_path / "bad.zarr", options={"surface_order": 7})
    assert not (tmp_path / "bad.zarr").exists()  # checked before anything is written


def test_version():
    assert re.fullmatch(r"\d+\.\d+\.\d+.*", depfusion.__version__)
    out = subprocess.run([sys.executable, "-m", "depfusion", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == f"depfusion {depfusion.__version__}"
