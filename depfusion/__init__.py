"""depfusion: depth-map fusion (Tylecek 2008) as a dask service, and its Python API.

Three verbs, like Open3D's TSDF volume::

    import depfusion
    result = depfusion.fuse("scene_dir", "out.zarr")       # ingest + fuse (thesis ch. 3)
    depfusion.export(result, "mesh.ply")                   # triangulate + texture (3.8)
    maps = depfusion.open_result("out.zarr")               # per-camera numpy arrays

The packages: ``depfusion.storage`` (everything that reads or writes),
``depfusion.workers`` (the pure kernels, one thesis step each) and
``depfusion.service`` (orchestration: tasks, jobs, CLI).
"""

from importlib.metadata import PackageNotFoundError, version as _version

from depfusion.api import FusedMaps, Result, export, fuse, open_result

try:
    __version__ = _version("depfusion")
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"

__all__ = ["FusedMaps", "Result", "__version__", "export", "fuse", "open_result"]
