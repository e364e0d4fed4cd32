"""The ``--pairs`` file of ``depfusion match``: one ``camA camB`` pair a line."""

from __future__ import annotations

from pathlib import Path

from .errors import InputError

__all__ = ["PairsFileError", "parse_pairs", "read_pairs_file"]


class PairsFileError(InputError):
    """A ``--pairs`` file with bad lines; the message names file, line and value."""



def parse_pairs(text: str, *, file: str, camera_ids) -> list[tuple[str, str]]:
    """Parse ``camA camB`` lines ('#' starts a comment, blank lines skipped).

    Raises
    ------
    PairsFileError
        Listing every bad line: wrong field count, unknown camera, a camera
        paired with itself, or a repeated pair.
    """
    known = set(camera_ids)
    out: list[tuple[str, str]] = []
    seen: dict[frozenset, int] = {}
    problems: list[str] = []
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        fields = line.split()
        where = f"{file}: line {n} = {raw.strip()!r}"
        if len(fields) != 2:
            problems.append(f"{where}: expected two camera ids 'camA camB', found {len(fields)} field(s)")
            continue
        a, b = fields
        bad = [c for c in (a, b) if c not in known]
        if bad:
            problems.append(f"{where}: unknown camera {bad[0]!r} (scene has {len(known)} cameras)")
            continue
        if a == b:
            problems.append(f"{where}: a pair needs two different cameras")
            continue
        key = frozenset((a, b))
        if key in seen:
            problems.append(f"{where}: duplicate of line {seen[key]}")
            continue
        seen[key] = n
        out.append((a, b))
    if problems:
        raise PairsFileError("\n".join(problems))
    if not out:
        raise PairsFileError(f"{file}: (file) = {file}: no pairs listed")
    return out


def read_pairs_file(path, camera_ids) -> list[tuple[str, str]]:
    """Read and parse a ``--pairs`` file (see :func:`parse_pairs`)."""
    path = Path(path)
    if not path.is_file():
        raise PairsFileError(f"{path}: (file) = {path}: pairs file is missing")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise PairsFileError(f"{path}: (file) = {path}: cannot read as text: {exc}") from None
    return parse_pairs(text, file=str(path), camera_ids=camera_ids)
