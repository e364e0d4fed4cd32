"""storage/ reads and writes and computes nothing: none of its modules imports workers/ (or service/)."""

from __future__ import annotations

import ast
from pathlib import Path

STORAGE = Path(__file__).resolve().parent.parent / "storage"


def _imported_modules(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in a file, at any depth (lazy imports too)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level == 1:  # from .scene import ...: a module of storage itself
                found.append((node.lineno, ".".join(["depfusion.storage"] + ([node.module] if node.module else []))))
            else:  # absolute, or relative beyond the package ("..workers")
                found.append((node.lineno, "." * node.level + (node.module or "")))
    return found


def test_storage_imports_no_workers_or_service():
    files = sorted(STORAGE.glob("*.py"))
    assert files, f"no modules found in {STORAGE}"
    bad = [
        f"{path.name}:{line} imports {module}"
        for path in files
        for line, module in _imported_modules(path)
        if module.removeprefix("depfusion.").split(".")[0] in ("workers", "service") or module.startswith("..")
    ]
    assert bad == []


def test_the_scan_sees_lazy_and_relative_imports(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("def f():\n    from depfusion.workers.geometry import triangulate\n\nfrom .scene import Camera\nimport workers\n")
    assert sorted(_imported_modules(probe)) == [(2, "depfusion.workers.geometry"), (4, "depfusion.storage.scene"), (5, "workers")]
