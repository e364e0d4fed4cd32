"""Where a store lives: a local directory, an fsspec URL or a zarr store object, and its small objects by key.

:func:`is_url` and :func:`same_location` tell locations apart; ``_LocalKeys``
and ``_ZarrKeys`` read and write whole small objects (commit markers, job
records) of a local store or of any zarr store; ``_zarr_store`` opens the zarr
store behind a URL. In-memory stores (``zarr.storage.MemoryStore``) opened in
this process are named ``memory://<n>``.
"""

from __future__ import annotations

import errno
import itertools
import os
import re
import shutil
import uuid
import weakref
from datetime import datetime, timezone
from pathlib import Path

from zarr.abc.store import Store as ZarrStore

from .errors import StoreError

__all__ = ["is_url", "same_location"]

_URL_RE = re.compile(r"^[A-Za-z][A-Za-z0-9+.\-]*://")


def _replace_dir(src: Path, dst: Path, trash: Path) -> None:
    """Move directory ``src`` to ``dst``, replacing whatever ``dst`` held (local filesystems)."""
    for _ in range(20):
        try:
            os.rename(src, dst)
            return
        except OSError as exc:
            if exc.errno not in (errno.EEXIST, errno.ENOTEMPTY, errno.EISDIR, errno.ENOTDIR):
                raise
        old = trash / f"{uuid.uuid4().hex}.old"
        try:
            os.rename(dst, old)
        except FileNotFoundError:
            continue  # someone else moved it away; try again
        shutil.rmtree(old, ignore_errors=True)
    raise OSError(f"cannot move {src} to {dst}: it keeps reappearing")


def is_url(location) -> bool:
    """True for an fsspec URL such as ``s3://bucket/out.zarr`` or ``file:///data/out.zarr``."""
    return isinstance(location, str) and bool(_URL_RE.match(location))


def _as_location(location):
    """A local :class:`Path`, a URL string, or a zarr store object, from what the user gave."""
    if isinstance(location, ZarrStore):
        return location
    if isinstance(location, str) and is_url(location):
        if location.startswith("memory://") and location in _MEMORY:
            return _MEMORY[location]
        return location.rstrip("/")
    return Path(location)


def same_location(a, b) -> bool:
    """Whether two store locations (paths or URLs) name the same store."""
    a, b = _as_location(a), _as_location(b)
    if isinstance(a, Path) and isinstance(b, Path):
        return a.resolve() == b.resolve()
    return a is b if isinstance(a, ZarrStore) or isinstance(b, ZarrStore) else str(a) == str(b)


#: In-memory stores opened in this process, by their ``memory://<n>`` name (unit tests, in-process runs).
_MEMORY: "weakref.WeakValueDictionary[str, ZarrStore]" = weakref.WeakValueDictionary()
_MEMORY_IDS = itertools.count()


def _memory_name(zstore) -> str:
    for name, obj in list(_MEMORY.items()):
        if obj is zstore:
            return name
    name = f"memory://store{next(_MEMORY_IDS)}"
    _MEMORY[name] = zstore
    return name


class _LocalKeys:
    """Small whole-file objects of a local store (commit markers, job records), by key."""

    def __init__(self, root: Path):
        self.root = Path(root)

    def get(self, key: str) -> bytes | None:
        try:
            return (self.root / key).read_bytes()
        except (FileNotFoundError, NotADirectoryError, IsADirectoryError):
            return None

    @staticmethod
    def _tmp(path: Path, data: bytes) -> Path:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.partial")
        tmp.write_bytes(data)
        return tmp

    def put(self, key: str, data: bytes) -> None:
        """Atomically replace (temp file + rename)."""
        path = self.root / key
        os.replace(self._tmp(path, data), path)

    def put_new(self, key: str, data: bytes) -> bool:
        """Create ``key`` only if it does not exist (atomic: hard link); False if it existed."""
        path = self.root / key
        tmp = self._tmp(path, data)
        try:
            os.link(tmp, path)
            return True
        except FileExistsError:
            return False
        finally:
            tmp.unlink(missing_ok=True)

    def delete(self, key: str) -> None:
        (self.root / key).unlink(missing_ok=True)

    def mtime(self, key: str) -> float | None:
        """When ``key`` was last written, by the clock of the filesystem that holds it."""
        try:
            return (self.root / key).stat().st_mtime
        except (FileNotFoundError, NotADirectoryError):
            return None

    def delete_dir(self, prefix: str) -> None:
        shutil.rmtree(self.root / prefix, ignore_errors=True)

    def list_dir(self, prefix: str) -> list[str]:
        try:
            return sorted(os.listdir(self.root / prefix))
        except (FileNotFoundError, NotADirectoryError):
            return []


