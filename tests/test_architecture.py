"""The house: imports run one way through the layers of ARCHITECTURE.md, and nothing imports in a circle.

Every module's imports are read with ``ast`` (module level and inside functions alike, since a
function-level import is a dependency all the same): ``import a.b``, ``from a import b`` (``b`` a
submodule, or a name a package loads lazily from its ``_LAZY`` table), ``import_module("a.b")``
with a literal name, and ``pkg.name`` after ``import pkg``.  Nothing is imported or run.
"""

from __future__ import annotations

import ast
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("kernels", "cbct", "phantoms", "robots", "planning", "benchmarks")

#: the foundation: geometry values, device selection, atomic writes, the lazy loader (and the
#: ``cbct`` package itself, whose __init__ may import only these)
FOUNDATION = {"cbct", "cbct.geometry", "cbct.device", "cbct.atomic", "cbct.lazy"}

#: room -> (layer, rooms it may import besides its own and those of lower layers' rooms it is allowed)
LAYER = {"kernels": 0, "foundation": 1, "phantoms": 2, "robots": 2, "planning": 2, "application": 3, "benchmarks": 4}
#: same-layer arrows that are allowed (planning uses the robots' joint limits and inverse kinematics)
SIDEWAYS = {("planning", "robots")}
#: foundation modules that are CT: robots and planning know no CT (they return poses and orders)
CT_FOUNDATION = {"cbct.geometry"}

#: arrows against the rules that are known and owned elsewhere, each with its reason; an entry
#: that no longer occurs fails test_known_exceptions_still_occur, so the list shrinks as they go.
KNOWN_EXCEPTIONS: dict[tuple[str, str], str] = {}


def _module_name(path: pathlib.Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, pathlib.Path]:
    found = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            if "runs" not in path.relative_to(ROOT).parts:
                found[_module_name(path)] = path
    return found


MODULES = _modules()


def _lazy_table(package: str) -> dict[str, str]:
    """A package's ``_LAZY = {name: module}`` literal, if it has one."""
    path = MODULES.get(package)
    if path is None or path.name != "__init__.py":
        return {}
    for node in ast.parse(path.read_text(encoding="utf-8")).body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "_LAZY" for t in node.targets):
            return ast.literal_eval(node.value)
    return {}


LAZY = {p: _lazy_table(p) for p in PACKAGES}


def _existing(name: str) -> str | None:
    """``name`` or its longest prefix that is one of our modules (None: not ours)."""
    parts = name.split(".")
    while parts:
        candidate = ".".join(parts)
        if candidate in MODULES:
            return candidate
        parts.pop()
    return None


def _member(module: str, name: str) -> str:
    """What ``from module import name`` depends on: a submodule, a lazily loaded name's module, or module."""
    if f"{module}.{name}" in MODULES:
        return f"{module}.{name}"
    lazy = LAZY.get(module, {}).get(name)
    return _existing(lazy) if lazy else module


