"""The fusion job end to end on a tiny synthetic scene: graph, store state, restartable tasks, export."""

import numpy as np
import plyfile
import pytest

from depfusion.service.cli import main
from depfusion.service.plan import make_plan
from depfusion.service.state import read_state
from depfusion.service.tasks import visibility_task
from depfusion.service.synth import make_synthetic
from depfusion.service.ingest import ingest
from depfusion.storage.store import open_store
from depfusion.workers.options import FusionOptions

from tests.fusion_runs import fuse_small_castle, quality_against_mean


@pytest.fixture(scope="module")
def fused(tmp_path_factory):
    return fuse_small_castle(tmp_path_factory.mktemp("fusion"), FusionOptions(num_iterations=3, min_iterations=3))


def test_every_step_is_committed(fused):
    scene, store, result, log = fused
    s = open_store(store)
    steps = s.steps()
    assert result.iterations == 3 and [e["iteration"] for e in log] == [0, 1, 2, 3]
    for c in result.main:
        assert f"initialise-it000-{c}" in steps
        for k in (1, 2, 3):
            assert f"discontinuity-it{k:03d}-{c}" in steps and f"equations-it{k:03d}-{c}" in steps
        assert f"visibility-it002-{c}" in steps
        assert f"visibility-it003-{c}" not in steps  # the last iteration ends with the depth step (3.7)
    assert all(f"depth-it{k:03d}" in steps for k in (1, 2, 3)) and "fusion" in steps
    assert all(f"repair-it003-{p}" in steps for p in s.pair_names())
    entry = log[-1]
    assert entry["solver"]["converged"] and entry["solver"]["relative_residual"] <= 1e-6
    assert set(entry["seconds"]) >= {"discontinuity", "depth", "repair", "visibility", "wall"}


def test_state_is_consistent(fused):
    scene, store, result, _ = fused
    s = open_store(store)
    for c in result.main:
        depth = read_state(s, 3, c, "depth")
        vis = read_state(s, 3, c, "visibility_discontinuity")
        assert set(np.unique(vis)) <= {0, 1, 2}
        assert np.all(np.isfinite(depth))
        assert np.all(depth[vis >= 1] > 0) and np.all(depth[vis == 0] == 0)
        disc = read_state(s, 3, c, "discontinuity").astype(bool)
        assert not np.any(disc & (vis >= 1))  # v = 0 on discontinuities (3.4.3)
        gt = np.load(scene.root / "gt" / "depth" / f"{c}.npy")
        ok = (vis == 2) & (gt > 0)
        assert ok.sum() > 1000
        assert np.median(np.abs(depth[ok] - gt[ok]) / gt[ok]) < 0.02
    centres = s.read_array("state/it003/centres")
    assert centres.shape == (len(s.camera_ids), 3) and np.all(np.isfinite(centres))


def test_fused_depths_beat_the_per_pixel_mean(fused):
    """Against the initial per-pixel mean depths (3.3.3), on exact ground truth.

    Measured on this scene (160x120, 4 cameras, 3 iterations): median relative
    error -26% to -27% per camera, floaters (> 5% off) -25% to -55%, the share
    within 1% +2 to +5 points, the covered true surface -0.9 to +1.2 points
    (with the far-side colour test, ``FAR_SIDE_COLOUR_PX`` = 3, on the mean of
    the cameras: median 0.72, floaters 0.52, within +4.0, coverage -0.6 points).
    The margins below are below those numbers, not the fusion issue's targets
    (-30% median, floaters halved), which this small scene does not reach."""
    scene, store, result, _ = fused
    mean_before, mean_after, before, after = quality_against_mean(scene, store, result.main, 3)
    assert mean_after["median"] < 0.85 * mean_before["median"]
    assert mean_after["floaters"] < 0.9 * mean_before["floaters"]
    assert mean_after["within"] > mean_before["within"] - 0.01
    assert mean_after["coverage"] > mean_before["coverage"] - 0.01
    assert all(a["median"] < b["median"] for a, b in zip(after, before))