class _ZarrKeys:
    """The same operations through any zarr store (fsspec URL, MemoryStore)."""

    def __init__(self, zstore: ZarrStore):
        self.zs = zstore

    @staticmethod
    def _sync(coro):
        from zarr.core.sync import sync

        return sync(coro)

    @staticmethod
    def _buffer(data: bytes):
        from zarr.core.buffer import default_buffer_prototype

        return default_buffer_prototype().buffer.from_bytes(data)

    def get(self, key: str) -> bytes | None:
        from zarr.core.buffer import default_buffer_prototype

        try:
            buf = self._sync(self.zs.get(key, prototype=default_buffer_prototype()))
        except (FileNotFoundError, KeyError):
            return None
        return None if buf is None else buf.to_bytes()

    def put(self, key: str, data: bytes) -> None:
        self._sync(self.zs.set(key, self._buffer(data)))

    def put_new(self, key: str, data: bytes) -> bool:
        """Create ``key`` if absent, then read it back: False when another writer's object is there.

        Object stores have no portable exclusive create, so two writers racing within
        the same instant can both see their own write; see docs/storage.md."""
        self._sync(self.zs.set_if_not_exists(key, self._buffer(data)))
        return self.get(key) == data

    def delete(self, key: str) -> None:
        try:
            self._sync(self.zs.delete(key))
        except FileNotFoundError:
            pass

    def delete_dir(self, prefix: str) -> None:
        self._sync(self.zs.delete_dir(prefix))

    def mtime(self, key: str) -> float | None:
        """When ``key`` was last written, as the store's filesystem reports it (fsspec's ``info``:
        ``mtime``, ``LastModified``, ``updated`` or ``created``); None where it reports none
        (e.g. zarr's MemoryStore)."""
        fs, base = getattr(self.zs, "fs", None), getattr(self.zs, "path", "")
        if fs is None or not hasattr(fs, "_info"):
            return None
        try:
            info = self._sync(fs._info(f"{base.rstrip('/')}/{key}" if base else key))
        except (FileNotFoundError, OSError, KeyError, ValueError):
            return None
        for name in ("mtime", "LastModified", "last_modified", "updated", "created"):
            value = info.get(name)
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                return float(value)
            if isinstance(value, str):
                try:
                    value = datetime.fromisoformat(value.replace("Z", "+00:00"))
                except ValueError:
                    continue
            if isinstance(value, datetime):
                return (value if value.tzinfo else value.replace(tzinfo=timezone.utc)).timestamp()
        return None

    def list_dir(self, prefix: str) -> list[str]:
        async def listing():
            return [k async for k in self.zs.list_dir(prefix)]

        try:
            return sorted(self._sync(listing()))
        except FileNotFoundError:
            return []

    def list_prefix(self, prefix: str) -> list[str]:
        async def listing():
            return [k async for k in self.zs.list_prefix(prefix)]

        return sorted(self._sync(listing()))


def _zarr_store(location, mode: str, storage_options=None) -> ZarrStore:
    """The zarr store object behind a URL or store object (not for local paths)."""
    if isinstance(location, ZarrStore):
        return location if mode != "r" or location.read_only else location.with_read_only(True)
    from zarr.storage import FsspecStore

    options = dict(storage_options or {})
    if location.startswith(("file://", "local://")):
        options.setdefault("auto_mkdir", True)  # fsspec's local filesystem does not create parents otherwise
    try:
        return FsspecStore.from_url(location, storage_options=options or None, read_only=(mode == "r"))
    except (ImportError, ValueError, OSError, TypeError) as exc:
        raise StoreError(f"{location}: (store) = {location!r}: cannot open the URL with fsspec: {exc}") from None
