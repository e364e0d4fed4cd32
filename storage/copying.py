"""Copy a depfusion store, e.g. to fuse into a new output without touching the input store."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import zarr

from .errors import StoreError
from .locations import _as_location, _memory_name, _replace_dir, _zarr_store, _ZarrKeys
from .store import _clear_zarr_target, _is_depfusion_store, open_store

__all__ = ["copy_store"]


def copy_store(src, dst, *, overwrite: bool = False) -> Path:
    """Copy a depfusion store to ``dst`` (staged, then renamed), e.g. to fuse into a new output.

    Either side may be a URL; then the objects are copied one by one, the root
    ``zarr.json`` last (job records in ``_job/`` are not copied)."""
    src_store = open_store(src)
    dst = _as_location(dst)
    if not (src_store.local and isinstance(dst, Path)):
        src_kv = src_store.kv if not src_store.local else _ZarrKeys(zarr.storage.LocalStore(src_store.path, read_only=True))
        if isinstance(dst, Path):
            dst.mkdir(parents=True, exist_ok=True)
            zs, name = zarr.storage.LocalStore(dst), dst
        else:
            zs = _zarr_store(dst, "r+")
            name = dst if isinstance(dst, str) else _memory_name(dst)
        _clear_zarr_target(zs, str(name), overwrite, "(output)")
        out = _ZarrKeys(zs)
        for key in src_kv.list_prefix(""):
            if key != "zarr.json" and not key.startswith(("_job/", "_staging/")):
                out.put(key, src_kv.get(key))
        for key in ("_job/zarr.json", "_staging/zarr.json", "zarr.json"):
            raw = src_kv.get(key) or json.dumps({"zarr_format": 3, "node_type": "group", "attributes": {}}).encode()
            out.put(key, raw)
        return name
    if dst.exists():
        if not overwrite:
            raise StoreError(f"{dst}: (output) = {str(dst)!r}: exists; pass --overwrite to replace it")
        if not (_is_depfusion_store(dst) or (dst.is_dir() and not any(dst.iterdir()))):
            raise StoreError(f"{dst}: (output) = {str(dst)!r}: exists and is not a depfusion store; refusing to replace it")
    tmp = dst.with_name(f"{dst.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        shutil.copytree(src_store.path, tmp)
        if dst.exists():
            _replace_dir(tmp, dst, tmp.parent)
        else:
            os.replace(tmp, dst)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dst