def test_a_decreasing_solver_tolerance_ends_at_the_target(fused, tmp_path):
    """5.3 "Dynamic parameters": iteration k solves to start * 0.1^(k-1), the final one to 1e-6;
    the depths match those of the thesis' fixed 1e-6 in every iteration (3.9.1)."""
    _, _, _, default_log = fused
    assert [e["solver"]["tolerance"] for e in default_log[1:]] == pytest.approx([1e-4, 1e-5, 1e-6])  # the default
    scene, store, result, log = fuse_small_castle(
        tmp_path / "schedule", FusionOptions(num_iterations=3, min_iterations=3, solver_tolerance_start=1e-3))
    ref_scene, ref_store, ref_result, ref_log = fuse_small_castle(
        tmp_path / "fixed", FusionOptions(num_iterations=3, min_iterations=3, solver_tolerance_start=0))
    solver = [e["solver"] for e in log[1:]]
    assert [s["tolerance"] for s in solver] == pytest.approx([1e-3, 1e-4, 1e-6])
    assert all(s["converged"] and s["relative_residual"] <= s["tolerance"] for s in solver)
    assert [e["solver"]["tolerance"] for e in ref_log[1:]] == [1e-6] * 3
    assert solver[0]["iterations"] < ref_log[1]["solver"]["iterations"]
    _, mean_after, _, _ = quality_against_mean(scene, store, result.main, 3)
    _, ref_after, _, _ = quality_against_mean(ref_scene, ref_store, ref_result.main, 3)
    assert mean_after["median"] < 1.1 * ref_after["median"]
    assert mean_after["floaters"] < 1.1 * ref_after["floaters"]


def test_solve_groups_give_the_coupled_quality(fused, tmp_path):
    """5.2 "Scenes with high complexity": the 4 main cameras solved as 2 groups of 2 (one depth task each,
    then the centres task), the other group's cameras at their current depths (3.14).

    Measured on this scene (3 iterations): mean median error 0.713 of the per-pixel mean's against 0.721
    for the coupled system, floaters 0.528 against 0.525."""
    _, _, ref_result, ref_log = fused
    scene, store, result, log = fuse_small_castle(
        tmp_path, FusionOptions(num_iterations=3, min_iterations=3, max_cameras_per_solve=2))
    s = open_store(store)
    groups = make_plan(s, FusionOptions(max_cameras_per_solve=2)).solve_groups
    assert groups == (("cam00", "cam01"), ("cam02", "cam03"))
    steps = s.steps()
    for k in (1, 2, 3):
        assert {f"depth-it{k:03d}-group00", f"depth-it{k:03d}-group01", f"depth-it{k:03d}"} <= set(steps)
        receipt = s.committed(f"depth-it{k:03d}")["metadata"]
        assert [tuple(g["cameras"]) for g in receipt["groups"]] == list(groups)
        assert receipt["unknowns"] == sum(g["unknowns"] for g in receipt["groups"])
        assert all(0.3 * receipt["unknowns"] < g["unknowns"] < 0.7 * receipt["unknowns"] for g in receipt["groups"])
        assert all(g["solver"]["converged"] for g in receipt["groups"])
        assert s.exists(f"state/it{k:03d}/centres")
    entry = log[-1]
    assert entry["stages"]["depth"]["tasks"] == 3
    assert entry["unknowns"] == pytest.approx(ref_log[-1]["unknowns"], rel=0.01)
    assert entry["solver"]["converged"] and len(entry["solver"]["groups"]) == 2
    assert set(entry["centre_shift"]) == set(result.main)
    _, mean_after, _, _ = quality_against_mean(scene, store, result.main, 3)
    _, ref_after, _, _ = quality_against_mean(*fused[:2], ref_result.main, 3)
    assert mean_after["median"] < 1.1 * ref_after["median"]
    assert mean_after["floaters"] < 1.1 * ref_after["floaters"]


