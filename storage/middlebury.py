"""Import a Middlebury multi-view stereo calibration (``*_par.txt``) as a scene.

The Middlebury multi-view data (Seitz, Curless, Diebel, Scharstein, Szeliski,
CVPR 2006) ships one camera file per set::

    47
    templeR0001.png k11 k12 k13 k21 k22 k23 k31 k32 k33 r11 r12 ... r33 t1 t2 t3
    ...

with ``P = K [R | t]``, image origin top-left, x right, y down, which is our
convention (thesis eq. (2.10), ``P = K R [I | -C]``) with ``C = -R^T t``.

This module also holds the small helpers both importers share (camera id
sanitising, image copying, the staged atomic output folder); see
``docs/importers.md``.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from .errors import InputError
from .importing import (
    ImportOutputError,
    _check_K,
    _rotation_error,
    copy_image,
    orthonormalise,
    source_file,
    staged_scene_dir,
    unique_camera_ids,
)
from .scene import MAX_MAGNITUDE, Camera, Scene, load_scene, write_scene

__all__ = [
    "MiddleburyError",
    "ImportOutputError",
    "import_middlebury",
    "read_par_file",
    "read_bounding_box",
]

log = logging.getLogger(__name__)

CREDIT = (
    "Middlebury multi-view stereo data: S. M. Seitz, B. Curless, J. Diebel, D. Scharstein, "
    "R. Szeliski, 'A Comparison and Evaluation of Multi-View Stereo Reconstruction Algorithms', "
    "CVPR 2006 (https://vision.middlebury.edu/mview/)"
)

#: |R^T R - I| up to which a rotation is re-orthonormalised (with a warning) instead of refused.
ROTATION_REPAIR_TOLERANCE = 1e-4
#: |R^T R - I| below which a rotation is kept silently (after re-orthonormalising anyway).
ROTATION_SILENT_TOLERANCE = 1e-9


class MiddleburyError(InputError):
    """A Middlebury camera file, README or image that cannot be used."""


# ---------------------------------------------------------------------------
# Middlebury


_VIEW_RE = re.compile(r"(\d+)$")


def _view_number(name: str) -> int | None:
    m = _VIEW_RE.search(Path(name).stem)
    return int(m.group(1)) if m else None


def read_par_file(par_file) -> list[dict]:
    """Parse a Middlebury ``*_par.txt``.

    Returns
    -------
    list of dict
        One per camera line, with ``line`` (1-based line number), ``name``,
        ``view`` (trailing digits of the stem, or None), ``K`` (3, 3),
        ``R`` (3, 3, re-orthonormalised), ``t`` (3,) and ``C`` (3,) = ``-R^T t``.

    Raises
    ------
    MiddleburyError
        Naming the file, the line number and the bad value.
    """
    par_file = Path(par_file)
    rows = _camera_lines(par_file)
    out = []
    repaired, worst = 0, 0.0
    names: dict[str, int] = {}
    for line_no, ln in rows:
        row, err = _camera_row(par_file, line_no, ln, names)
        if err > ROTATION_SILENT_TOLERANCE:
            repaired += 1
            worst = max(worst, err)
        out.append(row)
    if repaired:
        log.warning(
            "%s: re-orthonormalised %d rotation(s) by SVD (largest |R^T R - I| = %.2e)",
            par_file,
            repaired,
            worst,
        )
    return out


def _camera_lines(par_file: Path) -> list[tuple[int, str]]:
    """The ``(line number, text)`` of the camera lines of a par file, their count checked."""
    if not par_file.is_file():
        raise MiddleburyError(f"{par_file}: par file is missing")
    try:
        text = par_file.read_text()
    except UnicodeDecodeError:
        raise MiddleburyError(f"{par_file}: not a text file") from None
    lines = text.splitlines()
    numbered = [(i + 1, ln) for i, ln in enumerate(lines) if ln.strip()]
    if not numbered:
        raise MiddleburyError(f"{par_file}: file is empty, expected a camera count on line 1")
    first_no, first = numbered[0]
    try:
        count = int(first.strip())
    except ValueError:
        raise MiddleburyError(f"{par_file}: line {first_no}: camera count = {first.strip()!r}: not an integer") from None
    rows = numbered[1:]
    if count != len(rows):
        raise MiddleburyError(
            f"{par_file}: line {first_no}: camera count = {count}: the file has {len(rows)} camera line(s)"
        )
    return rows


def _camera_row(par_file: Path, line_no: int, ln: str, names: dict[str, int]) -> tuple[dict, float]:
    """One camera line as :func:`read_par_file` returns it, and its rotation's ``|R^T R - I|``.

    ``names`` (image name -> line number, of the lines before) gets this line's name."""
    fields = ln.split()
    where = f"{par_file}: line {line_no}"
    if len(fields) != 22:
        raise MiddleburyError(
            f"{where}: {ln.strip()[:80]!r}: has {len(fields)} fields, expected 22 "
            "(name, 9 of K, 9 of R, 3 of t)"
        )
    name = fields[0]
    if name in names:
        raise MiddleburyError(f"{where}: image = {name!r}: duplicate of line {names[name]}")
    names[name] = line_no
    v = _numbers(fields[1:], where)
    K = v[0:9].reshape(3, 3)
    R = v[9:18].reshape(3, 3)
    t = v[18:21]
    _check_K(K, f"{where} ({name})", error=MiddleburyError)
    err = _rotation_error(R)
    if not err < ROTATION_REPAIR_TOLERANCE:
        raise MiddleburyError(
            f"{where} ({name}): R = {R.tolist()}: not a rotation, |R^T R - I| = {err:.2e} "
            f"> {ROTATION_REPAIR_TOLERANCE:g}"
        )
    det = float(np.linalg.det(R))
    if det < 0:
        raise MiddleburyError(f"{where} ({name}): R = {R.tolist()}: not a rotation, det(R) = {det:.6f}")
    R = orthonormalise(R)
    row = {"line": line_no, "name": name, "view": _view_number(name), "K": K, "R": R, "t": t, "C": -R.T @ t}
    return row, err


