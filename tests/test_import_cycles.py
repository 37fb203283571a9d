"""No import cycles among qwc's own modules (issue 25, build item 5).

The import graph is read from the source with ``ast`` (nothing is imported): every ``import`` / ``from ... import``
statement anywhere in a module, at module level, inside a function (a deferred import is still a dependency) or under
``if TYPE_CHECKING``, of the packages qwc/, passes/ (qwc.passes), backends/ (qwc.backends), arch_plugins/
(qwc.arch_plugins) and benchmark_plugins/ (qwc.benchmark_plugins). ``from P import name`` depends on the module P.name where that is a module, else on P. Any
strongly connected component of more than one module is a cycle and fails the test, naming its modules and edges."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = {"qwc": "qwc", "passes": "qwc.passes", "backends": "qwc.backends", "arch_plugins": "qwc.arch_plugins",
            "benchmark_plugins": "qwc.benchmark_plugins"}

KNOWN: list = []     # cycles tolerated exactly as they are (none: issue 25 removed the last two with the benchmark move)


def modules(root: Path = ROOT) -> dict[str, tuple[Path, bool]]:
    """module name -> (file, is a package __init__)."""
    out = {}
    for top, pkg in PACKAGES.items():
        for p in sorted((root / top).rglob("*.py")):
            parts = list(p.relative_to(root / top).with_suffix("").parts)
            init = parts[-1] == "__init__"
            if init:
                parts = parts[:-1]
            out[".".join([pkg, *parts])] = (p, init)
    return out


def import_graph(mods: dict[str, tuple[Path, bool]]) -> dict[str, set[str]]:
    graph = {}
    for name, (path, init) in mods.items():
        package = name if init else name.rpartition(".")[0]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                deps |= {a.name for a in node.names if a.name in mods}
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[:len(package.split(".")) - (node.level - 1)]
                    src = ".".join(base + ([node.module] if node.module else []))
                else:
                    src = node.module
                for a in node.names:
                    if f"{src}.{a.name}" in mods:
                        deps.add(f"{src}.{a.name}")
                    elif src in mods:
                        deps.add(src)
        deps.discard(name)
        graph[name] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative: bounded by the graph's size)."""
    index, low, on, stack, out = {}, {}, set(), [], []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = set()
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.add(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(frozenset(comp))
    return out


def test_the_detector_finds_a_cycle_and_reads_deferred_and_relative_imports(tmp_path):
    (tmp_path / "qwc" / "sub").mkdir(parents=True)
    for d in ("passes", "backends", "arch_plugins", "benchmark_plugins"):
        (tmp_path / d).mkdir()
        (tmp_path / d / "__init__.py").write_text("")
    (tmp_path / "qwc" / "__init__.py").write_text("")
    (tmp_path / "qwc" / "a.py").write_text("from .b import f\n")
    (tmp_path / "qwc" / "b.py").write_text("def f():\n    from qwc import a\n")          # deferred: still an edge
    (tmp_path / "qwc" / "sub" / "__init__.py").write_text("")
    (tmp_path / "qwc" / "sub" / "c.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                                                   "    from ..sub import d\n")
    (tmp_path / "qwc" / "sub" / "d.py").write_text("import qwc.sub.c\nfrom qwc.passes import x\n")
    graph = import_graph(modules(tmp_path))
    assert graph["qwc.a"] == {"qwc.b"} and graph["qwc.b"] == {"qwc.a"}
    assert graph["qwc.sub.d"] == {"qwc.sub.c", "qwc.passes"}
    assert sorted(map(sorted, cycles(graph))) == [["qwc.a", "qwc.b"], ["qwc.sub.c", "qwc.sub.d"]]


def test_no_import_cycles():
    graph = import_graph(modules())
    assert {"qwc.compiler", "qwc.passes.gptq", "qwc.backends.emulator.backend",
            "qwc.arch_plugins.fastwam.plugin", "qwc.benchmark_plugins.push2d.plugin"} <= set(graph)
    bad = [c for c in cycles(graph) if c not in KNOWN]
    msg = "; ".join(" <-> ".join(sorted(c)) + " (edges: " + ", ".join(
        f"{v} -> {w}" for v in sorted(c) for w in sorted(graph[v] & c)) + ")" for c in bad)
    assert not bad, f"import cycles: {msg}"
