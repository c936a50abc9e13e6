"""The layering the folders show: the numerical core imports nothing from the edges, and the
package has no import cycles.

Parsed from the source (ast), so it holds whatever a test happens to import first:

* the numerical core — ``rodservo.sim`` and ``rodservo.controller`` (perception, features,
  control) — imports nothing from learning/, commands/, drivers/, bench/, testing/, the loop and
  its I/O (session, observer, runlog, sinks, status, recorder, models, cli), nor the standard
  library's I/O and concurrency modules, anywhere in a module (function-level imports included);
* no import cycle at all: every import counts, at module level, inside a function (a lazy
  import that hides a cycle is still a cycle) and under ``if TYPE_CHECKING:`` (a cycle among
  the types is one among the modules). Drivers named by a "module:Class" string in
  `rodservo.config.driver_table` are loaded by `importlib` (the plug-in table), not imported.
"""
from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "src" / "rodservo"

CORE = ("rodservo.sim", "rodservo.controller")
EDGE = ("rodservo.learning", "rodservo.commands", "rodservo.drivers", "rodservo.bench", "rodservo.testing",
        "rodservo.experiments", "rodservo.viz", "rodservo.session", "rodservo.loop", "rodservo.observer",
        "rodservo.runlog", "rodservo.sinks", "rodservo.status", "rodservo.recorder", "rodservo.models",
        "rodservo.cli")
IO_MODULES = ("socket", "subprocess", "multiprocessing", "threading", "asyncio", "signal", "pathlib", "shutil",
              "tempfile", "io", "pickle", "os", "urllib", "http", "torch", "rtde_control", "rtde_receive", "rerun",
              "json", "yaml")


def module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _resolve(mod: str, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = mod.split(".")
    is_pkg = True  # relative imports are resolved against the package (none are used here)
    base = base[: len(base) - node.level + (1 if is_pkg else 0)]
    return ".".join(base + ([node.module] if node.module else []))


def imports(path: Path) -> tuple[set[str], set[str]]:
    """(every imported module, the module-level ones outside TYPE_CHECKING) of one file."""
    mod = module_name(path)
    tree = ast.parse(path.read_text(encoding="utf-8"))
    every, top = set(), set()

    def names(node) -> list[str]:
        if isinstance(node, ast.Import):
            return [a.name for a in node.names]
        base = _resolve(mod, node)
        # `from pkg import sub` may name a submodule: count both
        return [base] + [f"{base}.{a.name}" for a in node.names]

    def visit(body, level_top: bool):
        for node in body:
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                ns = names(node)
                every.update(ns)
                if level_top:
                    top.update(ns)
            elif isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
                for sub in ast.walk(node):
                    if isinstance(sub, (ast.Import, ast.ImportFrom)):
                        every.update(names(sub))
            elif isinstance(node, (ast.If, ast.Try, ast.With)):
                for field in ("body", "orelse", "finalbody", "handlers"):
                    for child in getattr(node, field, []) or []:
                        visit(getattr(child, "body", [child]) if isinstance(child, ast.ExceptHandler) else [child],
                              level_top)
            else:
                for sub in ast.walk(node):
                    if isinstance(sub, (ast.Import, ast.ImportFrom)):
                        every.update(names(sub))

    visit(tree.body, True)
    return every, top


def _modules():
    return {module_name(p): p for p in PKG.rglob("*.py")}


def _in(name: str, prefixes) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def test_the_numerical_core_imports_no_edge_and_no_io():
    mods = _modules()
    bad = []
    for name, path in sorted(mods.items()):
        if not _in(name, CORE):
            continue
        every, _ = imports(path)
        for imp in sorted(every):
            if _in(imp, EDGE) or _in(imp, IO_MODULES):
                bad.append(f"{name} imports {imp}")
    assert not bad, "the numerical core must stay pure:\n" + "\n".join(bad)
    assert sum(_in(n, CORE) for n in mods) >= 15  # the scan saw the core (sim, perception, features, control)


def import_graph(mods: dict[str, Path]) -> dict[str, set[str]]:
    """{module: the package modules it imports}, every import counted (module docstring)."""
    graph = {}
    for name, path in mods.items():
        every, _ = imports(path)
        deps = {m for m in every if m in mods and m != name}
        # importing a.b.c runs the packages a and a.b first (except the importer's own packages,
        # which are already being imported when it runs)
        own = {".".join(name.split(".")[:i]) for i in range(1, len(name.split(".")) + 1)}
        for m in list(deps):
            parts = m.split(".")
            deps.update(p for p in (".".join(parts[:i]) for i in range(2, len(parts))) if p in mods and p not in own)
        graph[name] = deps - own
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, on, stack, sccs = {}, {}, set(), [], []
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
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    sccs.append(sorted(comp))
    return sccs


def test_no_import_cycles():
    graph = import_graph(_modules())
    cycles = import_cycles(graph)
    assert not cycles, "import cycles: " + "; ".join(" <-> ".join(c) for c in cycles)
    assert len(graph) > 50


def test_the_cycle_check_counts_lazy_and_type_checking_imports(tmp_path, monkeypatch):
    """The checker itself can fail: a cycle closed only by a function-level import, or only by
    an import under TYPE_CHECKING, is reported."""
    pkg = tmp_path / "rodservo"
    (pkg / "sub").mkdir(parents=True)
    for f in ("__init__.py", "sub/__init__.py"):
        (pkg / f).write_text("")
    (pkg / "a.py").write_text("from rodservo.sub import b\n")
    (pkg / "sub" / "b.py").write_text("def f():\n    from rodservo import a\n    return a\n")
    (pkg / "c.py").write_text("from typing import TYPE_CHECKING\nfrom rodservo import d\n"
                              "if TYPE_CHECKING:\n    from rodservo.e import E\n")
    (pkg / "d.py").write_text("")
    (pkg / "e.py").write_text("import rodservo.c\n")
    monkeypatch.setattr(__import__(__name__), "PKG", pkg)
    cycles = import_cycles(import_graph(_modules()))
    assert sorted(cycles) == [["rodservo.a", "rodservo.sub.b"], ["rodservo.c", "rodservo.e"]]


def test_the_scan_catches_a_forbidden_import(tmp_path, monkeypatch):
    """The checker itself can fail: a core module that imports the drivers is reported."""
    src = PKG / "controller" / "control" / "policy.py"
    fake = tmp_path / "rodservo" / "controller" / "x.py"
    fake.parent.mkdir(parents=True)
    fake.write_text(src.read_text() + "\nfrom rodservo.drivers.registry import make_robot\n"
                    "def f():\n    import socket\n")
    monkeypatch.setattr(__import__(__name__), "PKG", tmp_path / "rodservo")
    every, top = imports(fake)
    assert "rodservo.drivers.registry" in top and "socket" in every and "socket" not in top