def imports_of(module: str) -> set[str]:
    """Our modules that ``module`` imports (anywhere in its code)."""
    path = MODULES[module]
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    deps: set[str] = set()
    bound: dict[str, str] = {}  # local name -> our module bound by `import x` / `import x as y`
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                target = _existing(alias.name)
                if target:
                    deps.add(target)
                    bound[alias.asname or alias.name.split(".")[0]] = target if alias.asname else _existing(alias.name.split(".")[0])
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                if node.level > 1:
                    base = base[: len(base) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            target = _existing(name)
            if target is None:
                continue
            for alias in node.names:
                deps.add(_member(target, alias.name) if target == name else target)
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module":
            if node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
                target = _existing(node.args[0].value)
                if target:
                    deps.add(target)
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in bound:
            owner = bound[node.value.id]
            if owner:
                deps.add(_member(owner, node.attr))
    deps.discard(module)
    return deps


GRAPH = {m: imports_of(m) for m in MODULES}


def room(module: str) -> str:
    if module in FOUNDATION:
        return "foundation"
    top = module.split(".")[0]
    return "application" if top == "cbct" else top


def _violations() -> list[tuple[str, str, str]]:
    bad = []
    for module, deps in GRAPH.items():
        a = room(module)
        for dep in sorted(deps):
            b = room(dep)
            if a != b and not (LAYER[b] < LAYER[a] or (a, b) in SIDEWAYS):
                bad.append((module, dep, f"{a} (layer {LAYER[a]}) may not import {b} (layer {LAYER[b]})"))
            elif a in ("robots", "planning") and dep in CT_FOUNDATION:
                bad.append((module, dep, f"{a} knows no CT: it returns poses / orders, the CT side builds Geometry"))
    return bad


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one node (Tarjan, iterative)."""
    index, low, on_stack, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, it = work[-1]
            for nxt in it:
                if nxt not in graph:
                    continue
                if nxt not in index:
                    index[nxt] = low[nxt] = counter[0]
                    counter[0] += 1
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(sorted(graph[nxt]))))
                    break
                if nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        component.append(w)
                        if w == node:
                            break
                    if len(component) > 1:
                        out.append(sorted(component))
    return out


def test_the_reader_finds_imports_of_every_kind():
    """The parser itself, on modules whose imports are known (a test that cannot fail is none)."""
    assert "cbct.atomic" in GRAPH["robots.calibration"]  # function-level `from cbct.atomic import ...`
    assert "kernels.projectors" in GRAPH["kernels.joseph_projection"]  # `from .projectors import ...`
    assert "cbct.lazy" in GRAPH["robots"]  # package __init__
    assert "cbct.reconstruct" in GRAPH["cbct.study.run"]  # `from .. import fdk, forward_project` (lazy names)
    assert "cbct.fdk" in GRAPH["cbct.reconstruct"]  # import_module("cbct.fdk")
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_imports_run_one_way_through_the_layers():
    bad = [(m, d, why) for m, d, why in _violations() if (m, d) not in KNOWN_EXCEPTIONS]
    assert not bad, "arrows against ARCHITECTURE.md's layers:\n" + "\n".join(f"  {m} -> {d}: {why}" for m, d, why in bad)


def test_known_exceptions_still_occur():
    live = {(m, d) for m, d, _ in _violations()}
    stale = [pair for pair in KNOWN_EXCEPTIONS if pair not in live]
    assert not stale, f"no longer needed, remove from KNOWN_EXCEPTIONS: {stale}"


def test_no_import_cycles_between_modules():
    cycles = _cycles(GRAPH)
    assert not cycles, "modules that import each other in a circle: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_no_import_cycles_between_rooms():
    rooms: dict[str, set[str]] = {}
    for module, deps in GRAPH.items():
        rooms.setdefault(room(module), set()).update(room(d) for d in deps if room(d) != room(module))
    assert not _cycles(rooms), f"rooms that import each other: {_cycles(rooms)}"


def test_package_inits_import_only_the_foundation():
    """`import robots` or `import cbct.geometry` must not load the CT layer through an __init__."""
    for package in ("cbct", "kernels", "robots", "planning"):
        assert GRAPH[package] <= FOUNDATION, f"{package}/__init__.py imports {sorted(GRAPH[package] - FOUNDATION)}"


def test_the_foundation_and_domain_packages_load_without_the_application():
    """At run time too: importing them leaves every application module unloaded."""
    code = ("import sys, cbct.geometry, cbct.device, cbct.atomic, robots.views, robots.calibration, planning.tsp, "
            "planning.costs; print(' '.join(sorted(m for m in sys.modules if m.startswith('cbct'))))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert set(out.split()) <= FOUNDATION, out


@pytest.mark.parametrize("module", sorted(FOUNDATION))
def test_foundation_modules_import_nothing_above_them(module):
    assert {room(d) for d in GRAPH[module]} <= {"foundation", "kernels"}, (module, GRAPH[module])
