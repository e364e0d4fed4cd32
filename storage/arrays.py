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

#: The largest array read from one file (or zip member): 1 GiB, e.g. 134 million matches of a pair.
MAX_ARRAY_BYTES = 1 << 30
_MAX_HEADER = 10000  # numpy's own limit for a trusted header


class ArrayFileError(InputError):
    """An array file that cannot be read; the message says why (without the file name)."""


def _header(fp, available: int, kinds: str):
    """Shape, dtype, Fortran order and data bytes of the ``.npy`` stream ``fp`` holding ``available`` bytes."""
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
    if any(int(n) < 0 for n in shape):
        raise ArrayFileError(f"shape {shape}: a negative side")
    size = int(np.prod(shape, dtype=object)) * dtype.itemsize
    if size > MAX_ARRAY_BYTES:
        raise ArrayFileError(f"shape {shape}: {size} bytes, more than the {MAX_ARRAY_BYTES} read from one file")
    data = available - fp.tell()
    if size != data:
        raise ArrayFileError(f"shape {shape} {dtype}: needs {size} bytes of data, the file holds {data}")
    return shape, dtype, fortran, size


def _kind_names(kinds: str) -> str:
    if set(kinds) == set("fiu"):
        return "numeric (floating-point or integer)"
    names = {"f": "floating-point", "i": "integer", "u": "unsigned integer", "b": "boolean"}
    return " or ".join(names[k] for k in kinds)


def _array(buf: bytearray, shape, dtype, fortran) -> np.ndarray:
    arr = np.frombuffer(buf, dtype=dtype)  # (writable, and no copy: the buffer is the array's)
    return arr.reshape(shape[::-1]).transpose() if fortran else arr.reshape(shape)


def _fill(fp, buf: bytearray, start: int = 0) -> None:
    """Read exactly the rest of ``buf`` from ``fp``, and refuse a stream holding more."""
    view = memoryview(buf)
    pos = start
    while pos < len(buf):
        n = fp.readinto(view[pos:])
        if not n:
            raise ArrayFileError(f"the data ends after {pos} of {len(buf)} bytes")
        pos += n
    if fp.read(1):
        raise ArrayFileError(f"more than the {len(buf)} bytes of data the header says")


def load_npy(path, *, kinds: str = "fiu") -> np.ndarray:
    """The array of a ``.npy`` file whose dtype kind is one of ``kinds``, checked before it is read."""
    path = Path(path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as fp:
            shape, dtype, fortran, nbytes = _header(fp, size, kinds)
            buf = bytearray(nbytes)
            _fill(fp, buf)
            return _array(buf, shape, dtype, fortran)
    except OSError as exc:
        raise ArrayFileError(f"cannot read ({exc.strerror or exc})") from None


def load_npz(path, *, kinds: str = "fiu") -> dict[str, np.ndarray]:
    """Every array of a ``.npz`` file (stored or deflated members), each checked as :func:`load_npy`.

    A member's declared size is compared with the uncompressed size the zip
    directory gives, and its data is read into an array of that size that
    refuses a byte more, so neither a lying header nor a lying directory
    makes it hold more than the header's array.
    """
    path = Path(path)
    out: dict[str, np.ndarray] = {}
    try:
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                if not info.filename.endswith(".npy") or info.is_dir():
                    continue
                out[info.filename[:-4]] = _member(zf, info, kinds)
    except ArrayFileError:
        raise
    except OSError as exc:
        raise ArrayFileError(f"cannot read: {exc.strerror or exc}") from None
    except (zipfile.BadZipFile, zipfile.LargeZipFile, NotImplementedError, EOFError, RuntimeError, ValueError,
            zlib.error) as exc:
        raise ArrayFileError(f"damaged zip: {exc}") from None
    return out


def _member(zf: zipfile.ZipFile, info: zipfile.ZipInfo, kinds: str) -> np.ndarray:
    name = info.filename[:-4]
    with zf.open(info) as member:
        head = io.BytesIO(member.read(min(info.file_size, _MAX_HEADER + 16)))
        try:
            shape, dtype, fortran, nbytes = _header(head, info.file_size, kinds)
            buf = bytearray(nbytes)
            rest = head.getvalue()[head.tell():]
            buf[: len(rest)] = rest
            _fill(member, buf, len(rest))
        except ArrayFileError as exc:
            raise ArrayFileError(f"array {name!r}: {exc}") from None
    return _array(buf, shape, dtype, fortran)
