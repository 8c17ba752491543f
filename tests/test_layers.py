"""The package's imports run one way, lowest layer first, and close no circle.

Parses every module of ``offripp`` (imports inside functions and ``TYPE_CHECKING`` blocks
included) and maps each to its layer (docs/architecture.md):

    config/io  ->  envs  ->  nets  ->  data  ->  planners  ->  algos  ->  collect/eval/bench/deploy  ->  cli

A module may import its own layer and the layers below it. ``data`` reads datasets with
numpy alone: it must not import torch (the networks' batching lives in ``nets.batch``).
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import offripp

PACKAGE = Path(offripp.__file__).parent

# Lowest first; a module belongs to the layer of its longest matching prefix.
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("config/io", ("offripp", "offripp.config", "offripp.io", "offripp.shipped", "offripp.parallel")),
    ("envs", ("offripp.envs",)),
    ("nets", ("offripp.nets",)),
    ("data", ("offripp.data",)),
    ("planners", ("offripp.planners",)),
    ("algos", ("offripp.algos",)),
    ("collect/eval/bench/deploy", ("offripp.collect", "offripp.eval", "offripp.bench", "offripp.deploy")),
    ("cli", ("offripp.cli", "offripp.__main__")),
]
TORCH_FREE_PACKAGES = ("offripp.data",)


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def layer_of(module: str) -> int:
    best, length = None, -1
    for index, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > length:
                best, length = index, len(prefix)
    assert best is not None, f"{module} belongs to no layer: add it to LAYERS and docs/architecture.md"
    return best


def imports_of(path: Path, modules: set[str]) -> list[tuple[str, int]]:
    """(imported module, line) for every import in the file, resolved to an offripp module
    where it names one (``from offripp.x import name`` of a submodule counts as that submodule)."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: list[tuple[str, int]] = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.extend((alias.name, node.lineno) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            submodules = [f"{target}.{alias.name}" for alias in node.names if f"{target}.{alias.name}" in modules]
            found.extend((module, node.lineno) for module in (submodules or [target]))
    return found


def _graph() -> tuple[dict[str, set[str]], list[str]]:
    files = {module_name(path): path for path in PACKAGE.rglob("*.py")}
    modules = set(files)
    edges: dict[str, set[str]] = defaultdict(set)
    problems: list[str] = []
    for module, path in sorted(files.items()):
        for target, line in imports_of(path, modules):
            where = f"{path.relative_to(PACKAGE.parent)}:{line}"
            if (target == "torch" or target.startswith("torch.")) and module.startswith(TORCH_FREE_PACKAGES):
                problems.append(f"{where}: {module} imports torch; the data layer is numpy only")
            if not (target == "offripp" or target.startswith("offripp.")):
                continue
            while target not in modules and "." in target:
                target = target.rpartition(".")[0]
            if target == module or (target == "offripp" and module != "offripp"):
                continue  # the package root only holds the version
            edges[module].add(target)
            if layer_of(target) > layer_of(module):
                problems.append(f"{where}: {module} ({LAYERS[layer_of(module)][0]}) imports {target} "
                                f"({LAYERS[layer_of(target)][0]}), a higher layer")
    return edges, problems


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in sorted(edges.get(node, ())):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                top = stack.pop()
                on_stack.discard(top)
                component.append(top)
                if top == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(edges):
        if node not in index:
            visit(node)
    return found


def test_no_import_runs_up_a_layer_and_data_is_torch_free():
    _, problems = _graph()
    assert not problems, "\n".join(problems)


def _function_level_imports() -> list[str]:
    """Imports of offripp modules inside functions, outside cli.py (where they keep the
    command line quick to start), as "file:line module"."""
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if path.name == "cli.py":
            continue
        tree = ast.parse(path.read_text(), str(path))
        for function in ast.walk(tree):
            if not isinstance(function, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for node in ast.walk(function):
                names = ([alias.name for alias in node.names] if isinstance(node, ast.Import)
                         else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
                found.extend(f"{path.relative_to(PACKAGE.parent)}:{node.lineno} {name}" for name in names
                             if name == "offripp" or name.startswith("offripp."))
    return sorted(set(found))


def test_few_imports_hide_in_functions():
    # What is left keeps an optional or heavy dependency off a light path: torch for greedy
    # collection and the torch-free planners, matplotlib for the envs' render(), the deploy
    # subcommands' handlers (loaded when run, like cli.py's).
    lazy = _function_level_imports()
    assert len(lazy) <= 15, "\n".join(lazy)


def test_no_import_circle():
    edges, _ = _graph()
    assert _cycles(edges) == []


def test_the_checker_sees_function_level_and_relative_imports(tmp_path):
    # An independent check of the parser on a hand-written file: both imports are found and
    # resolved, the one inside the function included.
    source = tmp_path / "offripp" / "data" / "example.py"
    source.parent.mkdir(parents=True)
    source.write_text("from .format import load_shard\n\ndef f():\n    from offripp.algos import trainer\n")
    global PACKAGE
    saved, PACKAGE = PACKAGE, tmp_path / "offripp"
    try:
        found = imports_of(source, {"offripp.data.format", "offripp.algos.trainer", "offripp.algos"})
    finally:
        PACKAGE = saved
    assert found == [("offripp.data.format", 1), ("offripp.algos.trainer", 4)]
    assert layer_of("offripp.algos.trainer") > layer_of("offripp.data.example")
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
