"""Every constant of the fusion, in one frozen dataclass (thesis chapter 3).

Each field has its thesis default and the section it comes from. Where the
thesis names a quantity but gives no number, the default is ours and the
comment says so. :meth:`FusionOptions.check` raises a ``ValueError`` naming
the field; it runs on construction, so an options object out of range
cannot exist. Modes are ``str`` enums, given as their strings in JSON and
on the command line. The table of every field is docs/options.md
(``python -m depfusion.service.options_doc > docs/options.md``).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from enum import Enum

__all__ = ["FusionOptions", "CameraSelection", "DepthErrorReference"]


class CameraSelection(str, Enum):
    """Which cameras are main when the user names none (3.2)."""

    ALL = "all"  # every camera with a pair (or a covering set of max_main_cameras, depfusion.workers.cameras)
    THESIS = "thesis"  # 3.2: in at least min_pairs_per_main_camera pairs, connected through main-main pairs


class DepthErrorReference(str, Enum):
    """What a pixel's depth is compared with in the local depth error of eq. (3.24), 3.6.2."""

    THESIS = "thesis"  # eq. (3.24) as printed: the depth of each visible 8-neighbour
    PLANAR = "planar"  # ours: the mean depth of each visible pair of opposite 8-neighbours (a slope is no error)


