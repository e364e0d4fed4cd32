import dataclasses
import json
from pathlib import Path

import pytest

from depfusion.service.fusion import run_fusion
from depfusion.service.options_doc import COMMAND, options_markdown
from depfusion.storage.copying import copy_store
from depfusion.storage.store import open_store
from tests.fusion_runs import OPTIONS, final_maps, ingested, reference  # noqa: F401
from depfusion.workers.options import CameraSelection, DepthErrorReference, FusionOptions


def test_thesis_defaults():
    o = FusionOptions().check()
    assert o.alpha == pytest.approx(1 / 3)  # eq. (3.5)
    assert 0.05 <= o.beta <= 0.1  # 3.3.2
    assert o.maxflow_smoothness == 0.15  # nu, 3.3.2
    assert o.sigma_image_sq == 0.16  # 3.6.1
    assert o.histogram_bin_width == 4 and o.histogram_threshold == 0.02  # 3.6.3
    assert o.surface_order == 2 and o.smoothing_sigma == 2.0  # 4.2
    assert o.solver_tolerance == 1e-6  # 3.9.1
    assert (o.redundancy_low, o.redundancy_high) == (0.9, 1.1)  # 3.8.1
    assert 5 <= o.num_iterations <= 10  # 3.7: "5 to 10 iterations"
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.alpha = 0.5


@pytest.mark.parametrize(
    "field, value",
    [("surface_order", 3), ("alpha", 1.5), ("num_iterations", 0), ("histogram_bin_width", 3),
     ("redundancy_high", 0.5), ("solver_tolerance", 0.0),
     ("release_line_depth_jump", -0.01), ("release_line_colour_floor", -1.0),
     ("num_sweep_threads", 0), ("solver_tolerance_start", 1e-7),
     ("solver_tolerance_start", 1.0), ("solver_tolerance_decay", 0.0), ("solver_tolerance_decay", 1.5),
     ("max_cameras_per_solve", -1)],
)
def test_check_names_the_field(field, value):
    with pytest.raises(ValueError, match=rf"FusionOptions\.{field} = "):
        dataclasses.replace(FusionOptions(), **{field: value})  # checked on construction
    with pytest.raises(ValueError, match=rf"FusionOptions\.{field} = "):
        FusionOptions(**{field: value})


def test_an_invalid_options_object_cannot_exist():
    with pytest.raises(ValueError, match=r"^FusionOptions\.alpha = 1\.5: must be in \[0, 1\]$"):
        FusionOptions(alpha=1.5)
    o = FusionOptions(beta=0.1)
    with pytest.raises(ValueError, match=r"^FusionOptions\.redundancy_high = 0\.5: must be >= redundancy_low$"):
        dataclasses.replace(o, redundancy_high=0.5)
    assert o.check() is o  # still public, returns the object


def test_modes_are_enums_given_as_strings():
    o = FusionOptions(camera_selection="thesis", depth_error_reference="thesis")
    assert o.camera_selection is CameraSelection.THESIS and o.depth_error_reference is DepthErrorReference.THESIS
    assert o == FusionOptions(camera_selection=CameraSelection.THESIS, depth_error_reference=DepthErrorReference.THESIS)
    assert FusionOptions().depth_error_reference is DepthErrorReference.PLANAR  # the default of the fusion
    assert FusionOptions.from_dict({"depth_error_reference": "thesis"}).depth_error_reference is DepthErrorReference.THESIS
    assert FusionOptions.from_assignments(["depth_error_reference=planar"]).depth_error_reference \
        is DepthErrorReference.PLANAR
    assert FusionOptions.from_dict(o.to_dict()) == o  # the JSON of a store's record reads back
    with pytest.raises(ValueError, match=r"^FusionOptions\.depth_error_reference = 'flat': must be one of thesis, "
                                         r"planar$"):
        FusionOptions(depth_error_reference="flat")
    with pytest.raises(ValueError, match=r"^c\.json: depth_error_reference = 'flat': must be one of thesis, planar$"):
        FusionOptions.from_dict({"depth_error_reference": "flat"}, source="c.json")


def test_options_table_is_generated_from_the_dataclass():
    """docs/options.md is the output of depfusion.service.options_doc; regenerate it when the options change."""
    text = (Path(__file__).resolve().parents[1] / "docs" / "options.md").read_text()
    assert text == options_markdown(), f"docs/options.md is out of date: run `{COMMAND}`"
    table = options_markdown()
    for f in dataclasses.fields(FusionOptions):
        assert f"| `{f.name}` |" in table
    assert "| `depth_error_reference` | [DepthErrorReference](#deptherrorreference) | `\"planar\"` | ours, 3.6.2: eq. (3.24)" \
        in table
    assert "| `alpha` | float | `0.3333333333333333` | eq. (3.5): weight of the initial data visibility |" in table
    assert '| `"thesis"` | eq. (3.24) as printed: the depth of each visible 8-neighbour |' in table


