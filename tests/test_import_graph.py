"""The package's import graph: no cycles, the floors of the plan, imports at module top.

The graph is read from the source (every ``import``, at module level or inside a function),
so a lazy import that would close a cycle counts too; a fresh interpreter then imports every
module in several orders, which fails on a cycle that a partly initialised module breaks.
"""

from __future__ import annotations

import ast
import random
import subprocess
import sys
from pathlib import Path

import pytest

import dvcpipe

ROOT = Path(dvcpipe.__file__).resolve().parent


def _modules() -> dict[str, Path]:
    out = {}
    for path in ROOT.rglob("*.py"):
        parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(name: str) -> set[str]:
    """The dvcpipe modules `name` imports anywhere in its source."""
    path = MODULES[name]
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                head = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(head + ([node.module] if node.module else []))
            for alias in node.names:
                full = f"{base}.{alias.name}"
                found.add(full if full in MODULES else base)
    return {m for m in found if m in MODULES and m != name}


GRAPH = {name: _imports(name) for name in MODULES}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out = []
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = len(index)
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
                        out.append(sorted(comp))
    return out


def test_cycle_finder_finds_a_cycle():
    # The checker itself: a lazy import of circle from _common closed a cycle before.
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(graph) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle_in_the_package():
    assert _cycles(GRAPH) == []


@pytest.mark.parametrize("room", ["dvcpipe.dvc", "dvcpipe.fit", "dvcpipe.network"])
def test_computing_rooms_import_no_io_plots_pipelines_or_cli(room):
    banned = ("dvcpipe.io", "dvcpipe.paths", "dvcpipe.workflow", "dvcpipe.plots",
              "dvcpipe.viewer", "dvcpipe.pipelines", "dvcpipe.cli")
    bad = {m: sorted(i for i in deps if i.startswith(banned))
           for m, deps in GRAPH.items() if m == room or m.startswith(room + ".")}
    assert {m: d for m, d in bad.items() if d} == {}


def test_only_the_scenes_use_fit_within_network():
    users = {m for m, deps in GRAPH.items()
             if m.startswith("dvcpipe.network") and any(d.startswith("dvcpipe.fit") for d in deps)}
    assert all(m.startswith("dvcpipe.network.scenes") for m in users)


# The floors of ../shared/ARCHITECTURE.md: a room imports only rooms on lower floors, and
# two rooms on one floor do not import each other, except where the plan says so.
FLOORS = {
    "dvcpipe.errors": 0, "dvcpipe.batch": 0, "dvcpipe.synthetic": 0, "dvcpipe.atomic": 0,
    "dvcpipe.dvc": 1, "dvcpipe.fit": 1, "dvcpipe.network": 1,
    "dvcpipe.io": 2, "dvcpipe.paths": 2,
    "dvcpipe.workflow": 3, "dvcpipe.plots": 3,
    "dvcpipe.viewer": 4, "dvcpipe.pipelines": 4,
    "dvcpipe.cli": 5,
}
# Same-floor arrows the plan allows: the scenes' exponents, and on the ground floor the
# InputError of the atomic writers and of the synthetic series, written through the writers.
SIDEWAYS = {("dvcpipe.network", "dvcpipe.fit"), ("dvcpipe.atomic", "dvcpipe.errors"),
            ("dvcpipe.synthetic", "dvcpipe.errors"), ("dvcpipe.synthetic", "dvcpipe.atomic")}


def _room(module: str) -> str | None:
    room = ".".join(module.split(".")[:2])
    return room if room in FLOORS else None


def test_every_room_is_on_a_floor():
    rooms = {".".join(m.split(".")[:2]) for m in MODULES if m.count(".") >= 1}
    assert rooms - set(FLOORS) == set()
    assert set(FLOORS) - rooms == set()


def test_rooms_import_only_downwards():
    bad = sorted((m, d) for m, deps in GRAPH.items() for d in deps
                 if _room(m) and _room(d) and _room(d) != _room(m)
                 and (FLOORS[_room(d)] > FLOORS[_room(m)]
                      or (FLOORS[_room(d)] == FLOORS[_room(m)]
                          and (_room(m), _room(d)) not in SIDEWAYS)))
    assert bad == []


def test_nothing_imports_the_cli():
    assert sorted(m for m, deps in GRAPH.items() if not m.startswith("dvcpipe.cli")
                  and any(d.startswith("dvcpipe.cli") for d in deps)) == []


def _package_import(node: ast.AST) -> bool:
    if isinstance(node, ast.ImportFrom):
        return node.level > 0 or (node.module or "").split(".")[0] == "dvcpipe"
    return isinstance(node, ast.Import) and any(a.name.split(".")[0] == "dvcpipe"
                                                for a in node.names)


def test_package_imports_sit_at_module_top():
    # An import inside a function hides a floor from whoever reads the module's head.
    bad = set()
    for path in MODULES.values():
        for fn in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
                bad.update(f"{path.relative_to(ROOT.parent)}:{node.lineno}"
                           for node in ast.walk(fn) if _package_import(node))
    assert not bad, "package imports inside functions:\n" + "\n".join(sorted(bad))


def test_cli_help_imports_no_subcommand():
    # `dvcpipe --help` lists every subcommand without importing its module, and so without
    # what the subcommands run on.
    done = subprocess.run([sys.executable, "-X", "importtime", "-m", "dvcpipe.cli", "--help"],
                          capture_output=True, text=True, timeout=120, check=True)
    loaded = {line.rsplit("|", 1)[-1].strip() for line in done.stderr.splitlines()
              if line.startswith("import time:")}
    commands = {m for m in MODULES if m.startswith("dvcpipe.cli.")
                and m.rsplit(".", 1)[-1] not in ("__main__", "_options")}
    assert sorted(commands & loaded) == []
    assert sorted({"matplotlib", "numba", "pandas", "zarr"} & loaded) == []
    listed = done.stdout.split()
    assert all(m.rsplit(".", 1)[-1] in listed for m in commands)


def test_tests_take_only_main_from_the_cli():
    # A helper the tests need lives on the API floor it belongs to, not in a command.
    bad = []
    for path in sorted(Path(__file__).parent.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("dvcpipe.cli"):
                bad += [f"{path.name}: {node.module}.{a.name}" for a in node.names
                        if (node.module, a.name) != ("dvcpipe.cli", "main")]
            elif isinstance(node, ast.Import):
                bad += [f"{path.name}: {a.name}" for a in node.names
                        if a.name.startswith("dvcpipe.cli")]
    assert bad == []


@pytest.mark.parametrize("order", ["sorted", "reversed", "shuffled"])
def test_every_module_imports_in_a_fresh_interpreter(order):
    names = sorted(n for n in MODULES if not n.endswith("__main__"))
    if order == "reversed":
        names.reverse()
    elif order == "shuffled":
        random.Random(0).shuffle(names)
    code = f"import importlib\nfor n in {names!r}:\n    importlib.import_module(n)\n"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