def test_solve_groups_pull_perturbed_centres_back_as_the_coupled_system(tmp_path):
    """Each group's depth task resects its centres (3.5.5), a partner of another group at its depths
    of the iteration's start. Centres perturbed by 0.3% of the mean depth, one camera per group,
    3 iterations: measured mean centre error 0.761 of the input's against 0.735 for the coupled
    system (0.698 / 0.686 after 6; this small scene does not reach the 0.5 of the fusion issue,
    which benchmarks/quality.py checks)."""
    from depfusion.service.fusion import run_fusion
    from depfusion.storage.synth import read_cameras_true

    scene = make_synthetic("castle", tmp_path / "castle", width=160, height=120, num_cameras=4,
                           perturb_centres=0.003)
    true = read_cameras_true(scene.root)
    errors = {}
    for m in (0, 1):
        store = ingest(scene.root, tmp_path / f"castle{m}.zarr")
        result = run_fusion(store, FusionOptions(num_iterations=3, min_iterations=3, max_cameras_per_solve=m),
                            scheduler="sync")
        s = open_store(store)
        ids = list(s.camera_ids)
        after = s.read_array("state/it003/centres")
        errors[m] = [np.mean([np.linalg.norm(C - true[c]) for c, C in centres])
                     for centres in ([(c.id, c.C) for c in s.cameras() if c.id in result.main],
                                     [(c, after[ids.index(c)]) for c in result.main])]
    (before, coupled), (before_grouped, grouped) = errors[0], errors[1]
    assert before_grouped == before
    assert grouped < 0.85 * before
    assert grouped < 1.1 * coupled


def test_solve_groups_with_a_coupled_final_solve(fused, tmp_path):
    """coupled_final_solve: groups until the final iteration, which solves the one system of 3.5.4.
    Measured on this scene (3 iterations, 2 groups of 2): median 0.722, floaters 0.529 of the mean's
    (coupled throughout: 0.721, 0.525); non-zeros 0.98M, 0.94M, then 1.24M in the coupled solve."""
    _, _, ref_result, ref_log = fused
    scene, store, result, log = fuse_small_castle(tmp_path, FusionOptions(
        num_iterations=3, min_iterations=3, max_cameras_per_solve=2, coupled_final_solve=True))
    steps = set(open_store(store).steps())
    assert {"depth-it001-group00", "depth-it002-group01"} <= steps
    assert "depth-it003" in steps and not any(name.startswith("depth-it003-") for name in steps)
    assert [e["stages"]["depth"]["tasks"] for e in log[1:]] == [3, 3, 1]
    assert "groups" not in log[3]["solver"] and log[3]["solver"]["converged"]
    assert log[3]["stages"]["depth"]["nonzeros"] > 1.2 * log[2]["stages"]["depth"]["nonzeros"]  # the couplings
    _, mean_after, _, _ = quality_against_mean(scene, store, result.main, 3)
    _, ref_after, _, _ = quality_against_mean(*fused[:2], ref_result.main, 3)
    assert mean_after["median"] < 1.1 * ref_after["median"]
    assert mean_after["floaters"] < 1.1 * ref_after["floaters"]


def test_rerunning_a_task_is_harmless(fused):
    _, store, result, _ = fused
    s = open_store(store, "r+")
    plan = make_plan(s, FusionOptions(num_iterations=3, min_iterations=3))
    c = result.main[0]
    before = read_state(s, 1, c, "visibility")
    receipt = s.committed(f"depth-it001")["metadata"]
    again = visibility_task(plan, 1, c, receipt)
    assert np.array_equal(read_state(s, 1, c, "visibility"), before)
    assert again["labels"] == np.bincount(before.ravel(), minlength=3)[:3].tolist()
    assert s.committed(f"visibility-it001-{c}") is not None


def test_export_ply_and_vrml(fused, tmp_path):
    _, store, result, _ = fused
    assert main(["export", str(store), "--format", "ply", "-o", str(tmp_path / "m.ply")]) == 0
    ply = plyfile.PlyData.read(str(tmp_path / "m.ply"))
    v, f = ply["vertex"], ply["face"]
    assert v.count > 1000 and f.count > 1000
    assert set(np.unique(v["camera"])) <= set(range(len(open_store(store).camera_ids)))
    assert main(["export", str(store), "--format", "wrl", "-o", str(tmp_path / "m.wrl")]) == 0
    text = (tmp_path / "m.wrl").read_text()
    assert text.startswith("#VRML V2.0 utf8") and text.count("IndexedFaceSet") == len(result.main)


def test_export_refuses_an_unfused_store(tmp_path, capsys):
    scene = make_synthetic("castle", tmp_path / "c", width=96, height=72, num_cameras=3, match=False)
    store = ingest(scene.root, tmp_path / "c.zarr")
    assert main(["export", str(store), "-o", str(tmp_path / "x.ply")]) == 2
    assert "no finished fusion" in capsys.readouterr().err
    assert not (tmp_path / "x.ply").exists()


