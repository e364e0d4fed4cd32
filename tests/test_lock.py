"""constraints.txt (the lock `make install` uses) agrees with pyproject.toml's ranges."""

from __future__ import annotations

import sys
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10: the test extra installs tomli
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
LOCKED_EXTRAS = ("test",)  # what `make install` installs besides the package: '.[test]'
BOOTSTRAP = {"pip", "setuptools", "wheel"}  # pip freeze leaves these out


def read_lock(path: Path = ROOT / "constraints.txt") -> dict[str, str]:
    pins: dict[str, str] = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        req = Requirement(line)
        spec = list(req.specifier)
        assert len(spec) == 1 and spec[0].operator == "==", f"{path.name}:{number}: {line!r} is not NAME==VERSION"
        name = canonicalize_name(req.name)
        assert name not in pins, f"{path.name}:{number}: {req.name} pinned twice"
        pins[name] = spec[0].version
    return pins


def project_requirements() -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    for extra in LOCKED_EXTRAS:
        reqs += [Requirement(r) for r in project["optional-dependencies"][extra]]
    return [r for r in reqs if r.marker is None or r.marker.evaluate({"extra": ""})]


def test_every_requirement_of_pyproject_is_pinned_inside_its_range():
    pins = read_lock()
    for req in project_requirements():
        name = canonicalize_name(req.name)
        assert name in pins, f"constraints.txt: {req.name} = missing: pyproject.toml requires {req}; run make lock"
        assert req.specifier.contains(pins[name], prereleases=True), (
            f"constraints.txt: {req.name} = {pins[name]}: outside pyproject.toml's {req}; run make lock")


def _closure(roots: list[Requirement]) -> set[str]:
    """Names of the distributions ``roots`` need, through the installed distributions' metadata."""
    seen: set[str] = set()
    todo = [(r, frozenset(r.extras)) for r in roots]
    while todo:
        req, extras = todo.pop()
        name = canonicalize_name(req.name)
        key = (name, extras)
        if key in seen:
            continue
        seen.add(key)
        try:
            dist = metadata.distribution(req.name)
        except metadata.PackageNotFoundError:
            pytest.fail(f"{req.name} is not installed in this environment: run make install")
        for text in dist.requires or []:
            sub = Requirement(text)
            if sub.marker is not None and not any(sub.marker.evaluate({"extra": e}) for e in ({""} | set(extras))):
                continue
            todo.append((sub, frozenset(sub.extras)))
    return {name for name, _ in seen}


def test_the_lock_holds_exactly_what_pyproject_needs():
    """No package is missing from the lock and none is left over from a removed requirement."""
    pins = read_lock()
    needed = _closure(project_requirements()) - BOOTSTRAP
    assert sorted(needed - set(pins)) == [], "constraints.txt lacks these; run make lock"
    assert sorted(set(pins) - needed) == [], "constraints.txt pins what nothing requires; run make lock"


def test_a_range_that_excludes_the_pin_is_caught(tmp_path):
    """The check itself: a pin outside a range is reported."""
    lock = tmp_path / "constraints.txt"
    lock.write_text("# header\nnumpy==1.0.0\n")
    pins = read_lock(lock)
    assert pins == {"numpy": "1.0.0"}
    numpy_req = next(r for r in project_requirements() if canonicalize_name(r.name) == "numpy")
    assert not numpy_req.specifier.contains(pins["numpy"])
