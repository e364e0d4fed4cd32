"""The depfusion zarr v3 store (layout 1): open a store, read the scene back, and record pipeline steps.

A store is a zarr v3 group (a directory ``OUT.zarr``) holding the validated
scene (cameras, images, pairwise matches with their triangulated points) and,
later, the per-iteration state of the fusion (thesis 2.1.4, 3.1: depth maps
Lambda, visibility maps V, discontinuities D, residuals, camera centres C and
repaired correspondences X per iteration). The full layout is in
``docs/storage.md``. A new store is written by :mod:`storage.ingest` (driven
by ``service.ingest.ingest``), a copy by :func:`storage.copying.copy_store`;
where a store lives (path, URL, zarr store object) is :mod:`storage.locations`.

Writing pipeline state is done step by step: a task writes its arrays with
:meth:`Store.write_array` (each array is built in ``_staging/`` and renamed
into place, so a reader never sees half an array) and then calls
:meth:`Store.commit`, which writes one small marker group ``commits/<step>``.
Markers are separate files, so concurrent tasks (dask workers, processes)
committing different steps never overwrite each other. A reader trusts only
arrays of committed steps (:meth:`Store.committed`, :meth:`Store.read_array`
with ``step=``).
"""

from __future__ import annotations

import json
import logging
import re
import shutil
import time
import uuid
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import zarr
import zarr.errors
from zarr.abc.store import Store as ZarrStore

from .errors import InputError, StoreError
from .locations import (
    _as_location,
    _LocalKeys,
    _memory_name,
    _replace_dir,
    _zarr_store,
    _ZarrKeys,
    is_url,
    same_location,
)
from .scene import Camera, Scene, load_scene

__all__ = [
    "LAYOUT",
    "StoreError",
    "Store",
    "open_store",
    "open_input",
    "state_path",
    "STATE_FIELDS",
    "is_url",
    "same_location",
]

log = logging.getLogger(__name__)

LAYOUT = 1
ATTRS_KEY = "depfusion"
COMMIT_KEY = "depfusion_commit"
# Chunks: every array is written whole by one task and read whole, so an image or map of up to
# IMAGE_CHUNK pixels a side is one chunk, a match list of up to MATCH_CHUNK rows too: zarr's cost
# per chunk, not the bytes, dominates a task's I/O with small tiles (docs/fusion.md). The limits keep
# a chunk of a large photo or match list at tens of MB for object stores.
IMAGE_CHUNK = 4096  # image and per-pixel state tiles are at most IMAGE_CHUNK x IMAGE_CHUNK
MATCH_CHUNK = 1 << 20  # rows per chunk of match lists
_RESERVED = ("_staging", "commits", "_job")
_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*$")  # path components and step names

#: Per-pixel state of one main camera per iteration (thesis 2.1.3, 3.1); dims ("y", "x").
STATE_FIELDS = {
    "depth": np.float32,  # z-depth lambda, eq. (2.1); NaN where undefined
    "visibility": np.uint8,  # 0 hidden, 1 visible interpolated, 2 visible data-supported
    "discontinuity": np.uint8,  # 0/1, thesis 3.4
    "residual": np.float32,  # depth residual, thesis 3.5
}


def state_path(iteration: int, name: str, camera: str | None = None) -> str:
    """Store path of a piece of per-iteration state.

    ``state_path(2, "depth", "cam03") == "state/it002/cam03/depth"``;
    ``state_path(2, "centres") == "state/it002/centres"``.
    """
    if isinstance(iteration, bool) or not isinstance(iteration, (int, np.integer)) or iteration < 0:
        raise ValueError(f"iteration must be a non-negative integer, got {iteration!r}")
    parts = ["state", f"it{int(iteration):03d}"]
    if camera is not None:
        parts.append(camera)
    parts.append(name)
    return _check_path("/".join(parts))


# ---------------------------------------------------------------------------
# small helpers


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _check_path(path: str) -> str:
    if not isinstance(path, str) or not path:
        raise ValueError(f"path must be a non-empty string like 'state/it000/cam/depth', got {path!r}")
    parts = path.strip("/").split("/")
    for part in parts:
        if not _NAME_RE.match(part) or part == "zarr.json":
            raise ValueError(f"path {path!r}: component {part!r} must match {_NAME_RE.pattern}")
    return "/".join(parts)


