"""Layers read one way: the edges (file formats, command line, figures) import the core, never the reverse."""

import ast
import pathlib

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "jaxauv"
EDGES = {"io", "cli", "plotting"}
#: Not core: the edges themselves and the package's public face, which re-exports the loaders.
NOT_CORE = EDGES | {"__init__"}


def _imported_modules(path: pathlib.Path) -> set[str]:
    """Package-relative names of the jaxauv modules a file imports anywhere (top level or inside functions)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level == 1:  # from .x import y / from . import x
                names.update([node.module.split(".")[0]] if node.module else [a.name for a in node.names])
            elif node.level == 0 and node.module and node.module.split(".")[0] == "jaxauv":
                parts = node.module.split(".")
                names.update([parts[1]] if len(parts) > 1 else [a.name for a in node.names])
        elif isinstance(node, ast.Import):
            for a in node.names:
                parts = a.name.split(".")
                if parts[0] == "jaxauv" and len(parts) > 1:
                    names.add(parts[1])
    return names


def test_no_core_module_imports_an_edge():
    core = [p for p in sorted(PACKAGE.glob("*.py")) if p.stem not in NOT_CORE]
    assert len(core) >= 20, core  # the scan sees the package
    offenders = {p.stem: sorted(_imported_modules(p) & EDGES) for p in core}
    assert {k: v for k, v in offenders.items() if v} == {}


def test_the_scan_sees_an_edge_import():
    # the checker itself: cli imports io (inside functions), which must be found
    assert "io" in _imported_modules(PACKAGE / "cli.py")
