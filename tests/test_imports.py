"""The package's import graph: no module of ``lscem`` imports (directly or through others)
one that imports it back, and every module imports on its own in a fresh interpreter.

Cycles are found statically (every ``import`` statement, function-level ones included,
since a deferred import is how a cycle usually hides), so the check does not depend on
the order a test run happens to import things in.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest

import lscem

PACKAGE = Path(lscem.__file__).resolve().parent


def _modules() -> dict[str, Path]:
    mods = {}
    for f in sorted(PACKAGE.rglob("*.py")):
        parts = list(f.relative_to(PACKAGE).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(["lscem", *parts])] = f
    return mods


def import_graph(mods: dict[str, Path]) -> dict[str, set[str]]:
    """Edges module -> lscem module it imports (``from .x import y`` names the module
    ``x``, or ``x.y`` where ``y`` is itself a module)."""
    graph: dict[str, set[str]] = defaultdict(set)
    for name, f in mods.items():
        package = name if f.name == "__init__.py" else name.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            targets: list[str] = []
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")
                    base = base[: len(base) - (node.level - 1)]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                submodules = [f"{mod}.{a.name}" for a in node.names if f"{mod}.{a.name}" in mods]
                targets = submodules or [mod]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            for t in targets:
                if t in mods and t != name:
                    graph[name].add(t)
    return graph


def strongly_connected(graph: dict[str, set[str]], nodes) -> list[list[str]]:
    """Tarjan's algorithm, iterative; components of more than one module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    counter = 0
    for root in nodes:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        found.append(sorted(comp))
    return found


def test_cycle_finder_finds_a_planted_cycle():
    graph = defaultdict(set, {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}})
    assert strongly_connected(graph, "abcd") == [["a", "b", "c"]]
    graph["c"] = set()
    assert strongly_connected(graph, "abcd") == []


def test_graph_sees_relative_and_deferred_imports(tmp_path):
    (tmp_path / "lscem").mkdir()
    a = tmp_path / "lscem" / "a.py"
    a.write_text("def f():\n    from . import b\n")
    b = tmp_path / "lscem" / "b.py"
    b.write_text("from .a import f\nimport lscem.a\n")
    graph = import_graph({"lscem.a": a, "lscem.b": b})
    assert graph["lscem.a"] == {"lscem.b"} and graph["lscem.b"] == {"lscem.a"}


def test_no_import_cycles():
    mods = _modules()
    assert len(mods) > 20, "did not find the package's modules"
    cycles = strongly_connected(import_graph(mods), mods)
    assert not cycles, "import cycles in lscem: " + "; ".join(" <-> ".join(c) for c in cycles)


@pytest.mark.parametrize("chunk", range(2))
def test_every_module_imports_alone(chunk):
    mods = sorted(m for m in _modules() if not m.endswith("__main__"))[chunk::2]
    code = (
        "import importlib, sys\n"
        "for m in sys.argv[1:]:\n"
        "    for k in [k for k in sys.modules if k == 'lscem' or k.startswith('lscem.')]:\n"
        "        del sys.modules[k]\n"
        "    importlib.import_module(m)\n"
    )
    done = subprocess.run([sys.executable, "-c", code, *mods], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