@dataclass(frozen=True)
class FusionOptions:
    # --- iteration, 3.7 and 5.2 ---------------------------------------------------------
    num_iterations: int = 5  # 3.7: "5 to 10 iterations" (ch. 4 used 10; on the test bed F at 5 equals F at
    # 10 within 0.002, docs/BENCHMARKS.md, and the convergence test of 5.2 may stop earlier)
    min_iterations: int = 3  # ours: convergence (5.2) is not tested before this many iterations
    max_changed_fraction: float = 0.002  # ours (5.2): converged when the changed visibility labels and
    # the repaired correspondences, as fractions of visible pixels / correspondences, are both below this,
    convergence_tolerance: float = 0.05  # ours (5.2): ... or when both counts "stop changing": each
    # differs from one of the last depfusion.service.tasks.visibility.CONVERGENCE_LAG iterations' by less
    # than this fraction

    # --- camera selection, 3.2 --------------------------------------------------------------
    camera_selection: CameraSelection = CameraSelection.ALL  # ours: every camera main (its pairs are data the
    # fusion otherwise drops, and its centre is estimated); "thesis": the rule of 3.2
    max_main_cameras: int = 0  # ours: with camera_selection "all", at most this many main cameras, chosen to
    # cover the most correspondences (depfusion.workers.cameras.covering_main_cameras); 0: no limit
    min_pairs_per_main_camera: int = 2  # 3.2 (camera_selection "thesis"): a main camera is in at least two
    # disparity maps
    max_cameras_per_solve: int = 0  # ours, 5.2 "Scenes with high complexity" ("decompose the problem to
    # subsets of cameras"): with more main cameras than this, they are split into groups of at most this
    # many neighbours (depfusion.workers.cameras.camera_groups), each group's depths one coupled system and one depth
    # task (memory per task bounded, the groups solved in parallel); a main camera of another group enters
    # a group's rows like a supporting camera, at its current depths (3.14). 0 (default): all main cameras
    # in one system, as 3.5.4
    coupled_final_solve: bool = False  # ours (5.2): with solve groups, the final iteration (whose depths the
    # run returns) solves the one coupled system of 3.5.4, as the selective run's final solve is whole
    # (that iteration then needs the whole system's memory in one task)

    # --- initial visibility, 3.3.2 ----------------------------------------------------------
    alpha: float = 1.0 / 3.0  # eq. (3.5): weight of the initial data visibility
    beta: float = 0.05  # eq. (3.5): shift towards v = 1; thesis range (0.05, 0.1): the low end keeps
    # fewer border overlaps (measured on the synthetic scenes, docs/fusion.md)
    data_blur_sigma_px: float = 2.0  # eq. (3.5): sigma of G(sigma^2), pixels (thesis gives no value)
    maxflow_smoothness: float = 0.15  # nu of eq. (2.71), 3.3.2: "the ideal value of nu = 0.15"

    # --- discontinuity, 3.4 -----------------------------------------------------------------
    min_interpolation_neighbours: int = 3  # N_min of eq. (3.9) (thesis gives no value)
    max_interpolation_radius_px: int = 5  # r_max of eq. (3.9), pixels (thesis gives no value)
    sigma_lambda: float = 1.0  # sigma_lambda of eqs. (3.10), (2.44): "sigma_lambda = 1 is fixed", 3.4.3
    keep_discontinuity_from: int = 3  # ours (3.4.3, 5.2 "vanishing discontinuity"): d = 1 pixels found
    # in this iteration or later stay d = 1 (depfusion.workers.discontinuity.keep_discontinuity); 0: off, a hidden
    # line is not found in the next iteration and its pixels toggle with period 2. Not 1: the first
    # lines come from the per-pixel mean depths (3.8) and would stay with their errors
    far_side_colour_ratio: float = 0.5  # ours (after 3.4.3, 3.6.1): the far-side colour test
    # (depfusion.workers.discontinuity.FAR_SIDE_COLOUR_PX) hides a pixel whose far side explains its colour
    # "better" = far side's colour error below this times own
    far_side_colour_floor: float = 0.005  # ours: ... and own squared colour error (RGB in [0, 1]) above this
    release_line_depth_jump: float = 0.03  # ours (3.4.3, 5.2): a kept line pixel (keep_discontinuity_from)
    # whose 8 neighbours are all lines or visible, with depths within this relative range, no longer
    # separates two depths (depfusion.workers.discontinuity.smooth_line_pixels); it is re-admitted (v = 1, median depth
    # of the neighbours) when that depth explains its colour in the other cameras (next fields); 0: off
    release_line_colour_floor: float = 0.002  # ours (after 3.6.1): ... squared colour difference (RGB in
    # [0, 1], bilinear; depfusion.workers.visibility.colour_consistent) at most this, in at least
    # depfusion.workers.discontinuity.RELEASE_LINE_CAMERAS other cameras
    discontinuity_factor: float = 20.0  # K_D of 3.4.3: delta_0 = K_D * median error (no value given)
    # --- depth system, 3.5 ------------------------------------------------------------------
    surface_order: int = 2  # O of 3.5.3, eqs. (2.31), (2.37), (2.41); order 2 in all experiments, 4.2
    smoothing_sigma: float = 2.0  # sigma of the surface model, 4.2 ("order 2, sigma = 2");
    # sigma_c,p = smoothing_sigma * contrast_p, eq. (2.28)
    solver_tolerance: float = 1e-6  # relative residual Lambda_rel of eq. (3.25), 3.9.1
    solver_tolerance_start: float = 1e-4  # ours, 5.3 "Dynamic parameters" ("the target residual for QMR
    # solver could decrease as the errors are continually removed"): iteration 1's relative residual; each
    # later iteration's is solver_tolerance_decay times the previous one's, down to solver_tolerance, and
    # the final iteration always solves to solver_tolerance (solver_tolerance_at). Early iterations only
    # steer visibility, which a 1e-4 solve settles as well as a 1e-6 one (same F on the test bed, fewer
    # solver iterations). 0: off, the thesis' fixed solver_tolerance in every iteration (3.9.1)
    solver_tolerance_decay: float = 0.1  # ours, 5.3: factor of the tolerance from one iteration to the next
    solver_max_iterations_per_camera: int = 200  # 3.9.1: "200 x |T_m| iterations"
    estimate_centres: bool = True  # 3.5.5: re-estimate main camera centres with the depths; ours: the
    # depths are solved with the centres fixed, then each main centre is resected from the surface seen by
    # its partners (workers/centres.py; the unrepaired points re-triangulated)
    freeze_max_change: float = 1e-4  # ours, 5.3 "selective run": from iteration 3, a depth that moved by
    # less than this share of itself between the last two solves, with no label, depth or correspondence
    # change within depfusion.workers.selective.FREEZE_MARGIN_PX pixels, is fixed in the next solve
    # (workers/selective.py; the final iteration is solved whole; 0: off, every visible pixel an unknown in
    # every solve as in 3.5.4)
    num_sweep_threads: int = 2  # ours, 3.5.4: threads that share each sweep of the depth solver's SSOR
    # preconditioner as a wavefront over the cameras' tile rows (workers/depth/_ssor.py; capped at the
    # worker's CPUs). Results independent of it; on the thesis-scale system of iteration 1 the solve takes
    # 4.9 to 5.2 s with 2 threads against 6.7 to 6.8 s with 1; when a core is busy the solve falls back
    # to 1 thread by itself (depfusion.workers.depth.solver._SweepPace)

    # --- visibility, 3.6 --------------------------------------------------------------------
    sigma_image_sq: float = 0.16  # sigma_I^2 of eq. (3.23), 3.6.1 (colours in [0, 1])
    sigma_lambda0_sq: float = 1e-4  # sigma^2_lambda0 of eq. (3.26), relative to depth^2 (1% of the
    # depth; thesis gives no value or unit, see depfusion.workers.visibility.residual_sigma)
    histogram_bin_width: int = 4  # w_bin of 3.6.3
    histogram_threshold: float = 0.02  # h0 of eq. (3.28), 3.6.3
    depth_error_reference: DepthErrorReference = DepthErrorReference.PLANAR  # ours, 3.6.2: eq. (3.24) compares
    # a pixel's depth with each visible 8-neighbour's ("thesis"), which a sloped surface (a ground plane seen
    # obliquely: about 1% of the depth per pixel) pays as an error; "planar" compares it with the mean of each
    # visible pair of opposite neighbours ("locally flat", 2.3, read as locally planar), the 8-neighbour form
    # where no pair is visible. "planar" keeps the oblique surfaces' data: F at tau = 0.5% of the mean
    # depth 0.787 against 0.647 on the synthetic castle, 0.885 against 0.876 on the test bed's bark
    # (depfusion.workers.visibility.depth_error_8)

    # --- visualisation, 3.8 -----------------------------------------------------------------
    redundancy_low: float = 0.9  # 3.8.1: r < 0.9 -> data removed
    redundancy_high: float = 1.1  # 3.8.1: r in [0.9, 1.1] -> lower camera number loses
    redundancy_overlap_px: int = 2  # ours, 3.8.1: pixels removed by redundancy removal within this many
    # pixels of the kept surface stay (a seam of overlap between cameras; depfusion.workers.mesh.keep_overlap; 0: off)
    export_data_fill: bool = True  # ours, after 3.8.2: hidden pixels with correspondences (discontinuity
    # lines, max-flow v = 0; not those removed by 3.8.1) become vertices at their data depth (eq. (3.8)
    # of the final correspondences; depfusion.workers.mesh.data_fill); False: the thesis' export
    export_data_tolerance: float = 0.005  # ours, after 3.8.2: a vertex whose fused depth is off its data
    # depth by more than this share of it takes the data depth (0: off)
    export_max_depth_jump: float = 0.02  # ours, 3.8.3: no triangle whose relative depth range
    # (max - min) / min exceeds this (depfusion.workers.mesh.triangulate_grid; 0: off, the thesis' rule only)

    def __post_init__(self) -> None:
        """Modes given as their strings become the enum members; then :meth:`check`."""
        for f in fields(self):
            kind, value = type(f.default), getattr(self, f.name)
            if issubclass(kind, Enum) and not isinstance(value, kind):
                try:
                    object.__setattr__(self, f.name, kind(value))
                except ValueError:
                    raise ValueError(f"FusionOptions.{f.name} = {value!r}: must be one of "
                                     f"{', '.join(m.value for m in kind)}") from None
        self.check()

    @property
    def centres_resected(self) -> bool:
        """Centres are resected after each depth solve (ours, 3.5.5; constants in the solve)."""
        return self.estimate_centres

    def solver_tolerance_at(self, iteration: int, *, final: bool = False) -> float:
        """The depth solve's relative residual in ``iteration`` (1, 2, ...), after 5.3 "Dynamic parameters".

        ``solver_tolerance_start * solver_tolerance_decay ** (iteration - 1)``,
        not below ``solver_tolerance``; the ``final`` iteration's solve (the
        depths a run returns) always goes to ``solver_tolerance``, and so does
        every solve when ``solver_tolerance_start`` is 0 (the thesis' fixed
        tolerance, 3.9.1).
        """
        if iteration < 1:
            raise ValueError(f"iteration must be >= 1, got {iteration!r}")
        if final or self.solver_tolerance_start == 0:
            return self.solver_tolerance
        return max(self.solver_tolerance, self.solver_tolerance_start * self.solver_tolerance_decay ** (iteration - 1))

    def check(self) -> "FusionOptions":
        """Raise ``ValueError`` naming the first field out of range; return self.

        Run on construction (``__post_init__``), so an options object is always
        in range; the modes (enum fields) are checked there, as they are converted.
        """
        checks = [
            ("num_iterations", self.num_iterations >= 1, "must be >= 1"),
            ("min_iterations", self.min_iterations >= 1, "must be >= 1"),
            ("max_changed_fraction", 0 <= self.max_changed_fraction < 1, "must be in [0, 1)"),
            ("convergence_tolerance", 0 <= self.convergence_tolerance < 1, "must be in [0, 1)"),
            ("max_main_cameras", self.max_main_cameras >= 0, "must be >= 0 (0: no limit)"),
            ("min_pairs_per_main_camera", self.min_pairs_per_main_camera >= 1, "must be >= 1"),
            ("max_cameras_per_solve", self.max_cameras_per_solve >= 0, "must be >= 0 (0: one system)"),
            ("alpha", 0 <= self.alpha <= 1, "must be in [0, 1]"),
            ("beta", -1 < self.beta < 1, "must be in (-1, 1)"),
            ("data_blur_sigma_px", self.data_blur_sigma_px >= 0, "must be >= 0"),
            ("maxflow_smoothness", self.maxflow_smoothness >= 0, "must be >= 0"),
            ("min_interpolation_neighbours", self.min_interpolation_neighbours >= 1, "must be >= 1"),
            ("max_interpolation_radius_px", self.max_interpolation_radius_px >= 1, "must be >= 1"),
            ("sigma_lambda", self.sigma_lambda > 0, "must be > 0"),
            ("discontinuity_factor", self.discontinuity_factor > 0, "must be > 0"),
            ("keep_discontinuity_from", self.keep_discontinuity_from >= 0, "must be >= 0"),
            ("far_side_colour_ratio", 0 < self.far_side_colour_ratio <= 1, "must be in (0, 1]"),
            ("far_side_colour_floor", self.far_side_colour_floor >= 0, "must be >= 0"),
            ("release_line_depth_jump", self.release_line_depth_jump >= 0, "must be >= 0"),
            ("release_line_colour_floor", self.release_line_colour_floor >= 0, "must be >= 0"),
            ("surface_order", self.surface_order in (0, 1, 2), "must be 0, 1 or 2"),
            ("smoothing_sigma", self.smoothing_sigma > 0, "must be > 0"),
            ("solver_tolerance", 0 < self.solver_tolerance < 1, "must be in (0, 1)"),
            ("solver_tolerance_start", self.solver_tolerance_start == 0
             or self.solver_tolerance <= self.solver_tolerance_start < 1,
             f"must be 0 (off) or in [solver_tolerance = {self.solver_tolerance!r}, 1)"),
            ("solver_tolerance_decay", 0 < self.solver_tolerance_decay <= 1, "must be in (0, 1]"),
            ("solver_max_iterations_per_camera", self.solver_max_iterations_per_camera >= 1, "must be >= 1"),
            ("freeze_max_change", 0 <= self.freeze_max_change < 1, "must be in [0, 1)"),
            ("num_sweep_threads", 1 <= self.num_sweep_threads <= 64, "must be in [1, 64]"),
            ("sigma_image_sq", self.sigma_image_sq > 0, "must be > 0"),
            ("sigma_lambda0_sq", self.sigma_lambda0_sq > 0, "must be > 0"),
            ("histogram_bin_width", self.histogram_bin_width in (1, 2, 4, 8, 16, 32), "must divide 256: 1, 2, 4, ..., 32"),
            ("histogram_threshold", 0 <= self.histogram_threshold < 1, "must be in [0, 1)"),
            ("redundancy_low", 0 < self.redundancy_low <= 1, "must be in (0, 1]"),
            ("redundancy_high", self.redundancy_high >= self.redundancy_low, "must be >= redundancy_low"),
            ("redundancy_overlap_px", self.redundancy_overlap_px >= 0, "must be >= 0"),
            ("export_data_tolerance", 0 <= self.export_data_tolerance < 1, "must be in [0, 1)"),
            ("export_max_depth_jump", 0 <= self.export_max_depth_jump, "must be >= 0"),
        ]
        for name, ok, why in checks:
            if not ok:
                raise ValueError(f"FusionOptions.{name} = {getattr(self, name)!r}: {why}")
        return self

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_assignments(cls, items, *, source: str = "--set", **values) -> "FusionOptions":
        """Options from ``FIELD=JSON`` strings (a bare word is a string), over ``values``; as :meth:`from_dict`."""
        values = dict(values)
        for item in items:
            name, sep, text = item.partition("=")
            if not sep:
                raise ValueError(f"{source}: {item!r} is not FIELD=VALUE")
            try:
                values[name] = json.loads(text)
            except json.JSONDecodeError:
                values[name] = text
        return cls.from_dict(values, source=source)

    @classmethod
    def from_dict(cls, values: dict, *, source: str = "config") -> "FusionOptions":
        """Options from a mapping (e.g. a JSON config); unknown keys are an error naming them."""
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise ValueError(f"{source}: unknown option(s) {', '.join(unknown)}")
        converted = {}
        for name, value in values.items():
            kind = type(known[name].default)
            if issubclass(kind, Enum):
                try:
                    value = kind(value)
                except ValueError:
                    raise ValueError(f"{source}: {name} = {value!r}: must be one of "
                                     f"{', '.join(m.value for m in kind)}") from None
            elif kind is bool:
                if not isinstance(value, bool):
                    raise ValueError(f"{source}: {name} = {value!r}: must be true or false")
            elif kind is int:
                if isinstance(value, bool) or not isinstance(value, int):
                    raise ValueError(f"{source}: {name} = {value!r}: must be an integer")
            elif kind is str:
                if not isinstance(value, str):
                    raise ValueError(f"{source}: {name} = {value!r}: must be a string")
            elif kind is float:
                if isinstance(value, bool) or not isinstance(value, (int, float)):
                    raise ValueError(f"{source}: {name} = {value!r}: must be a number")
                value = float(value)
            converted[name] = value
        try:
            return cls(**converted)  # checked on construction
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from None
