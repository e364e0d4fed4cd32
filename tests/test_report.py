"""`depfusion report`: figures per camera and iteration, convergence plots, index.html,
and the 3D view drawn by headless Chromium from file:// (Debian's chromium package)."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from depfusion.service.cli import main
from depfusion.service.fusion import run_fusion
from depfusion.service.report import CONVERGENCE, build_report
from depfusion.service.state import write_state
from depfusion.service.synth import make_synthetic
from depfusion.storage.errors import InputError
from depfusion.storage.report import ReportDirError, javascript_global
from depfusion.service.ingest import ingest
from depfusion.service.report import figures as F
from depfusion.storage.copying import copy_store
from depfusion.storage.store import open_store
from depfusion.workers.options import FusionOptions

BACKGROUND = np.array([0x1E, 0x2A, 0x38])  # the viewer's scene background (viewer.js)
IT0 = {"depth0", "contrast", "visibility0"}
ITK = {"depth_interpolated", "depth_error", "visibility_discontinuity", "order", "depth", "residual",
       "depth_error_residual", "visibility"}


@pytest.fixture(scope="module")
def fused(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    scene = make_synthetic("castle", root / "castle", width=160, height=120, num_cameras=4)
    store = ingest(scene.root, root / "castle.zarr")
    result = run_fusion(store, FusionOptions(num_iterations=2, min_iterations=2), scheduler="sync")
    summary = build_report(store, root / "report")
    return store, result, summary


def _chromium_screenshot(page: Path, png: Path, tmp: Path, query: str = "view=3d") -> np.ndarray:
    exe = shutil.which("chromium")
    assert exe, "chromium is not installed (Debian: apt-get install -y chromium); make test installs it"
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--use-gl=angle", "--use-angle=swiftshader",
           "--enable-unsafe-swiftshader", "--disable-background-networking", "--disable-component-update",
           "--disable-sync", "--no-first-run", f"--user-data-dir={tmp / 'chromium-profile'}",
           f"--screenshot={png}", "--window-size=800,600", "--virtual-time-budget=15000",
           page.resolve().as_uri() + "?" + query]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert run.returncode == 0 and png.is_file(), f"chromium failed ({run.returncode}):\n{run.stderr[-2000:]}"
    shot = cv2.imread(str(png), cv2.IMREAD_COLOR)
    assert shot is not None and shot.shape[:2] == (600, 800)
    return shot[..., ::-1].astype(int)


def _shares(shot):
    """Shares of the viewport that are the scene background and that are clearly something else."""
    diff = np.abs(shot - BACKGROUND).sum(axis=-1)
    return float((diff <= 6).mean()), float((diff > 60).mean())


def test_figures_for_every_camera_and_iteration(fused):
    store, result, summary = fused
    assert summary.iterations == (0, 1, 2) and summary.cameras == result.main
    size = F.map_figure_size((120, 160), dpi=72)
    s = open_store(store)
    optional = ("colour_error", "histogram_match")  # drawn only when the visibility task stores them
    stored = {(k, n): all(s.exists(f"state/it{k:03d}/{c}/{n}") for c in result.main) for k in (1, 2) for n in optional}
    for cam in result.main:
        kinds = {f.iteration: set() for f in summary.figures if f.camera == cam}
        for f in summary.figures:
            if f.camera == cam:
                kinds[f.iteration].add(f.kind)
                img = cv2.imread(str(summary.path / f.path), cv2.IMREAD_UNCHANGED)
                assert img is not None and img.shape[:2] == size == f.size, f.path
                assert img.std() > 5, f"{f.path} is blank"
        assert kinds[None] == {"image"}
        assert kinds[0] == IT0
        assert kinds[1] == ITK | {n for n in optional if stored[1, n]}
        assert kinds[2] == ITK - {"visibility"}  # the last iteration ends with the solve (3.7)
    # arrays the store lacks are skipped, and listed as absent
    absent = {n: [k for k in (1,) if not stored[k, n]] for n in optional}  # it002 has no visibility task
    assert summary.absent == {n: ks for n, ks in absent.items() if ks}
    assert not stored[2, "colour_error"] and not list(summary.path.glob("figures/*/it002-colour_error*"))


def test_label_figure_shows_the_stored_labels(fused):
    """The visibility figure's colours are those of the stored labels (Figure 3.14 palette)."""
    store, result, summary = fused
    cam = result.main[0]
    img = cv2.imread(str(summary.path / f"figures/{cam}/it001-visibility.png"))[..., ::-1].astype(int)
    vis = open_store(store).read_array(f"state/it001/{cam}/visibility")
    for label in (0, 2):
        present = np.all(np.abs(img - F.LABEL_COLOURS[label].astype(int)) <= 3, axis=-1).mean()
        assert present > 0.2 * (vis == label).mean(), label