def test_run_without_usable_pairs_is_a_clear_error(tmp_path, capsys):
    scene = make_synthetic("castle", tmp_path / "c", width=96, height=72, num_cameras=3, match=False)
    assert main(["run", str(scene.root), "--out", str(tmp_path / "o.zarr")]) == 2
    err = capsys.readouterr().err
    assert "pairs = []" in err and "no camera is in a pair" in err
    assert main(["run", str(tmp_path / "o.zarr"), "--out", str(tmp_path / "o.zarr"), "--main-cameras", "camX"]) == 2
    assert "main_cameras = ['camX']" in capsys.readouterr().err


def test_bad_config_names_the_field(tmp_path, capsys):
    cfg = tmp_path / "c.json"
    cfg.write_text('{"surface_order": 3}')
    assert main(["run", str(tmp_path / "nothing"), "--out", str(tmp_path / "o.zarr"), "--config", str(cfg)]) == 2
    assert "surface_order = 3" in capsys.readouterr().err
    cfg.write_text('{"no_such_option": 1}')
    assert main(["run", str(tmp_path / "nothing"), "--out", str(tmp_path / "o.zarr"), "--config", str(cfg)]) == 2
    assert "unknown option(s) no_such_option" in capsys.readouterr().err


def test_convergence_criterion_of_5_2():
    from depfusion.service.fusion import has_converged

    o = FusionOptions()  # max_changed_fraction 0.002, convergence_tolerance 0.05

    def entry(changed, repaired, visible=100_000, corr=50_000):
        return {"labels": [0, visible // 2, visible - visible // 2], "changed_labels": changed,
                "repaired": repaired, "correspondences": corr}

    it0 = {"labels": [0, 0, 100_000]}
    assert not has_converged([it0, entry(10, 10)], o)  # one iteration is not enough
    assert has_converged([it0, entry(5000, 900), entry(150, 90)], o)  # both fractions small
    assert has_converged([it0, entry(4000, 1500), entry(4100, 1480)], o)  # both counts stopped changing
    assert not has_converged([it0, entry(2700, 1500), entry(4700, 1480)], o)  # labels oscillate
    assert not has_converged([it0, entry(4000, 700), entry(4000, 1800)], o)  # repairs still growing


def test_supporting_centres_are_resected_and_the_gauge_is_the_inputs(tmp_path):
    """Main cameras named by the user (cam01, cam02): the supporting cam00 and cam03 are resected from
    the main cameras' surface too (3.5.5), and the estimated centres keep the input's mean (the gauge
    no image fixes, depfusion.workers.centres.keep_gauge). Every centre perturbed by 0.3% of the mean depth."""
    from depfusion.service.fusion import run_fusion
    from depfusion.storage.synth import read_cameras_true
    from depfusion.workers.centres import keep_gauge

    scene = make_synthetic("castle", tmp_path / "castle", width=160, height=120, num_cameras=4,
                           perturb_centres=0.003)
    true = read_cameras_true(scene.root)
    store = ingest(scene.root, tmp_path / "castle.zarr")
    result = run_fusion(store, FusionOptions(num_iterations=3, min_iterations=3), main_cameras=["cam01", "cam02"],
                        scheduler="sync")
    assert result.main == ("cam01", "cam02")
    s = open_store(store)
    ids = list(s.camera_ids)
    before = np.stack([c.C for c in s.cameras()])
    after = s.read_array("state/it003/centres")
    truth = np.stack([true[c] for c in ids])
    assert np.all(np.linalg.norm(after - before, axis=1) > 0)  # every camera moved, supporting ones too
    assert np.allclose(after.mean(axis=0), before.mean(axis=0), rtol=0, atol=1e-9)

    def aligned_error(C):  # after the translation and scale that fit C to the truth
        fitted, _ = keep_gauge(C, truth)
        return np.linalg.norm(fitted - truth, axis=1)

    err_before, err_after = aligned_error(before), aligned_error(after)
    assert err_after.mean() < 0.8 * err_before.mean()
    supporting = [ids.index("cam00"), ids.index("cam03")]
    assert err_after[supporting].mean() < err_before[supporting].mean()