def _numbers(tokens, where: str) -> np.ndarray:
    """The numbers of a camera line's fields 2 onwards, each finite and within +-MAX_MAGNITUDE."""
    values = []
    for k, tok in enumerate(tokens, start=2):
        try:
            v = float(tok)
        except ValueError:
            raise MiddleburyError(f"{where}: field {k} = {tok!r}: not a number") from None
        if not (np.isfinite(v) and abs(v) <= MAX_MAGNITUDE):
            raise MiddleburyError(f"{where}: field {k} = {tok!r}: not a finite number within +-{MAX_MAGNITUDE:g}")
        values.append(v)
    return np.array(values)


_BOX_RE = re.compile(
    r"bounding\s+box\s+for\s+the\s+.*?\s+model\s+is\s*\(([^)]*)\)\s*\(([^)]*)\)",
    re.IGNORECASE | re.DOTALL,
)


def read_bounding_box(readme) -> np.ndarray | None:
    """The ``(2, 3)`` box ``[min; max]`` from a Middlebury README.txt, or None.

    Looks for "The (tight) bounding box for the ... model is" followed by two
    ``(x y z)`` lines. A missing file or an unreadable box gives None (logged).
    """
    readme = Path(readme)
    if not readme.is_file():
        return None
    try:
        text = readme.read_text(errors="replace")
    except OSError as exc:
        log.warning("%s: cannot read (%s); no bounds", readme, exc)
        return None
    m = _BOX_RE.search(text)
    if m is None:
        log.info("%s: no bounding box found; no bounds", readme)
        return None
    try:
        a = np.array([float(x) for x in m.group(1).replace(",", " ").split()])
        b = np.array([float(x) for x in m.group(2).replace(",", " ").split()])
    except ValueError:
        log.warning("%s: bounding box %r %r is not numeric; no bounds", readme, m.group(1), m.group(2))
        return None
    if a.shape != (3,) or b.shape != (3,) or not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        log.warning("%s: bounding box %r %r does not hold two 3-vectors; no bounds", readme, m.group(1), m.group(2))
        return None
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    if not np.all(lo < hi):
        log.warning("%s: bounding box is flat (%s, %s); no bounds", readme, lo.tolist(), hi.tolist())
        return None
    return np.stack([lo, hi])


def _describe_views(views: list[int]) -> str:
    if not views:
        return "none"
    parts, start, prev = [], views[0], views[0]
    for v in list(views[1:]) + [None]:
        if v is not None and v == prev + 1:
            prev = v
            continue
        parts.append(f"{start}" if start == prev else f"{start}-{prev}")
        if v is not None:
            start = prev = v
    return ",".join(parts)


