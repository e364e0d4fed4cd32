"""The Python API: ``fuse``, ``export`` and ``open_result`` (see ``depfusion.__init__``).

Each verb is the command of the same name without the command line: the
same store layout, the same checks and error messages
(``depfusion.storage.errors``), so a store made here is one the CLI
exports, reports and resumes, and the other way round.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from depfusion.service.fusion import FusionResult as Result
from depfusion.service.fusion import run_fusion
from depfusion.workers.options import FusionOptions

__all__ = ["FusedMaps", "Result", "export", "fuse", "open_result"]

PathLike = str | os.PathLike


def _options(options: FusionOptions | Mapping[str, Any] | None, iterations: int | None) -> FusionOptions:
    if options is None:
        options = FusionOptions()
    elif not isinstance(options, FusionOptions):
        options = FusionOptions.from_dict(dict(options), source="options")
    if iterations is not None:
        options = FusionOptions.from_dict({**options.to_dict(), "num_iterations": int(iterations)}, source="iterations")
    return options


def fuse(
    scene_or_store: PathLike,
    out: PathLike,
    *,
    options: FusionOptions | Mapping[str, Any] | None = None,
    client=None,
    iterations: int | None = None,
    main_cameras: list[str] | None = None,
    overwrite: bool = False,
) -> Result:
    """Fuse a scene's correspondences into per-camera depth and visibility maps (thesis ch. 3).

    Parameters
    ----------
    scene_or_store : path or URL
        A scene folder (``scene.json`` with images and matches, e.g. from
        ``depfusion import`` and ``depfusion match``), which is ingested into
        ``out``; or an ingested store, which is copied to ``out`` (fused in
        place when ``out`` is the same location).
    out : path or URL
        The store to write (zarr); it must not exist unless ``overwrite``.
    options : FusionOptions or mapping, optional
        Every constant (``docs/options.md``); a mapping is checked like a
        config file. Default: ``FusionOptions()``.
    client : distributed.Client or {"processes", "threads", "sync"}, optional
        Where the tasks run; default: local worker processes (maxflow holds
        the GIL, so threads would serialise the visibility step); "sync" runs
        them one by one in this process.
    iterations : int, optional
        Shorthand for ``options.num_iterations`` (3.7).
    main_cameras : list of str, optional
        The main cameras (3.2); default: chosen by ``options.camera_selection``.
    overwrite : bool
        Replace an existing depfusion store at ``out`` (never another folder).

    Returns
    -------
    Result
        ``store``, ``main`` (camera ids), ``iterations`` run, ``converged``
        (5.2), the per-iteration ``log`` and ``seconds``.
    """
    from depfusion.service.ingest import ingest
    from depfusion.storage.copying import copy_store
    from depfusion.storage.store import open_input, same_location

    opts = _options(options, iterations)
    kind, _ = open_input(scene_or_store)
    if kind == "scene":
        store = ingest(scene_or_store, out, overwrite=overwrite)
    elif not same_location(scene_or_store, out):
        store = copy_store(scene_or_store, out, overwrite=overwrite)
    else:
        store = out
    return run_fusion(store, opts, main_cameras=main_cameras, scheduler=client if client is not None else "processes")


def export(result_or_store: Result | PathLike, path: PathLike, *, format: str | None = None,
           overwrite: bool = False, points: bool = False) -> Path:
    """Write the fused surface (3.8) as a mesh, a point cloud or a COLMAP dense workspace.

    Parameters
    ----------
    result_or_store : Result or path or URL
        What ``fuse`` returned, or a fused store.
    path : path
        The file (``.ply``, ``.obj``, ``.wrl``, ``.glb``) or folder
        (``colmap-dense``) to write.
    format : str, optional
        Only when ``path`` has no suffix: ``ply``, ``obj``, ``wrl``, ``glb``
        or ``colmap-dense``.
    overwrite : bool
        Replace an existing file of that format.
    points : bool
        A coloured point cloud with normals instead of a mesh (``ply``).

    Returns
    -------
    Path
        What was written.
    """
    from depfusion.service.export import export as _export

    store = result_or_store.store if isinstance(result_or_store, Result) else result_or_store
    summary = _export(store, path, format=format, overwrite=overwrite, points=points)
    return Path(summary.path)


@dataclass(frozen=True)
class FusedMaps:
    """The fused state of a store after its last iteration, per main camera.

    Attributes
    ----------
    iteration : int
        The last committed iteration.
    main : tuple of str
        The main cameras, in the fusion's order.
    depth : dict of str to (H, W) float array
        Depth ``lambda`` along the optical axis (eq. 2.10); 0 where unknown.
    visibility : dict of str to (H, W) uint8 array
        Labels of 2.1.3: 0 hidden, 1 interpolated, 2 data-supported.
    cameras : dict of str to Camera
        Every camera (``K``, ``R``, ``C``; main centres as re-estimated, 3.5.5).
    """

    iteration: int
    main: tuple[str, ...]
    depth: dict[str, np.ndarray]
    visibility: dict[str, np.ndarray]
    cameras: dict


def open_result(store: Result | PathLike) -> FusedMaps:
    """Read the per-camera depth and visibility maps and the cameras of a fused store.

    Parameters
    ----------
    store : Result or path or URL
        A store ``fuse`` (or ``depfusion run``) finished.

    Returns
    -------
    FusedMaps
        numpy arrays per main camera and the cameras.
    """
    from depfusion.service.export import final_state, fusion_record
    from depfusion.service.state import cameras_at
    from depfusion.storage.store import open_store

    s = open_store(store.store if isinstance(store, Result) else store, "r")
    record = fusion_record(s)
    iteration, main = int(record["iterations"]), tuple(record["main_cameras"])
    states = {c: final_state(s, iteration, c) for c in main}
    return FusedMaps(iteration, main, {c: states[c][0] for c in main}, {c: states[c][1] for c in main},
                     cameras_at(s, iteration))
