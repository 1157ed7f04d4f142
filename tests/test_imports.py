"""The package's import structure: no module imports itself back, and light commands stay light."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import galilai_detect

ROOT = Path(galilai_detect.__file__).resolve().parent.parent
PACKAGES = ("galilai_detect", "galilai_envs")


def _modules() -> dict[str, Path]:
    """Every module of the packages by dotted name (a package by its ``__init__``)."""
    out = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _imported(node: ast.AST, module: str, is_package: bool, modules: dict[str, Path]) -> list[str]:
    """The package modules an import statement names (a name imported from a module counts as
    the module; one that is a submodule counts as the submodule)."""
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    elif isinstance(node, ast.ImportFrom):
        base = node.module or ""
        if node.level:
            anchor = module.split(".") if is_package else module.split(".")[:-1]
            anchor = anchor[: len(anchor) - node.level + 1]
            base = ".".join([*anchor, *([base] if base else [])])
        names = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
    else:
        return []
    out = []
    for name in names:
        while name and name not in modules:  # `import a.b.c` of a name inside a module: the module
            name = name.rpartition(".")[0]
        if name:
            out.append(name)
    return out


def import_graph() -> dict[str, set[str]]:
    """module -> the package modules it imports anywhere in its body (module level, inside
    functions, under ``TYPE_CHECKING``): any of them can close a cycle."""
    modules = _modules()
    graph: dict[str, set[str]] = {}
    for module, path in modules.items():
        edges = set()
        for node in ast.walk(ast.parse(path.read_text())):
            edges.update(_imported(node, module, path.name == "__init__.py", modules))
        # importing a submodule imports the packages above it, never a cycle of the module's own making
        graph[module] = {m for m in edges if m != module and not module.startswith(m + ".")}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_cycle_finder_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_two_modules_import_each_other_even_lazily():
    graph = import_graph()
    assert "galilai_detect.bench.store" in graph["galilai_detect.bench.runner"]  # the graph sees the harness
    assert cycles(graph) == []


def _loaded_after(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", f"{code}\nimport sys; print(' '.join(sorted(sys.modules)))"],
                         check=True, capture_output=True, text=True).stdout
    return set(out.split())


def test_importing_the_bench_command_line_loads_no_harness():
    loaded = _loaded_after("import galilai_detect.bench.cli")
    assert not {"torch", "galilai_detect.bench.runner", "galilai_detect.bench.store",
                "galilai_detect.bench.sweep", "galilai_detect.bench.work"} & loaded


def test_galilai_envs_loads_neither_the_harness_nor_torch():
    loaded = _loaded_after("import contextlib, io\nfrom galilai_detect.cli import main\n"
                           "with contextlib.redirect_stdout(io.StringIO()):\n    assert main(['envs']) == 0")
    harness = {m for m in loaded if m.startswith("galilai_detect.bench.")}
    assert harness <= {"galilai_detect.bench.cli", "galilai_detect.bench.lease"}
    assert "torch" not in loaded


def test_the_harness_names_import_on_first_use():
    loaded = _loaded_after("import galilai_detect.bench as b\nassert 'galilai_detect.bench.runner' not in "
                           "__import__('sys').modules\nfrom galilai_detect.bench import run_sweep, Sweep\n"
                           "assert run_sweep.__module__ == 'galilai_detect.bench.runner'")
    assert "galilai_detect.bench.runner" in loaded
