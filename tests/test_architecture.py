"""The import rules of the code base, checked on every module's imports (lazy ones too).

* the shared layer (``safetaxi`` but its tools ``safetaxi.cli`` and ``safetaxi.bench``)
  imports no program; its algorithms (``safetaxi.core``) import neither the wire codecs
  nor the file formats;
* ``companion`` and ``soc`` import the shared layer and never each other;
* ``hil`` runs the programs as processes: it imports neither of them;
* no two modules import each other, directly or round a longer circle.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

from safetaxi.paths import SOURCE_ROOT

PACKAGES = ("safetaxi", "companion", "soc", "hil", "sim_models")
TOOLS = ("safetaxi.cli", "safetaxi.bench")
PROGRAMS = ("companion", "soc")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SOURCE_ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((SOURCE_ROOT / pkg).rglob("*.py")):
            out[_module_name(path)] = path
    return out


MODULES = _modules()


def _resolve(importer: str, is_package: bool, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = importer.split(".")
    base = base if is_package else base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _ours(name: str) -> str | None:
    """The longest module of ours that ``name`` is or lies in."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in MODULES:
            return candidate
    return None


def imports_of(module: str) -> set[str]:
    """Every module of ours that ``module`` imports, at the top or inside a function."""
    path = MODULES[module]
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    is_package = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(module, is_package, node)
            names = [f"{base}.{a.name}" for a in node.names] + [base]
        for name in names:
            target = _ours(name)
            if target is not None and target != module:
                out.add(target)
    return out


GRAPH = {m: imports_of(m) for m in MODULES}


def _in(module: str, prefixes: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def _violations(importers: tuple[str, ...], forbidden: tuple[str, ...], allowed: tuple[str, ...] = ()) -> list[str]:
    return sorted(f"{m} imports {t}" for m, targets in GRAPH.items() if _in(m, importers) and not _in(m, allowed)
                  for t in targets if _in(t, forbidden))


def test_the_check_sees_the_imports():
    # the check itself must work: known edges are found, lazy imports included
    assert "safetaxi.core.mpc" in GRAPH["safetaxi.core.controller"]
    assert "companion.runtime" in GRAPH["companion.__main__"]  # imported inside main()
    assert "soc.app" in GRAPH["safetaxi.cli.main"]
    assert len(MODULES) > 60


def test_shared_layer_imports_no_program():
    assert _violations(("safetaxi",), PROGRAMS + ("hil", "sim_models") + TOOLS, allowed=TOOLS) == []


def test_algorithms_import_no_wire_codec_or_file_format():
    assert _violations(("safetaxi.core",), ("safetaxi.wire", "safetaxi.files")) == []


@pytest.mark.parametrize("program,other", [("companion", "soc"), ("soc", "companion")])
def test_programs_never_import_each_other(program, other):
    assert _violations((program,), (other, "hil", "sim_models") + TOOLS) == []


def test_harness_runs_the_programs_as_processes():
    assert _violations(("hil",), PROGRAMS + TOOLS) == []


def test_no_import_cycles():
    # Tarjan's strongly connected components over the module graph
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(GRAPH[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(GRAPH):
        if v not in index:
            visit(v)
    assert cycles == []