def test_index_links_every_figure_and_works_offline(fused):
    store, result, summary = fused
    page = (summary.path / "index.html").read_text()
    links = set(re.findall(r'(?:src|href)="([^"]+)"', page))
    assert {f.path for f in summary.figures} <= links
    for link in links:
        assert (summary.path / link).is_file(), link
    conv = [f for f in summary.figures if f.camera is None]
    assert [f.kind for f in conv] == list(CONVERGENCE)
    for f in conv:
        img = cv2.imread(str(summary.path / f.path))
        assert img is not None and img.std() > 5
    assert summary.model == "model.glb" and (summary.path / "model.glb").read_bytes()[:4] == b"glTF"
    assert "http://" not in page and "https://" not in page  # nothing from the network
    assert "DEPFUSION_GLB" in (summary.path / "assets/model.js").read_text()[:40]
    assert (summary.path / ".depfusion-report").is_file()


TOOLBAR = 40  # rows at the top of the screenshot that the viewer's toolbar may cover


def _correlation(shot, image, mask):
    """Correlation of the grey values of a screenshot (below the toolbar) and an image resized to the
    whole 800x600 window, over ``mask``."""
    im = cv2.resize(image, (800, 600), interpolation=cv2.INTER_LINEAR)[TOOLBAR:].astype(float)
    a, b = shot.mean(axis=-1)[mask], im.mean(axis=-1)[mask]
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def test_3d_view_draws_the_glb_in_headless_chromium(fused, tmp_path):
    store, result, summary = fused
    shot = _chromium_screenshot(summary.path / "index.html", tmp_path / "view.png", tmp_path)
    background, model = _shares(shot)
    assert background + model > 0.9, f"the 3D canvas was not drawn ({background:.3f} background, {model:.3f} model)"
    assert model > 0.005, f"the GLB was not rendered (share of model pixels {model:.4f})"

    # the same check on a report whose GLB is broken sees no model: it measures the rendering
    broken = tmp_path / "broken"
    shutil.copytree(summary.path, broken)
    (broken / "assets/model.js").write_text(javascript_global("DEPFUSION_GLB", b"glTF-not-really"))
    background, model = _shares(_chromium_screenshot(broken / "index.html", tmp_path / "broken.png", tmp_path))
    assert background > 0.99 and model == 0.0


def test_3d_view_opens_through_the_first_main_camera(fused, tmp_path):
    """The first view is the first main camera's: the model fills the frame where the camera's image
    shows something, and its picture is that camera's image (the castle's 160x120 cameras have the
    screenshot's 4:3 aspect). Measured: correlation 0.77 with the first camera's image against 0.10 to
    0.17 with the others', silhouette overlap 0.80, 60 % of the frame drawn."""
    store, result, summary = fused
    shot = _chromium_screenshot(summary.path / "index.html", tmp_path / "view.png", tmp_path)[TOOLBAR:]
    drawn = np.abs(shot - BACKGROUND).sum(axis=-1) > 60
    assert drawn.mean() > 0.4, f"the model does not fill the frame ({drawn.mean():.3f})"
    s = open_store(store)
    first, others = result.main[0], result.main[1:]
    image = s.read_image(first)
    full = cv2.resize(image, (800, 600), interpolation=cv2.INTER_NEAREST)[TOOLBAR:]
    seen = full.max(axis=-1) > 15  # the image's non-black part (the castle's background is black)
    assert (seen & drawn).sum() / (seen | drawn).sum() > 0.6
    own = _correlation(shot, image, drawn)
    rest = [_correlation(shot, s.read_image(c), drawn) for c in others]
    assert own > 0.5 and own > 2 * max(rest), (own, rest)


def test_3d_view_colours_by_camera_of_origin(fused, tmp_path):
    """``?colour=camera`` (the toolbar's toggle, key c): every part in its camera's colour (view.js)."""
    store, result, summary = fused
    view = json.loads((summary.path / "assets/view.js").read_text().split("=", 1)[1].rstrip().rstrip(";"))
    assert [c["id"] for c in view["cameras"]] == list(result.main) and view["from"] == result.main[0]
    palette = np.array([[int(c["colour"][k:k + 2], 16) for k in (1, 3, 5)] for c in view["cameras"]])
    assert len({tuple(p) for p in palette}) == len(palette)

    def palette_shares(shot):
        drawn = np.abs(shot - BACKGROUND).sum(axis=-1) > 60
        near = np.abs(shot[drawn][:, None, :] - palette[None]).max(axis=-1) <= 12  # (pixels, cameras)
        return near.any(axis=1).mean(), near.mean(axis=0)

    by_camera = _chromium_screenshot(summary.path / "index.html", tmp_path / "c.png", tmp_path,
                                     "view=3d&colour=camera")[TOOLBAR:]
    share, per_camera = palette_shares(by_camera)
    assert share > 0.8 and (per_camera > 0.01).sum() >= 2, (share, per_camera)
    images = _chromium_screenshot(summary.path / "index.html", tmp_path / "i.png", tmp_path)[TOOLBAR:]
    assert palette_shares(images)[0] < 0.1