def test_from_dict():
    o = FusionOptions.from_dict({"surface_order": 1, "beta": 0.1, "estimate_centres": False}, source="c.json")
    assert (o.surface_order, o.beta, o.estimate_centres) == (1, 0.1, False)
    o = FusionOptions.from_dict({"smoothing_sigma": 3})
    assert o.smoothing_sigma == 3.0 and isinstance(o.smoothing_sigma, float)
    with pytest.raises(ValueError, match="c.json: unknown option"):
        FusionOptions.from_dict({"gamma": 1}, source="c.json")
    with pytest.raises(ValueError, match="c.json: surface_order = 1.5: must be an integer"):
        FusionOptions.from_dict({"surface_order": 1.5}, source="c.json")
    with pytest.raises(ValueError, match="c.json: estimate_centres = 1: must be true or false"):
        FusionOptions.from_dict({"estimate_centres": 1}, source="c.json")
    with pytest.raises(ValueError, match=r"c.json: FusionOptions\.alpha = 2.0"):
        FusionOptions.from_dict({"alpha": 2}, source="c.json")
    assert FusionOptions.from_dict(FusionOptions().to_dict()) == FusionOptions()


def test_line_release_defaults_and_off_switch():
    o = FusionOptions()
    assert (o.release_line_depth_jump, o.release_line_colour_floor) == (0.03, 0.002)
    assert FusionOptions.from_dict({"release_line_depth_jump": 0}).release_line_depth_jump == 0.0


def test_solver_tolerance_schedule():
    o = FusionOptions(solver_tolerance_start=0).check()
    assert [o.solver_tolerance_at(k) for k in (1, 2, 7)] == [1e-6] * 3  # off: the thesis' fixed 1e-6 (3.9.1)
    o = FusionOptions()
    assert o.solver_tolerance_start == 1e-4  # 5.3 "Dynamic parameters": a decade per iteration
    assert [o.solver_tolerance_at(k) for k in (1, 2, 3, 4, 9)] == pytest.approx([1e-4, 1e-5, 1e-6, 1e-6, 1e-6])
    assert o.solver_tolerance_at(1, final=True) == 1e-6  # the depths a run returns: always the target
    o = FusionOptions(solver_tolerance=1e-5, solver_tolerance_start=1e-3, solver_tolerance_decay=0.5).check()
    assert [o.solver_tolerance_at(k) for k in (1, 2, 3)] == pytest.approx([1e-3, 5e-4, 2.5e-4])
    assert o.solver_tolerance_at(30) == 1e-5
    with pytest.raises(ValueError, match="iteration must be >= 1, got 0"):
        o.solver_tolerance_at(0)
    with pytest.raises(ValueError, match=r"FusionOptions\.solver_tolerance_start = 1e-07: must be 0 \(off\) or in "
                                         r"\[solver_tolerance = 1e-06, 1\)"):
        FusionOptions(solver_tolerance_start=1e-7)


@pytest.mark.parametrize("config, message", [
    ({"depth_error_reference": "flat"}, "c.json: depth_error_reference = 'flat': must be one of thesis, planar"),
    ({"alpha": 2}, "c.json: FusionOptions.alpha = 2.0: must be in [0, 1]"),
    ({"camera_selection": "some"}, "c.json: camera_selection = 'some': must be one of all, thesis"),
])
def test_cli_rejects_bad_options_with_exit_2(tmp_path, capsys, config, message):
    from depfusion.service.cli import main

    (tmp_path / "c.json").write_text(json.dumps(config))
    out = tmp_path / "out.zarr"
    argv = ["run", str(tmp_path / "scene"), "--out", str(out), "--scheduler", "sync", "--config", str(tmp_path / "c.json")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err, err
    assert not out.exists()  # checked before anything is read or written
    assert main(["run", str(tmp_path / "scene"), "--out", str(out), "--scheduler", "sync", "--iterations", "0"]) == 2
    assert "FusionOptions.num_iterations = 0: must be >= 1" in capsys.readouterr().err


def test_depth_error_reference_reaches_the_visibility_task(ingested, reference, tmp_path):  # noqa: F811
    """The fusion's visibility (3.6.4) uses the option: the printed eq. (3.24) labels other pixels."""
    out = copy_store(ingested, tmp_path / "thesis.zarr")
    run_fusion(out, dataclasses.replace(OPTIONS, depth_error_reference="thesis"), scheduler="sync")
    record = open_store(out).committed("fusion")["metadata"]["options"]
    assert record["depth_error_reference"] == "thesis"
    thesis = final_maps(out)
    assert thesis.keys() == reference.keys()
    changed = sum(int((thesis[c][1] != reference[c][1]).sum()) for c in reference)
    assert changed > 0
