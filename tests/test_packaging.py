"""The distribution installs one import namespace, depfusion (pyproject.toml's package map)."""

import ast
import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

REPO = Path(__file__).resolve().parents[1]
FOLDERS = ("service", "storage", "workers")


def _setuptools() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_every_package_folder_installs_under_depfusion():
    cfg = _setuptools()
    found = {"depfusion"} | {
        "depfusion." + ".".join(p.parent.relative_to(REPO).parts)
        for top in FOLDERS for p in (REPO / top).rglob("__init__.py")
    }
    assert set(cfg["packages"]) == found
    assert cfg["package-dir"] == {"depfusion": "depfusion", **{f"depfusion.{t}": t for t in FOLDERS}}


def test_no_module_imports_the_folders_by_their_bare_names():
    """``import workers`` would find PyPI's unrelated ``workers`` package in an installed venv."""
    bad = []
    for top in (*FOLDERS, "depfusion", "tests", "benchmarks"):
        for path in (REPO / top).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                names = []
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                bad += [f"{path.relative_to(REPO)}:{node.lineno}: {n}" for n in names if n.split(".")[0] in FOLDERS]
    assert not bad, "\n".join(bad[:20])
