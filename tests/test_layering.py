"""The layering the folders show: the numerical core imports nothing from the edges, and the
package has no import cycles.

Parsed from the source (ast), so it holds whatever a test happens to import first:

* the numerical core — ``rodservo.sim`` and ``rodservo.controller`` (perception, features,
  control) — imports nothing from learning/, commands/, drivers/, bench/, testing/, the loop and
  its I/O (session, observer, runlog, sinks, status, recorder, models, cli), nor the standard
  library's I/O and concurrency modules, anywhere in a module (function-level imports included);
* no import runs back up the layers (`LAYERS`, low to high: base, core, devices, loop, learning,
  session, experiments, edge): a module imports its own layer and the layers below, never above, with
  every import counted as for the cycles (the learning code reaching into the command line, or a driver
  into the loop's run log, is an arrow back up);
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


# Low to high. The longest matching prefix places a module; every package module has a layer.
LAYERS = (
    ("base", ("rodservo", "rodservo.errors", "rodservo.clock", "rodservo.geometry", "rodservo.cpus",
              "rodservo.signals", "rodservo.streams", "rodservo.config")),
    ("core", CORE),
    ("devices", ("rodservo.drivers", "rodservo.models", "rodservo.testing", "rodservo.records", "rodservo.sinks",
                 "rodservo.plots")),
    ("loop", ("rodservo.observer", "rodservo.pipeline", "rodservo.runlog", "rodservo.loop", "rodservo.recorder",
              "rodservo.status", "rodservo.viz")),
    ("learning", ("rodservo.learning",)),
    ("session", ("rodservo.session",)),
    ("experiments", ("rodservo.experiments",)),
    ("edge", ("rodservo.commands", "rodservo.bench", "rodservo.cli")),
)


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


def layer_of(name: str) -> int:
    """The index in `LAYERS` of the longest prefix that names the module (KeyError: none does)."""
    best = None
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if _in(name, (p,)) and (best is None or len(p) > best[1]):
                best = (i, len(p))
    if best is None:
        raise KeyError(f"{name} has no layer in test_layering.LAYERS")
    return best[0]


def arrows_up(graph: dict[str, set[str]]) -> list[str]:
    """Every import from a module to one in a higher layer, as 'a (layer) -> b (layer)'."""
    out = []
    for name in sorted(graph):
        for dep in sorted(graph[name]):
            if layer_of(dep) > layer_of(name):
                out.append(f"{name} ({LAYERS[layer_of(name)][0]}) -> {dep} ({LAYERS[layer_of(dep)][0]})")
    return out


def test_every_module_has_a_layer_and_no_import_runs_back_up():
    graph = import_graph(_modules())
    for name in graph:
        layer_of(name)  # a new top-level module must be given its place
    up = arrows_up(graph)
    assert not up, "imports back up the layers (move what they need down):\n" + "\n".join(up)
    assert len(graph) > 50


def _copy_of_the_package(tmp_path) -> Path:
    import shutil

    dst = tmp_path / "rodservo"
    shutil.copytree(PKG, dst, ignore=shutil.ignore_patterns("__pycache__", "*.pt", "*.pyc"))
    return dst


def test_a_planted_arrow_up_and_a_planted_cycle_fail_in_a_copy_of_the_package(tmp_path, monkeypatch):
    """The checkers themselves can fail, on the real package's code: in a temporary copy, one import
    back up (the learning code reaching into the command line, as `learning/from_sim.py` once did,
    inside a function) is reported as an arrow up and as nothing else; then one lazy import closing a
    cycle (the config reaching the loop, which imports the config) is reported as a cycle."""
    pkg = _copy_of_the_package(tmp_path)
    monkeypatch.setattr(__import__(__name__), "PKG", pkg)
    graph = import_graph(_modules())
    assert not arrows_up(graph) and not import_cycles(graph)  # the copy is as clean as the package

    train = pkg / "learning" / "train.py"
    train.write_text(train.read_text() + "\n\ndef _planted():\n    from rodservo.commands.snapshot import run\n"
                                         "    return run\n")
    graph = import_graph(_modules())
    assert arrows_up(graph) == ["rodservo.learning.train (learning) -> rodservo.commands (edge)",  # its package
                                "rodservo.learning.train (learning) -> rodservo.commands.snapshot (edge)"]
    assert not import_cycles(graph)

    train.write_text(train.read_text().split("\n\ndef _planted():")[0])
    fields = pkg / "config" / "fields.py"
    fields.write_text(fields.read_text() + "\n\ndef _planted():\n    import rodservo.loop\n    return rodservo.loop\n")
    graph = import_graph(_modules())
    cycles = import_cycles(graph)
    assert cycles and any({"rodservo.config.fields", "rodservo.loop"} <= set(c) for c in cycles), cycles
    assert "rodservo.config.fields (base) -> rodservo.loop (loop)" in arrows_up(graph)