def test_stored_arrays_get_figures_and_cli(fused, tmp_path):
    """A figure per array present: colour error and histogram match appear once stored."""
    store, result, _ = fused
    copy = copy_store(store, tmp_path / "copy.zarr")
    s = open_store(copy, "r+")
    cam = result.main[1]
    ramp = np.tile(np.linspace(0, 1, 160, dtype=np.float32), (120, 1))
    write_state(s, 1, cam, "colour_error", ramp, step="test-colour")
    write_state(s, 1, cam, "histogram_match", ramp[::-1], step="test-colour")
    out = tmp_path / "rep"
    assert main(["report", str(copy), "-o", str(out), "--no-3d", "--cameras", cam]) == 0
    names = sorted(p.name for p in (out / "figures" / cam).glob("it001-*.png"))
    assert "it001-colour_error.png" in names and "it001-histogram_match.png" in names
    assert not (out / "figures" / result.main[0]).exists()
    assert "model.glb" not in (out / "index.html").read_text()
    # a previous report is replaced; any other non-empty folder is refused (exit 2)
    assert main(["report", str(copy), "-o", str(out), "--no-3d", "--cameras", cam]) == 0
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(ReportDirError, match="other"):
        build_report(copy, other, model=False)
    assert main(["report", str(copy), "-o", str(other), "--no-3d"]) == 2
    assert (other / "keep.txt").read_text() == "mine" and not list(tmp_path.glob("other.tmp-*"))


def test_unfused_store_is_refused(tiny_scene, tmp_path):
    store = ingest(tiny_scene.root, tmp_path / "s.zarr")
    with pytest.raises(InputError, match="iteration-it000"):
        build_report(store, tmp_path / "rep")
    assert not (tmp_path / "rep").exists()


# --- kernels


def test_colour_kernels():
    vis = np.array([[0, 1, 2], [2, 1, 0]], np.uint8)
    disc = np.zeros((2, 3), bool)
    disc[0, 0] = True
    rgb = F.label_colours(vis, disc)
    assert np.array_equal(rgb[0, 0], F.DISCONTINUITY_COLOUR)
    assert np.array_equal(rgb[1, 2], F.LABEL_COLOURS[0]) and np.array_equal(rgb[0, 2], F.LABEL_COLOURS[2])
    order = np.array([[-1, 0], [1, 2]], np.int8)
    assert np.array_equal(F.order_colours(order).reshape(4, 3), F.ORDER_COLOURS[[3, 0, 1, 2]])
    values = np.array([[1.0, 10.0], [100.0, -1.0]])
    col, lim = F.scalar_colours(values, values > 0, log=True, limits=(1.0, 100.0), cmap="gray")
    assert lim == (1.0, 100.0)
    assert np.array_equal(col[1, 1], F.HIDDEN_COLOUR)  # masked
    assert col[0, 0, 0] == 0 and col[1, 0, 0] == 255 and abs(int(col[0, 1, 0]) - 128) <= 1  # log midpoint
    assert F.robust_limits(np.zeros((2, 2)), np.zeros((2, 2), bool)) is None
    with pytest.raises(ValueError, match="visibility"):
        F.label_colours(np.full((2, 2), 3))
    with pytest.raises(ValueError, match="limits"):
        F.scalar_colours(values, log=True, limits=(0.0, 1.0))


def test_render_sizes():
    rgb = np.zeros((50, 100, 3), np.uint8)
    out = F.render_map(rgb, title="t", colorbar={"cmap": "viridis", "limits": (0.0, 1.0), "label": "x"}, dpi=50)
    assert out.shape == F.map_figure_size((50, 100), dpi=50) + (4,) and out.dtype == np.uint8
    plot = F.render_plot([0, 1, 2], [("a", [0, 5, 3])], title="t", xlabel="i", ylabel="n", log="symlog", dpi=50)
    assert plot.shape == (180, 320, 4)
    with pytest.raises(ValueError, match="rgb"):
        F.render_map(np.zeros((5, 5)), title="t")