def _chosen_rows(rows: list[dict], par_file: Path, images_dir: Path, views) -> list[dict]:
    """The par file rows to import: those of ``views`` (each must have its image), else every row
    whose image is in ``images_dir``."""
    if views is not None:
        return _rows_of_views(rows, par_file, images_dir, views)
    chosen = [row for row in rows if (images_dir / row["name"]).is_file()]
    skipped = len(rows) - len(chosen)
    log.info(
        "%s: %d of %d camera line(s) have an image in %s; skipped %d with no image",
        par_file,
        len(chosen),
        len(rows),
        images_dir,
        skipped,
    )
    if not chosen:
        raise MiddleburyError(f"{images_dir}: --images: none of the {len(rows)} images named in {par_file} is there")
    return chosen


def _rows_of_views(rows: list[dict], par_file: Path, images_dir: Path, views) -> list[dict]:
    wanted = list(dict.fromkeys(int(v) for v in views))
    if not wanted:
        raise MiddleburyError(f"{par_file}: views = []: no view asked for")
    by_view: dict[int, dict] = {}
    for row in rows:
        if row["view"] is not None:
            by_view.setdefault(row["view"], row)
    chosen = []
    for v in wanted:
        row = by_view.get(v)
        if row is None:
            raise MiddleburyError(f"{par_file}: view {v}: no line of the par file names an image numbered {v}")
        if not (images_dir / row["name"]).is_file():
            raise MiddleburyError(
                f"{images_dir / row['name']}: view {v} (par file {par_file}, line {row['line']}): image file is missing"
            )
        chosen.append(row)
    return chosen


def import_middlebury(par_file, images_dir, out_dir, *, views=None, overwrite: bool = False) -> Scene:
    """Make a scene from a Middlebury multi-view ``*_par.txt`` and its images.

    Parameters
    ----------
    par_file : path
        The camera file (count line, then one ``name K R t`` line per image).
    images_dir : path
        Folder holding the images the par file names.
    out_dir : path
        Scene folder to create (must be absent or empty unless ``overwrite``).
    views : list of int, optional
        View numbers to import (trailing digits of the image stem,
        ``templeR0013.png`` -> 13). Default: every line whose image exists.
    overwrite : bool
        Replace a non-empty ``out_dir``.

    Returns
    -------
    Scene
        The written scene, loaded back and validated. Cameras follow the par
        file's order; ids are the image stems; no pairs; ``bounds`` from a
        README.txt beside the par file when it gives a bounding box.

    Raises
    ------
    MiddleburyError
        Bad par file (naming file, line and value), a requested view absent
        from the par file or its image missing, or no image found at all.
    ImportOutputError
        ``out_dir`` is not empty and ``overwrite`` is false.
    """
    par_file = Path(par_file)
    images_dir = Path(images_dir)
    rows = read_par_file(par_file)
    if not images_dir.is_dir():
        raise MiddleburyError(f"{images_dir}: --images: folder is missing")
    for row in rows:  # every name, before any is looked at: none may leave the images folder
        source_file(images_dir, row["name"], f"{par_file}: line {row['line']}: image", error=MiddleburyError)
    chosen = _chosen_rows(rows, par_file, images_dir, views)
    ids = unique_camera_ids([row["name"] for row in chosen])
    bounds = read_bounding_box(par_file.parent / "README.txt")
    view_numbers = [row["view"] for row in chosen if row["view"] is not None]
    extra = {
        "source": f"Middlebury multi-view stereo {par_file.name}: {len(chosen)} of {len(rows)} views "
        f"({_describe_views(view_numbers)})",
        "credit": CREDIT,
    }
    with staged_scene_dir(out_dir, overwrite=overwrite) as tmp:
        cameras = []
        for row, cid in zip(chosen, ids):
            rel, width, height = copy_image(images_dir / row["name"], tmp, cid, error=MiddleburyError)
            cameras.append(Camera(cid, rel, width, height, row["K"], row["R"], row["C"]))
        scene = Scene(root=tmp, cameras=tuple(cameras), pairs=(), bounds=bounds, extra=extra)
        write_scene(scene, tmp)
    log.info("wrote scene %s: %d cameras", out_dir, len(cameras))
    return load_scene(out_dir, check_files=False)
