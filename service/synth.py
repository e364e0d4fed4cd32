"""Synthetic scenes with exact ground truth, for testing the fusion.

``make_synthetic(name, out)`` builds one of the scenes of
:mod:`workers.synthetic.scenes` (or a caller's spec), renders textured views
with the kernels of :mod:`workers.synthetic`, writes the scene with ground
truth (:mod:`storage.synth`), runs the project's matcher
(:func:`service.match.match_scene`) on it and finally, if asked, perturbs the
written camera centres (the true ones stay in ``gt/cameras_true.json``). See
``docs/synthetic.md``.
"""

from __future__ import annotations

import inspect
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from depfusion.storage.errors import InputError
from depfusion.storage.scene import Camera, Scene, load_scene, write_scene
from depfusion.storage.synth import staged_directory, write_synthetic_scene
from depfusion.workers import synthetic as rd
from depfusion.workers.synthetic.scenes import SCENES, SyntheticSpec, scene_bounds, scene_spec, spec_cameras

log = logging.getLogger(__name__)

__all__ = ["SynthError", "make_synthetic", "perturb_written_centres", "write_colmap_copies"]


class SynthError(InputError):
    """Bad arguments to ``depfusion synth``; the message names the argument and its value."""


def _check_args(name, seed, perturb_centres, width, height, num_cameras, samples, threads, focal_factor=None):
    if not isinstance(name, SyntheticSpec) and name not in SCENES:
        raise SynthError(f"synth: name = {name!r}: unknown scene, choose one of {', '.join(SCENES)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise SynthError(f"synth: seed = {seed!r}: must be a non-negative integer")
    if not (isinstance(perturb_centres, (int, float)) and 0.0 <= perturb_centres < 1.0):
        raise SynthError(f"synth: perturb_centres = {perturb_centres!r}: must be a fraction in [0, 1)")
    for key, value, low in (("width", width, 16), ("height", height, 16), ("num_cameras", num_cameras, 2),
                            ("samples", samples, 1), ("threads", threads, 1)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise SynthError(f"synth: {key} = {value!r}: must be an integer >= {low}")
    if focal_factor is not None and (isinstance(focal_factor, bool) or not isinstance(focal_factor, (int, float, np.integer, np.floating))
                                     or not np.isfinite(focal_factor) or not 0.1 <= focal_factor <= 10.0):
        raise SynthError(f"synth: focal_factor = {focal_factor!r}: must be a number in [0.1, 10] (focal length / width)")


def _spec_and_count(name, seed, num_cameras):
    """The scene spec of ``name`` (a name or a :class:`SyntheticSpec`) and its number of cameras."""
    spec = name if isinstance(name, SyntheticSpec) else None
    if spec is not None and spec.views is not None:
        if num_cameras is not None and num_cameras != len(spec.views):
            raise SynthError(f"synth: num_cameras = {num_cameras!r}: scene {spec.name!r} places its own "
                             f"{len(spec.views)} cameras (give None)")
        return spec, len(spec.views)
    count = 6 if num_cameras is None else num_cameras
    _check_args(name, seed, 0.0, 16, 16, count, 1, 1)
    return (spec if spec is not None else scene_spec(name, seed=seed)), count


def _render_views(spec, rig, width, height, samples, seed, threads):
    """Images (uint8) and exact depth maps (float32) of every camera, rendered in ``threads`` threads."""

    def one(i):
        K, R, C = rig[i]
        img = rd.render(spec.primitives, spec.materials, K, R, C, width, height, samples=samples, seed=seed,
                        noise_seed=[seed, 3, i], background=spec.background, light=spec.light, ambient=spec.ambient)
        depth = rd.depth_map(spec.primitives, K, R, C, width, height)
        return img, depth

    with ThreadPoolExecutor(int(threads)) as pool:
        results = list(pool.map(one, range(len(rig))))
    return [r[0] for r in results], [r[1].astype(np.float32) for r in results]


def _match(root, spec):
    """Run the project's matcher on the written scene (with the spec's dark mask)."""
    try:
        from depfusion.service.match import match_scene
    except ImportError as exc:
        raise RuntimeError("depfusion.service.match.match_scene is not available; "
                           "make_synthetic(..., match=False) skips matching") from exc
    t1 = time.perf_counter()
    kwargs = {}
    if "dark_threshold" in inspect.signature(match_scene).parameters:
        kwargs["dark_threshold"] = spec.match_dark_threshold
    report = match_scene(root, **kwargs)
    log.info("synth %s: matched in %.2f s: %s", spec.name, time.perf_counter() - t1, report)


def perturb_written_centres(root, *, seed, length, perturb_cameras=None):
    """Move every camera centre of the scene written in ``root`` (or those of ``perturb_cameras``) by a
    seeded random vector of ``length`` (uniform direction), rewriting ``scene.json``.

    The vectors are drawn in camera order from ``default_rng([seed, 2])``, as
    :func:`make_synthetic` does after matching: applied to the unperturbed
    scene of the same seed, this gives the scene ``make_synthetic(...,
    perturb_centres=length / mean_depth)`` writes (``gt/info.json`` aside).
    """
    written = load_scene(root, check_files=False)
    rng = np.random.default_rng([int(seed), 2])
    moved = []
    for cam in written.cameras:
        v = rng.normal(size=3)
        v *= length / np.linalg.norm(v)
        if perturb_cameras is not None and cam.id not in perturb_cameras:
            v[:] = 0.0
        moved.append(Camera(cam.id, cam.image, cam.width, cam.height, cam.K, cam.R, cam.C + v))
    write_scene(Scene(root, tuple(moved), written.pairs, written.main_cameras, written.bounds, written.extra), root)


def _info(spec, depths, *, seed, width, height, samples, tolerance, perturb_centres):
    """The ``gt/info.json`` record of a rendered scene (``mean_depth`` over all gt pixels of all cameras)."""
    valid = np.concatenate([d[d > 0] for d in depths.values()])
    if valid.size == 0:
        raise RuntimeError(f"synthetic scene {spec.name!r}: no camera sees any surface")
    mean_depth = float(valid.astype(np.float64).mean())
    info = {
        "name": spec.name, "seed": int(seed), "width": int(width), "height": int(height), "num_cameras": len(depths),
        "supersampling": int(samples), "noise_sigma": 2.0 / 255.0, "mesh_tolerance": tolerance,
        "mean_depth": mean_depth, "perturb_centres": float(perturb_centres),
        "perturb_length": float(perturb_centres) * mean_depth,
    }
    if spec.description:
        info["description"] = spec.description
    return info


def make_synthetic(name, out, *, seed=0, perturb_centres=0.0, width=640, height=480, num_cameras=None,
                   match=True, overwrite=False, samples=2, threads=2, perturb_cameras=None, focal_factor=None) -> Scene:
    """Render the synthetic scene ``name`` with exact ground truth into the folder ``out``.

    Steps: build the analytic scene; render every camera (2x2 supersampled,
    textured, Lambertian, noise sigma 2/255) and its exact depth at pixel
    centres; triangulate the surfaces (chord deviation below
    ``spec.mesh_tolerance * spec.distance``); write scene and ground truth; run
    :func:`service.match.match_scene` (unless ``match=False``); then move each
    written camera centre by a seeded random vector of length
    ``perturb_centres * mean depth``. Everything is built in a temporary folder
    and renamed to ``out`` when complete.

    Parameters
    ----------
    name : {"castle", "relief", "vase"} or SyntheticSpec
        A named scene of :data:`workers.synthetic.scenes.SCENES`, or a scene spec of the caller's
        (e.g. ``benchmarks/testbed_scenes.py``).
    out : path of the scene folder to create (must be absent or empty unless ``overwrite``).
    seed : int, selects texture, image noise, relief geometry and the perturbation.
    perturb_centres : float in [0, 1), fraction of the mean depth.
    width, height : image size in pixels.
    num_cameras : int, optional
        Cameras on the arc (default 6). A spec with ``views`` places its own
        cameras: leave this ``None`` (or give ``len(spec.views)``).
    match : bool, run the matcher (``False`` only for tests of the renderer).
    overwrite : bool, replace a non-empty ``out``.
    samples : int, supersampling per pixel side.
    threads : int, threads rendering cameras in parallel.
    perturb_cameras : sequence of camera ids, optional
        Perturb only these centres (default: all). With the others exact, the
        supporting cameras fix the gauge and the raw centre error is a fair
        measure of 3.5.5; the random vectors are drawn for every camera in
        order either way, so a camera's perturbation does not depend on this.
    focal_factor : float in [0.1, 10], optional
        Focal length in pixels / ``width`` (default: the spec's
        ``focal_factor``, else 1.2, the default of
        :func:`workers.synthetic.cameras.arc_cameras`). Smaller shows the object smaller
        in the frame, with more background.

    Returns
    -------
    Scene, as loaded back from ``out``.
    """
    spec, num_cameras = _spec_and_count(name, seed, num_cameras)
    _check_args(spec if isinstance(name, SyntheticSpec) else name, seed, perturb_centres, width, height, num_cameras,
                samples, threads, focal_factor)
    out = Path(out)
    ids = [f"cam{i:02d}" for i in range(num_cameras)]
    if perturb_cameras is not None:
        unknown = sorted(set(perturb_cameras) - set(ids))
        if unknown:
            raise SynthError(f"synth: perturb_cameras = {list(perturb_cameras)!r}: unknown camera(s) {', '.join(unknown)}")
    rig = spec_cameras(spec, num_cameras, width, height, focal_factor)
    t0 = time.perf_counter()
    rendered, depth_list = _render_views(spec, rig, width, height, samples, seed, threads)
    images = dict(zip(ids, rendered))
    depths = dict(zip(ids, depth_list))
    t_render = time.perf_counter() - t0
    tolerance = spec.mesh_tolerance * spec.distance
    mesh = rd.scene_mesh(spec.primitives, spec.materials, tolerance=tolerance, seed=seed)
    log.info("synth %s: rendered %d cameras in %.2f s, mesh %d faces in %.2f s", spec.name, num_cameras, t_render,
             len(mesh[1]), time.perf_counter() - t0 - t_render)
    info = _info(spec, depths, seed=seed, width=width, height=height, samples=samples, tolerance=tolerance,
                 perturb_centres=perturb_centres)
    mean_depth = info["mean_depth"]
    bounds = scene_bounds(spec.primitives)
    cameras = tuple(Camera(cid, f"images/{cid}.png", width, height, K, R, C) for cid, (K, R, C) in zip(ids, rig))
    with staged_directory(out, overwrite=overwrite) as tmp:
        scene = Scene(tmp, cameras, (), None, bounds, {"comment": f"synthetic scene {spec.name!r}, seed {seed}"})
        write_synthetic_scene(tmp, scene, images, depths, mesh, {c.id: c.C for c in cameras}, info)
        if match:
            _match(tmp, spec)
        if perturb_centres > 0:
            perturb_written_centres(tmp, seed=seed, length=perturb_centres * mean_depth, perturb_cameras=perturb_cameras)
    return load_scene(out)


def _true_pair_points(scene, depths, per_pair, rng):
    """Per pair of ``scene``: (index a, index b, points of a's true depth map that b sees too)."""
    from depfusion.workers.evaluation import seen_in_view
    from depfusion.workers.geometry import back_project

    out = []
    for pair in scene.pairs:
        a, b = (scene.camera(c) for c in pair.cameras)
        rows, cols = np.nonzero(depths[a.id] > 0)
        take = rng.permutation(len(rows))[: 4 * int(per_pair)]
        X = back_project(a.K, a.R, a.C, np.column_stack([cols[take], rows[take]]), depths[a.id][rows[take], cols[take]])
        seen = seen_in_view(X, b.K, b.R, b.C, depths[b.id])
        out.append((scene.camera_index(a.id), scene.camera_index(b.id), X[seen]))
    return out


def write_colmap_copies(scene_root, *, colmap=None, colmap_dense=None, depth_noise: float = 0.0, seed: int = 0,
                        overwrite: bool = False, points_per_pair: int = 2000) -> list[Path]:
    """Write a synthetic scene also as a COLMAP sparse model and / or a COLMAP dense workspace.

    Parameters
    ----------
    scene_root : path
        A scene :func:`make_synthetic` wrote (its ``gt/depth`` is read).
    colmap : path, optional
        ``images/<id>.png`` and a text sparse model ``sparse/`` in COLMAP's
        pixel convention: ``depfusion import colmap COLMAP/sparse --images
        COLMAP/images`` gives back the scene's cameras.
    colmap_dense : path, optional
        A dense workspace (``storage.colmap_dense.write_dense_workspace``,
        text sparse model) whose ``stereo/depth_maps/*.geometric.bin`` are the
        **true** depth maps, times ``1 + depth_noise * N(0, 1)`` per pixel, and
        whose normal maps come from them (``workers.depth_maps.normal_map``).
        True depths rather than the matcher's: the matcher gives pairwise
        correspondences, not a depth map per camera, and the true maps stand
        for an ideal patch-match stereo; ``depth_noise`` makes them imperfect.
    depth_noise : float
        Relative standard deviation of the noise of the dense depth maps (>= 0, < 0.1).
    seed : int
        Seed of the noise and of the sparse points.
    overwrite : bool
        Replace a folder this function wrote before (never another folder).
    points_per_pair : int
        Sparse points per pair (true surface points both cameras see), with two-view tracks.

    Returns
    -------
    list of Path
        The folders written.
    """
    from depfusion.storage.colmap_dense import pair_tracks, write_colmap_model, write_dense_workspace
    from depfusion.storage.synth import read_gt_depth
    from depfusion.storage import images as image_io
    from depfusion.workers.depth_maps import normal_map

    if not (isinstance(depth_noise, (int, float)) and 0.0 <= depth_noise < 0.1):
        raise SynthError(f"synth: depth_noise = {depth_noise!r}: must be a fraction in [0, 0.1)")
    scene = load_scene(scene_root, check_files=False)
    images = {c.id: image_io.read_image(scene.path(c.image)) for c in scene.cameras}
    depths = {c.id: read_gt_depth(scene.root, c.id) for c in scene.cameras}
    rng = np.random.default_rng([int(seed), 7])
    points, tracks = pair_tracks(_true_pair_points(scene, depths, points_per_pair, rng), per_pair=points_per_pair,
                                 seed=int(seed))
    written = []
    if colmap is not None:
        written.append(write_colmap_model(colmap, scene.cameras, images, points, tracks, overwrite=overwrite))
    if colmap_dense is not None:
        noisy = {c: (d * (1.0 + depth_noise * rng.standard_normal(d.shape))).astype(np.float32) if depth_noise > 0
                 else d for c, d in depths.items()}
        noisy = {c: np.where(depths[c] > 0, d, 0).astype(np.float32) for c, d in noisy.items()}
        normals = {c.id: normal_map(c.K, noisy[c.id]) for c in scene.cameras}
        written.append(write_dense_workspace(colmap_dense, scene.cameras, images, noisy, normals, points, tracks,
                                             overwrite=overwrite, text=True))
    return written
