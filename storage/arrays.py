"""Reading ``.npy`` and ``.npz`` files of untrusted origin (pair files, disparity maps).

``numpy.load`` allocates the array a header declares before it reads the
data, so a 100-byte file that claims a shape of ``(2**40, 2)`` asks for
terabytes; and ``np.load`` of a damaged zip raises ``zipfile.BadZipFile``.
Here every header is read first and checked against the bytes the file
(or zip member) really holds and against the dtypes the caller accepts, and
only then is the array read, without pickles. Every failure is an
:class:`ArrayFileError` whose message says why (the caller names the file).
"""

from __future__ import annotations

import io
import zipfile
import zlib
from pathlib import Path

import numpy as np
from numpy.lib import format as npformat

from .errors import InputError

__all__ = ["ArrayFileError", "MAX_ARRAY_BYTES", "load_npy", "load_npz"]

#: The largest array read from one file (or zip member): 2 GiB.
MAX_ARRAY_BYTES = 1 << 31
_MAX_HEADER = 10000  # numpy's own limit for a trusted header


class ArrayFileError(InputError):
    """An array file that cannot be read; the message says why (without the file name)."""


def _header(fp, available: int, kinds: str):
    """Shape, dtype and Fortran order of the ``.npy`` stream ``fp`` holding ``available`` bytes."""
    try:
        version = npformat.read_magic(fp)
        if version == (1, 0):
            shape, fortran, dtype = npformat.read_array_header_1_0(fp, max_header_size=_MAX_HEADER)
        elif version == (2, 0):
            shape, fortran, dtype = npformat.read_array_header_2_0(fp, max_header_size=_MAX_HEADER)
        else:
            raise ArrayFileError(f"unsupported .npy version {version}")
    except (ValueError, EOFError, SyntaxError, TypeError, OverflowError, MemoryError, RecursionError) as exc:
        raise ArrayFileError(f"not a readable .npy header ({str(exc)[:120]})") from None
    if dtype.hasobject:
        raise ArrayFileError(f"dtype {dtype}: holds Python objects (pickles)")
    if dtype.kind not in kinds or dtype.fields is not None or dtype.subdtype is not None:
        raise ArrayFileError(f"dtype {dtype}: must be {_kind_names(kinds)}")
    count = 1
    for n in shape:
        count *= int(n)
    size = count * dtype.itemsize
    if size > MAX_ARRAY_BYTES:
        raise ArrayFileError(f"shape {shape}: {size} bytes, more than the {MAX_ARRAY_BYTES} read from one file")
    data = available - fp.tell()
    if size != data:
        raise ArrayFileError(f"shape {shape} {dtype}: needs {size} bytes of data, the file holds {data}")
    return shape, dtype, fortran


def _kind_names(kinds: str) -> str:
    if set(kinds) == set("fiu"):
        return "numeric (floating-point or integer)"
    names = {"f": "floating-point", "i": "integer", "u": "unsigned integer", "b": "boolean"}
    return " or ".join(names[k] for k in kinds)


def _read(fp, shape, dtype, fortran) -> np.ndarray:
    count = 1
    for n in shape:
        count *= int(n)
    buf = fp.read(count * dtype.itemsize)
    arr = np.frombuffer(buf, dtype=dtype, count=count).copy()
    return arr.reshape(shape[::-1]).transpose() if fortran else arr.reshape(shape)


def load_npy(path, *, kinds: str = "fiu") -> np.ndarray:
    """The array of a ``.npy`` file whose dtype kind is one of ``kinds``, checked before it is read."""
    path = Path(path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as fp:
            shape, dtype, fortran = _header(fp, size, kinds)
            return _read(fp, shape, dtype, fortran)
    except OSError as exc:
        raise ArrayFileError(f"cannot read ({exc.strerror or exc})") from None


def load_npz(path, *, kinds: str = "fiu") -> dict[str, np.ndarray]:
    """Every array of a ``.npz`` file (stored or deflated members), each checked as :func:`load_npy`.

    A member's declared size is compared with the uncompressed size the zip
    directory gives and then with the bytes it really inflates to, so neither
    a lying header nor a lying directory makes it read more than it holds.
    """
    path = Path(path)
    out: dict[str, np.ndarray] = {}
    try:
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                if not info.filename.endswith(".npy") or info.is_dir():
                    continue
                name = info.filename[:-4]
                if info.file_size > MAX_ARRAY_BYTES + _MAX_HEADER:
                    raise ArrayFileError(f"array {name!r}: {info.file_size} bytes, more than {MAX_ARRAY_BYTES}")
                with zf.open(info) as member:
                    head = io.BytesIO(member.read(min(info.file_size, _MAX_HEADER + 16)))
                    try:
                        shape, dtype, fortran = _header(head, info.file_size, kinds)
                    except ArrayFileError as exc:
                        raise ArrayFileError(f"array {name!r}: {exc}") from None
                    rest = member.read(info.file_size - len(head.getvalue()) + 1)
                data = io.BytesIO(head.getvalue()[head.tell():] + rest)
                if len(data.getvalue()) != info.file_size - head.tell():
                    raise ArrayFileError(f"array {name!r}: the member does not hold the bytes its zip entry says")
                out[name] = _read(data, shape, dtype, fortran)
    except ArrayFileError:
        raise
    except OSError as exc:
        raise ArrayFileError(f"cannot read: {exc.strerror or exc}") from None
    except (zipfile.BadZipFile, zipfile.LargeZipFile, NotImplementedError, EOFError, RuntimeError, ValueError,
            zlib.error) as exc:
        raise ArrayFileError(f"damaged zip: {exc}") from None
    return out
