"""Write a new store (layout 1) from a scene: cameras, images, and each pair's matches and points as given.

The matches and triangulated points of each pair are computed by the caller
(``service.ingest.ingest``) and handed to :meth:`SceneWriter.write_pair`;
this module only writes. :func:`writing_store` is a context manager: the
store appears at ``out`` only when the block ends without an exception.

* Local directory: the store is written to ``out.tmp-<pid>`` and renamed to
  ``out`` at the end (an old store ``out`` is replaced only then), so a failed
  ingest leaves nothing behind.
* URL or zarr store object: written in place, the root's ``depfusion``
  attributes last (until then ``open_store`` refuses it); on failure the root
  ``zarr.json`` is deleted.
"""

from __future__ import annotations

import logging
import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np
import zarr

from .errors import StoreError
from .images import read_image as _read_image_file
from .locations import _as_location, _memory_name, _zarr_store, _ZarrKeys
from .scene import FORMAT as SCENE_FORMAT
from .scene import Camera, Pair, Scene
from .store import (
    ATTRS_KEY,
    IMAGE_CHUNK,
    LAYOUT,
    Store,
    _clear_zarr_target,
    _is_depfusion_store,
    _json_ready,
    _now,
    _put_array,
)

__all__ = ["SceneWriter", "writing_store"]

log = logging.getLogger(__name__)


class SceneWriter:
    """The arrays of a store being ingested; :func:`writing_store` makes one.

    Call :meth:`write_cameras` first, then :meth:`write_image` for every
    camera and :meth:`write_pair` for every pair of the scene, in scene order.
    """

    def __init__(self, scene: Scene, root: zarr.Group, store: Store, location):
        self.scene = scene
        #: where the store will be once complete: the ``out`` path, or the URL / ``memory://`` name
        self.location = location
        self._root = root
        self._store = store
        self._counts: dict[str, int] = {}

    def write_cameras(self) -> None:
        """The ``cameras`` arrays K, R, C, size; creates the ``images`` and ``pairs`` groups."""
        cams = self.scene.cameras
        g = self._root.create_group("cameras")
        _put_array(g, "K", np.stack([c.K for c in cams]).astype(np.float64), ("camera", "row", "col"))
        _put_array(g, "R", np.stack([c.R for c in cams]).astype(np.float64), ("camera", "row", "col"))
        _put_array(g, "C", np.stack([np.reshape(c.C, 3) for c in cams]).astype(np.float64), ("camera", "xyz"))
        _put_array(g, "size", np.array([[c.width, c.height] for c in cams], dtype=np.int32), ("camera", "wh"))
        self._root.create_group("images")
        self._root.create_group("pairs")

    def write_image(self, cam: Camera) -> None:
        """Read the camera's image file from the scene folder and store it as ``images/<id>``."""
        img = _read_image_file(self.scene.path(cam.image))
        chunks = (min(img.shape[0], IMAGE_CHUNK), min(img.shape[1], IMAGE_CHUNK), 3)
        _put_array(self._root["images"], cam.id, img, ("y", "x", "channel"), chunks=chunks)
        log.info("ingest: image %s %dx%d", cam.id, img.shape[1], img.shape[0])

    def write_pair(self, pair: Pair, xi: np.ndarray, xj: np.ndarray, X: np.ndarray, kind: str) -> None:
        """Store a pair's matches ``xi, xj`` (N, 2) float32, points ``X`` (N, 3) and where the
        matches came from (``kind``: ``"matches"`` or ``"disparity"``) as ``pairs/<a>-<b>``."""
        a, b = pair.cameras
        ia, ib = self.scene.camera_index(a), self.scene.camera_index(b)
        attrs = {"cameras": [a, b], "from": kind, "n_matches": int(xi.shape[0])}
        pg = self._root["pairs"].create_group(pair.name, attributes=attrs)
        _put_array(pg, "xi", xi, ("match", "xy"))
        _put_array(pg, "xj", xj, ("match", "xy"))
        _put_array(pg, "X", np.asarray(X, dtype=np.float64), ("match", "xyz"))
        _put_array(pg, "cameras", np.array([ia, ib], dtype=np.int32), ("side",))
        self._counts[pair.name] = int(xi.shape[0])
        log.info("ingest: pair %s, %d matches from %s", pair.name, xi.shape[0], kind)

    def _finish(self) -> None:
        """The bookkeeping groups and the ``ingest`` commit."""
        scene, counts = self.scene, self._counts
        for name in ("state", "commits", "_staging", "_job"):
            self._root.create_group(name)
        self._store.commit(
            "ingest",
            {
                "source": self._store._info["source"],
                "n_cameras": len(scene.cameras),
                "n_pairs": len(scene.pairs),
                "n_matches": counts,
            },
            arrays=["cameras/K", "cameras/R", "cameras/C", "cameras/size"]
            + [f"images/{c}" for c in scene.camera_ids]
            + [f"pairs/{n}/{a}" for n in counts for a in ("xi", "xj", "X", "cameras")],
        )