def _check_step(step: str) -> str:
    if not isinstance(step, str) or not _NAME_RE.match(step) or step == "zarr.json":
        raise ValueError(f"step_name {step!r} must match {_NAME_RE.pattern} (no '/'), e.g. 'it002.cam03.depth'")
    return step


def _json_ready(value, what: str):
    try:
        return json.loads(json.dumps(value, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be JSON-serialisable (no NaN): {exc}") from None


def _tile_chunks(shape: tuple[int, ...], dims: Sequence[str]) -> tuple[int, ...]:
    """Default chunks: IMAGE_CHUNK tiles over ("y", "x"), MATCH_CHUNK rows along other first axes."""
    chunks = []
    for i, (n, d) in enumerate(zip(shape, dims)):
        if d in ("y", "x"):
            chunks.append(min(n, IMAGE_CHUNK))
        elif i == 0:
            chunks.append(min(n, MATCH_CHUNK))
        else:
            chunks.append(n)
    return tuple(max(1, c) for c in chunks)


def _compressors(dtype: np.dtype):
    """Blosc LZ4 with byte shuffle for floating-point arrays, zarr's default (Zstandard) for the rest.

    LZ4 with shuffle writes float depth maps and point lists about twice as
    fast as Zstandard and smaller; Zstandard keeps images and label maps
    smaller (docs/fusion.md).
    """
    if np.dtype(dtype).kind == "f":
        return (zarr.codecs.BloscCodec(cname="lz4", clevel=5, shuffle="shuffle"),)
    return "auto"


def _put_array(group: zarr.Group, name: str, data: np.ndarray, dims: Sequence[str], chunks=None, attrs=None):
    data = np.ascontiguousarray(data)
    dims = tuple(dims)
    if len(dims) != data.ndim:
        raise ValueError(f"dims {dims} has {len(dims)} names for a {data.ndim}-D array {name!r}")
    chunks = tuple(chunks) if chunks is not None else _tile_chunks(data.shape, dims)
    if len(chunks) != data.ndim:
        raise ValueError(f"chunks {chunks} does not match the {data.ndim}-D array {name!r}")
    arr = group.create_array(
        name,
        shape=data.shape,
        dtype=data.dtype,
        chunks=chunks,
        compressors=_compressors(data.dtype),
        dimension_names=dims,
        attributes=attrs or {},
        overwrite=True,
    )
    if data.size:
        arr[...] = data
    return arr


def _is_depfusion_store(path: Path) -> bool:
    try:
        meta = json.loads((path / "zarr.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and isinstance(meta.get("attributes", {}).get(ATTRS_KEY), dict)


def _clear_zarr_target(zs, name: str, overwrite: bool, what: str) -> None:
    """Refuse (or, with overwrite, empty) an existing store at a URL."""
    kv = _ZarrKeys(zs)
    raw = kv.get("zarr.json")
    if raw is None and not kv.list_dir(""):
        return
    if not overwrite:
        raise StoreError(f"{name}: {what} = {name!r}: already exists; pass --overwrite to replace it")
    try:
        ok = isinstance(json.loads(raw or b"null").get("attributes", {}).get(ATTRS_KEY), dict)
    except (ValueError, AttributeError):
        ok = False
    if not ok:
        raise StoreError(f"{name}: {what} = {name!r}: exists and is not a depfusion store; refusing to replace it")
    kv.delete("zarr.json")  # first: the old store stops being a store before its arrays go
    for key in kv.list_dir(""):
        kv.delete_dir(key)
        kv.delete(key)


# ---------------------------------------------------------------------------
# the store


class Store:
    """An opened depfusion store. Use :func:`open_store` (or :func:`ingest`) to get one."""

    def __init__(self, path, group: zarr.Group, info: dict, mode: str, kv=None):
        #: a local :class:`Path`, or the URL (``s3://...``, ``file://...``, ``memory://...``) as a string
        self.path = path
        self.mode = mode
        self._root = group
        self._info = info
        self.local = isinstance(path, Path)
        #: whole small objects by key (commit markers, ``_job/`` records); see :mod:`storage.jobstate`
        self.kv = kv if kv is not None else _LocalKeys(path)

    @property
    def location(self) -> str:
        """The path or URL as a string: what :func:`open_store` takes to open this store again."""
        return str(self.path)

    def __repr__(self) -> str:
        return f"Store({str(self.path)!r}, mode={self.mode!r})"

    # -- scene content ----------------------------------------------------

    @property
    def info(self) -> dict:
        """The root ``depfusion`` attributes (a copy)."""
        return json.loads(json.dumps(self._info))

    @property
    def camera_ids(self) -> tuple[str, ...]:
        return tuple(self._info["camera_ids"])

    @property
    def main_cameras(self) -> tuple[str, ...] | None:
        main = self._info.get("main_cameras")
        return None if main is None else tuple(main)

    @property
    def bounds(self) -> np.ndarray | None:
        """(2, 3) world box [min; max] or None."""
        b = self._info.get("bounds")
        return None if b is None else np.asarray(b, dtype=np.float64)

    def camera_index(self, camera_id: str) -> int:
        try:
            return self.camera_ids.index(camera_id)
        except ValueError:
            raise KeyError(f"no camera {camera_id!r} in store {self.path}") from None

    def cameras(self) -> tuple[Camera, ...]:
        """The input cameras; ``Camera.image`` is the array path ``images/<id>`` inside the store."""
        K = self._root["cameras/K"][...]
        R = self._root["cameras/R"][...]
        C = self._root["cameras/C"][...]
        size = self._root["cameras/size"][...]
        return tuple(
            Camera(cid, f"images/{cid}", int(size[i, 0]), int(size[i, 1]), K[i], R[i], C[i])
            for i, cid in enumerate(self.camera_ids)
        )

    def read_image(self, camera_id: str) -> np.ndarray:
        """The image of a camera, ``(H, W, 3) uint8`` RGB."""
        self.camera_index(camera_id)
        return self._root[f"images/{camera_id}"][...]

    def pair_names(self) -> tuple[str, ...]:
        """Names ``<a>-<b>`` of the stored pairs, in scene order."""
        return tuple(self._info.get("pairs", ()))

    def _pair_group(self, name: str):
        """The zarr group of a stored pair; ``KeyError`` naming the stored ones when there is none."""
        if name not in self.pair_names():
            raise KeyError(f"no pair {name!r} in store {self.path} (has {list(self.pair_names())})")
        return self._root[f"pairs/{name}"]

    def pair_cameras(self, name: str) -> tuple[str, str]:
        """The two camera ids ``(a, b)`` of a stored pair, without reading its arrays."""
        a, b = self._pair_group(name).attrs["cameras"]
        return a, b

    def pair_size(self, name: str) -> int:
        """The number of matches of a stored pair, without reading its arrays."""
        g = self._pair_group(name)
        n = g.attrs.get("n_matches")
        return int(n) if n is not None else int(g["xi"].shape[0])

    def read_pair(self, name: str) -> tuple[tuple[str, str], np.ndarray, np.ndarray, np.ndarray]:
        """``((a, b), xi, xj, X)``: matches (N, 2) float32 in cameras a and b, points (N, 3) float64."""
        (a, b), xi, xj = self.read_matches(name)
        return (a, b), xi, xj, self.read_points(name)

    def read_matches(self, name: str) -> tuple[tuple[str, str], np.ndarray, np.ndarray]:
        """``((a, b), xi, xj)`` of :meth:`read_pair` without reading the points."""
        g = self._pair_group(name)
        a, b = g.attrs["cameras"]
        return (a, b), g["xi"][...], g["xj"][...]

    def read_points(self, name: str) -> np.ndarray:
        """The ingested points ``X`` (N, 3) float64 of :meth:`read_pair` without reading the matches."""
        return self._pair_group(name)["X"][...]

    # -- generic arrays and steps -------------------------------------------

    def exists(self, path: str) -> bool:
        return self._node(_check_path(path)) is not None

    def open_array(self, path: str) -> zarr.Array:
        """The zarr array at ``path`` (lazy; e.g. for ``dask.array.from_zarr``)."""
        path = _check_path(path)
        try:
            node = self._root[path]
        except KeyError:
            raise KeyError(f"no array {path!r} in store {self.path}") from None
        if not isinstance(node, zarr.Array):
            raise KeyError(f"{path!r} in store {self.path} is a group, not an array")
        return node

    def read_array(self, path: str, *, step: str | None = None) -> np.ndarray:
        """Read a whole array; with ``step``, refuse it unless that step is committed."""
        if step is not None and self.committed(step) is None:
            raise KeyError(f"step {step!r} is not committed in store {self.path}; {path!r} is not trusted")
        return self.open_array(path)[...]

    def write_array(
        self,
        path: str,
        array,
        *,
        dims: Sequence[str],
        chunks: Sequence[int] | None = None,
        attrs: dict | None = None,
        step: str | None = None,
    ) -> str:
        """Write ``array`` at ``path`` (e.g. ``state/it002/cam03/depth``), replacing any old one.

        The array is written completely under ``_staging/`` and then renamed
        into place, so readers see either the old or the new array. Missing
        parent groups are created. With ``step``, that step's commit marker
        is removed first: a re-run step is untrusted until committed again.

        Parameters
        ----------
        path : str
            Slash-separated store path; components match ``[A-Za-z0-9_][A-Za-z0-9_.-]*``.
        array : array_like
            Data, any shape and numeric/bool dtype.
        dims : sequence of str
            One dimension name per axis (zarr v3 ``dimension_names``).
        chunks : sequence of int, optional
            Default: 256x256 tiles over ("y", "x"), 65536 rows along a first list axis.
        attrs : dict, optional
            JSON attributes of the array.
        step : str, optional
            Step this array belongs to (uncommitted before writing).

        Returns
        -------
        path : str
            The normalised path.
        """
        self._writable()
        path = _check_path(path)
        if path.split("/")[0] in _RESERVED:
            raise ValueError(f"path {path!r} is reserved for the store's own bookkeeping")
        data = np.asarray(array)
        attrs = _json_ready(attrs or {}, "attrs")
        if isinstance(self._node(path), zarr.Group):
            raise ValueError(f"{path!r} in store {self.path} is a group; refusing to replace it by an array")
        if step is not None:
            self.uncommit(step)
        if not self.local:
            # no directory renames on object stores: write in place; the step's marker
            # (removed above) stays the only trust signal until the task commits again
            parent, _, name = path.rpartition("/")
            if parent:
                self._ensure_groups(parent)
            _put_array(self._root[parent] if parent else self._root, name, data, dims, chunks, attrs)
            return path
        staged = self.path / "_staging" / uuid.uuid4().hex
        try:
            _put_array(self._root["_staging"], staged.name, data, dims, chunks, attrs)
            if "/" in path:
                self._ensure_groups(path.rsplit("/", 1)[0])
            _replace_dir(staged, self.path / path, staged.parent)
        except BaseException:
            shutil.rmtree(staged, ignore_errors=True)
            raise
        log.debug("wrote %s %s %s into %s", path, data.shape, data.dtype, self.path)
        return path

    def commit(self, step_name: str, metadata: dict | None = None, *, arrays: Iterable[str] = ()) -> dict:
        """Record that ``step_name`` is complete, once its ``arrays`` are all written.

        Writes the marker group ``commits/<step_name>`` (its own zarr.json),
        so concurrent commits of different steps cannot overwrite each other.
        Committing again replaces the marker.

        Returns the record: ``{"step", "committed" (ISO time), "metadata", "arrays"}``.
        """
        self._writable()
        step = _check_step(step_name)
        metadata = _json_ready(metadata or {}, "metadata")
        arrays = [_check_path(a) for a in arrays]
        for a in arrays:
            if not self.exists(a):
                raise ValueError(f"cannot commit step {step!r}: array {a!r} does not exist in {self.path}")
        record = {"step": step, "committed": _now(), "metadata": metadata, "arrays": arrays}
        commits = self._root["commits"]
        try:
            commits.create_group(step, attributes={COMMIT_KEY: record})
        except (zarr.errors.ContainsGroupError, FileExistsError):
            commits[step].attrs.put({COMMIT_KEY: record})
        log.debug("committed step %s in %s", step, self.path)
        return record

    def uncommit(self, step_name: str) -> None:
        """Remove the marker of ``step_name`` (no error if it was not committed)."""
        self._writable()
        step = _check_step(step_name)
        self.kv.delete_dir(f"commits/{step}")

    def committed(self, step_name: str) -> dict | None:
        """The record of a committed step (see :meth:`commit`), or None."""
        step = _check_step(step_name)
        raw = self.kv.get(f"commits/{step}/zarr.json")
        if raw is None:
            return None
        try:
            meta = json.loads(raw)
        except ValueError:
            return None  # a marker being rewritten by another process: not trusted yet
        record = meta.get("attributes", {}).get(COMMIT_KEY) if isinstance(meta, dict) else None
        return record if isinstance(record, dict) else None

    def steps(self) -> dict[str, dict]:
        """All committed steps, name -> record, sorted by name."""
        out = {}
        for entry in self.kv.list_dir("commits"):
            if _NAME_RE.match(entry) and entry != "zarr.json":
                record = self.committed(entry)
                if record is not None:
                    out[entry] = record
        return out

    def clear_staging(self) -> int:
        """Delete leftovers in ``_staging/`` (arrays of tasks killed mid-write); returns how many.

        Only safe while no task writes, i.e. by the job holding the store's lock
        before or after its tasks run."""
        self._writable()
        if not self.local:
            return 0
        n = 0
        for entry in self.kv.list_dir("_staging"):
            if entry != "zarr.json":
                p = self.path / "_staging" / entry
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
                n += 1
        return n

    # -- internals ----------------------------------------------------------

    def _writable(self):
        if self.mode == "r":
            raise ValueError(f"store {self.path} is open read-only; open it with mode='r+' to write")

    def _node(self, path: str):
        try:
            return self._root[path]
        except KeyError:
            return None

    def _ensure_groups(self, path: str) -> None:
        group = self._root
        for part in path.split("/"):
            try:
                node = _child(group, part)
            except KeyError:
                try:
                    node = group.create_group(part)
                except (zarr.errors.ContainsGroupError, FileExistsError):
                    node = _child(group, part)  # created concurrently by another task
            if not isinstance(node, zarr.Group):
                raise ValueError(f"{node.path!r} in store {self.path} is an array, not a group")
            group = node


_HALF_WRITTEN_RETRIES = 50  # times 10 ms: how long a reader waits for another task's zarr.json


def _child(group, name: str):
    """``group[name]``, waiting while another task is still writing its ``zarr.json``.

    A store behind fsspec (``file://`` and other URLs) writes metadata files in
    place, so a task that creates a group a moment after another may read its
    ``zarr.json`` empty or half written (``JSONDecodeError``); it reads again
    for up to half a second. ``KeyError`` (no such node) is raised at once.
    """
    for attempt in range(_HALF_WRITTEN_RETRIES + 1):
        try:
            return group[name]
        except json.JSONDecodeError:
            if attempt == _HALF_WRITTEN_RETRIES:
                raise
            time.sleep(0.01)


def open_store(path, mode: str = "r", *, storage_options: dict | None = None) -> Store:
    """Open an existing depfusion store of layout :data:`LAYOUT`.

    Parameters
    ----------
    path : path-like, URL or zarr store
        The store directory (``OUT.zarr``), an fsspec URL (``s3://bucket/out.zarr``,
        ``file:///shared/out.zarr``; zarr's :class:`~zarr.storage.FsspecStore`), or a
        zarr store object such as :class:`zarr.storage.MemoryStore`.
    mode : {"r", "r+"}
        Read-only, or read and write (steps, state arrays).
    storage_options : dict, optional
        Passed to fsspec for a URL (credentials are better left to the
        filesystem's own configuration, which every worker also reads).

    Raises
    ------
    StoreError
        If ``path`` is not a depfusion store or has another layout version.
    """
    if mode not in ("r", "r+"):
        raise ValueError(f"mode must be 'r' or 'r+', got {mode!r}")
    location = _as_location(path)
    if not isinstance(location, Path):
        return _open_zarr_store(location, mode, storage_options)
    path = location
    meta_file = path / "zarr.json"
    if not meta_file.is_file():
        raise StoreError(f"{path}: (zarr.json) = missing: not a zarr v3 store, so not a depfusion store")
    info = _store_info(meta_file, meta_file.read_bytes())
    try:
        group = zarr.open_group(path, mode=mode)
    except (zarr.errors.BaseZarrError, OSError, ValueError) as exc:
        raise StoreError(f"{path}: (store) = {str(path)!r}: cannot open as zarr group: {exc}") from None
    return Store(path, group, info, mode)


def _store_info(meta_file, raw) -> dict:
    """The depfusion attributes of a store's root ``zarr.json`` (its bytes ``raw``), checked."""
    try:
        meta = json.loads(raw)
    except (ValueError, UnicodeDecodeError) as exc:
        raise StoreError(f"{meta_file}: (file) = {str(meta_file)!r}: not valid JSON: {exc}") from None
    except RecursionError:
        raise StoreError(f"{meta_file}: (file) = {str(meta_file)!r}: not valid JSON: nested too deeply") from None
    if not isinstance(meta, dict) or meta.get("node_type") != "group":
        kind = meta.get("node_type") if isinstance(meta, dict) else type(meta).__name__
        raise StoreError(f"{meta_file}: node_type = {kind!r}: a depfusion store is a zarr v3 group")
    info = meta.get("attributes", {}).get(ATTRS_KEY)
    if not isinstance(info, dict):
        raise StoreError(
            f"{meta_file}: attributes.{ATTRS_KEY} = {info!r}: not a depfusion store "
            "(make one with `depfusion ingest SCENE --out OUT.zarr`)"
        )
    _check_info(meta_file, info)
    return info


def _check_info(meta_file, info) -> None:
    layout = info.get("layout")
    if layout != LAYOUT:
        raise StoreError(
            f"{meta_file}: {ATTRS_KEY}.layout = {layout!r}: this depfusion reads layout {LAYOUT} only; "
            "re-create the store with `depfusion ingest SCENE --out OUT.zarr --overwrite`"
        )
    for key in ("camera_ids", "pairs"):
        if not isinstance(info.get(key), list):
            raise StoreError(f"{meta_file}: {ATTRS_KEY}.{key} = {info.get(key)!r}: must be a list")


def _open_zarr_store(location, mode: str, storage_options=None) -> Store:
    """open_store for a URL or a zarr store object: everything through the zarr store API."""
    zs = _zarr_store(location, mode, storage_options)
    name = location if isinstance(location, str) else _memory_name(location)
    kv = _ZarrKeys(zs)
    meta_file = f"{name}/zarr.json"
    try:
        raw = kv.get("zarr.json")
    except OSError as exc:
        raise StoreError(f"{meta_file}: (file) = {meta_file!r}: cannot read: {exc}") from None
    if raw is None:
        raise StoreError(f"{name}: (zarr.json) = missing: not a zarr v3 store, so not a depfusion store")
    info = _store_info(meta_file, raw)
    try:
        group = zarr.open_group(zs, mode=mode)
    except (zarr.errors.BaseZarrError, OSError, ValueError) as exc:
        raise StoreError(f"{name}: (store) = {name!r}: cannot open as zarr group: {exc}") from None
    return Store(name, group, info, mode, kv=kv)


def open_input(path) -> tuple[str, Scene | Store]:
    """Open a scene folder or a store: ``("scene", Scene)`` or ``("store", Store)`` (read-only).

    Raises
    ------
    InputError
        Naming the path if it is neither (or the scene is invalid, or the store of another layout).
    """
    if is_url(path) or isinstance(path, ZarrStore):
        return "store", open_store(path, mode="r")
    path = Path(path)
    if (path / "scene.json").is_file():
        return "scene", load_scene(path)
    if (path / "zarr.json").is_file():
        return "store", open_store(path, mode="r")
    what = "does not exist" if not path.exists() else "has neither scene.json nor zarr.json"
    raise InputError(f"{path}: (input) = {str(path)!r}: {what}; expected a scene folder or a depfusion store")