def _root_info(scene: Scene, scene_root) -> dict:
    return {
        "layout": LAYOUT,
        "scene_format": SCENE_FORMAT,
        "created": _now(),
        "source": str(Path(scene_root).resolve()),
        "camera_ids": list(scene.camera_ids),
        "main_cameras": None if scene.main_cameras is None else list(scene.main_cameras),
        "bounds": None if scene.bounds is None else np.asarray(scene.bounds, dtype=float).tolist(),
        "pairs": [p.name for p in scene.pairs],
        "scene_extra": _json_ready(dict(scene.extra), "scene extra fields"),
    }


@contextmanager
def writing_store(scene: Scene, scene_root, out, *, overwrite: bool = False) -> Iterator[SceneWriter]:
    """A :class:`SceneWriter` for a new store ``out`` of the (validated) ``scene`` read from ``scene_root``.

    The store is complete (``ingest`` committed) and at ``out`` when the
    ``with`` block ends; an exception in the block leaves nothing behind (and
    an old store ``out`` as it was, locally).

    Raises
    ------
    StoreError
        ``out`` exists and ``overwrite`` is false, or it is neither a depfusion
        store nor an empty directory.
    """
    location = _as_location(out)
    if isinstance(location, Path):
        with _writing_local(scene, scene_root, location, overwrite) as writer:
            yield writer
    else:
        with _writing_zarr(scene, scene_root, location, overwrite) as writer:
            yield writer


def _check_local_target(out: Path, overwrite: bool) -> None:
    if out.exists() or out.is_symlink():
        if not overwrite:
            raise StoreError(f"{out}: --out = {str(out)!r}: already exists; pass --overwrite to replace it")
        if not (_is_depfusion_store(out) or (out.is_dir() and not any(out.iterdir()))):
            raise StoreError(
                f"{out}: --out = {str(out)!r}: exists and is not a depfusion store; refusing to replace it"
            )


def _move_into_place(tmp: Path, out: Path, old: Path) -> None:
    """Rename the complete store ``tmp`` to ``out``; an old ``out`` goes away only after that succeeded."""
    moved_old = False
    if out.exists() or out.is_symlink():
        os.rename(out, old)
        moved_old = True
    try:
        os.rename(tmp, out)
    except BaseException:
        if moved_old:
            os.rename(old, out)
        raise
    if moved_old:
        shutil.rmtree(old, ignore_errors=True)


@contextmanager
def _writing_local(scene: Scene, scene_root, out: Path, overwrite: bool) -> Iterator[SceneWriter]:
    _check_local_target(out, overwrite)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f"{out.name}.tmp-{os.getpid()}")
    old = out.with_name(f"{out.name}.old-{os.getpid()}")
    for stale in (tmp, old):
        if stale.exists():
            shutil.rmtree(stale)
    try:
        info = _root_info(scene, scene_root)
        root = zarr.open_group(tmp, mode="w-", attributes={ATTRS_KEY: info})
        writer = SceneWriter(scene, root, Store(tmp, root, info, "r+"), out)
        yield writer
        writer._finish()
        _move_into_place(tmp, out, old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("ingest: wrote store %s (%d cameras, %d pairs)", out, len(scene.cameras), len(scene.pairs))


@contextmanager
def _writing_zarr(scene: Scene, scene_root, location, overwrite: bool) -> Iterator[SceneWriter]:
    zs = _zarr_store(location, "r+")
    name = location if isinstance(location, str) else _memory_name(location)
    _clear_zarr_target(zs, name, overwrite, "--out")
    info = _root_info(scene, scene_root)
    try:
        root = zarr.open_group(zs, mode="w", attributes={"depfusion_incomplete": True})
        writer = SceneWriter(scene, root, Store(name, root, info, "r+", kv=_ZarrKeys(zs)), name)
        yield writer
        writer._finish()
        root.attrs.put({ATTRS_KEY: info})
    except BaseException:
        try:
            _ZarrKeys(zs).delete("zarr.json")
        except Exception:  # noqa: BLE001 - best effort; the store is not a depfusion store anyway
            pass
        raise
    log.info("ingest: wrote store %s (%d cameras, %d pairs)", name, len(scene.cameras), len(scene.pairs))
