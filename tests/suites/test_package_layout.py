"""The shape of lib/dshgs as a whole, read from the source with `ast` (nothing is imported):

- no import cycle between its modules. Imports inside functions count: a lazy import is
  still a dependency, and usually one that was made lazy to get around a cycle.
- no two modules share a file name, except the role names every area repeats
  (ROLE_NAMES): `from .scene import ...` should not mean two different things depending on
  the folder it is written in.
- tests/ mirrors the package: tests/<area>/ for lib/dshgs/<area>/, and no two test files
  share a file name (pytest imports them by file name, with tests/ folders on sys.path).

The allow-lists below are explicit so that the test fails on any new cycle or name clash,
and on an entry that no longer applies (so each is deleted once fixed).
"""
from __future__ import annotations

import ast
from collections import deque
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
LIB = REPO / "lib" / "dshgs"
TESTS = REPO / "tests"
PACKAGE = "dshgs"

# Cycles (as the set of modules in one strongly connected component) still allowed.
# None today. classify/ and sfm/ are being moved into motion/ (issue 40); a cycle found
# inside or through them would be listed here until that move, never one elsewhere.
ALLOWED_CYCLES: list[frozenset[str]] = []

# File names that mean the same job in every area that has one, so sharing them is the point:
ROLE_NAMES = {
    "__init__",  # a package
    "config",    # the area's typed config dataclass (a stage's PARAMS)
    "run",       # the area's stage entry point
    "outputs",   # what a stage writes into its artifact
    "plot",      # the area's diagnostic figures
    "model",     # the area's representation (3D / 4D Gaussians)
    "train",     # a trainer's training loop (static/ for 05, dynamic/ for 06)
    "base",      # what every backend of an area shares (match/ matchers, sources/ sources)
    "render",    # how an area's representation becomes pixels (4D Gaussians, synth's ray caster)
}
# Shared names outside the roles still allowed: name -> the modules that share it.
ALLOWED_SHARED_NAMES: dict[str, set[str]] = {}
# tests/ folders that are no area: cross-cutting suites, and the toy pipeline's files.
NOT_AREAS = {"suites", "fixtures"}
# Areas with no tests/<area>/ (none: every area has its folder).
AREAS_WITHOUT_TESTS: set[str] = set()


def module_files(root: Path = LIB) -> dict[str, Path]:
    """{dotted module name: file} of every module under `root` (the dshgs folder)."""
    out = {}
    for f in sorted(root.rglob("*.py")):
        if "__pycache__" in f.parts:
            continue
        parts = [PACKAGE, *f.relative_to(root).with_suffix("").parts]
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def _containing_module(name: str, modules: dict) -> str | None:
    """The module that defines `name` (a module, or an attribute of one), if it is ours."""
    while name not in modules and "." in name:
        name = name.rpartition(".")[0]
    return name if name in modules else None


def imports_of(module: str, modules: dict[str, Path]) -> set[str]:
    """The dshgs modules `module` imports anywhere in its file. `from P import x` depends on
    the submodule P.x when there is one, else on P itself (a package: its __init__)."""
    path = modules[module]
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out: set[str | None] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out.update(_containing_module(a.name, modules) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            for a in node.names:
                sub = f"{base}.{a.name}"
                out.add(sub if sub in modules else _containing_module(base, modules))
    out.discard(module)
    return {m for m in out if m is not None}


def import_graph(root: Path = LIB) -> dict[str, set[str]]:
    modules = module_files(root)
    return {m: imports_of(m, modules) for m in modules}


def cycles(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """The strongly connected components with more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found = []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:  # v is the root of a component: pop it off the stack
            component = {stack.pop()}
            while v not in component:
                component.add(stack.pop())
            if len(component) > 1:
                found.append(frozenset(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def one_loop(graph: dict[str, set[str]], component: frozenset[str]) -> list[str]:
    """A shortest import loop through the component's first module, for the failure message."""
    start = min(component)
    came_from = {start: None}
    todo = deque([start])
    while todo:
        v = todo.popleft()
        for w in sorted(graph[v] & component):
            if w == start:
                path = [v]
                while path[-1] != start:
                    path.append(came_from[path[-1]])
                return [*reversed(path), start]
            if w not in came_from:
                came_from[w] = v
                todo.append(w)
    return sorted(component)


def test_lib_has_no_import_cycle():
    graph = import_graph()
    found = cycles(graph)
    new = [c for c in found if c not in ALLOWED_CYCLES]
    assert not new, "import cycles in lib/dshgs:\n" + "\n".join(
        f"  {' -> '.join(one_loop(graph, c))}   (modules: {', '.join(sorted(c))})" for c in new)
    gone = [sorted(c) for c in ALLOWED_CYCLES if c not in found]
    assert not gone, f"allowed cycles that no longer exist (delete them from ALLOWED_CYCLES): {gone}"


def test_no_two_modules_share_a_file_name():
    by_name: dict[str, set[str]] = {}
    for module, path in module_files().items():
        by_name.setdefault(path.stem, set()).add(module)
    shared = {n: ms for n, ms in by_name.items() if len(ms) > 1 and n not in ROLE_NAMES}
    new = {n: sorted(ms) for n, ms in shared.items() if ALLOWED_SHARED_NAMES.get(n) != ms}
    assert not new, f"modules sharing a file name (rename one; or, for a role name, add it to ROLE_NAMES): {new}"
    gone = sorted(set(ALLOWED_SHARED_NAMES) - set(shared))
    assert not gone, f"allowed shared names no longer shared (delete them from ALLOWED_SHARED_NAMES): {gone}"


def test_the_graph_sees_lazy_relative_and_package_imports(tmp_path):
    """The reader itself, on a made-up package: a cycle closed by an import inside a function
    is found; `from . import sub` in a package's __init__ is that package's own business."""
    root = tmp_path / PACKAGE
    (root / "a").mkdir(parents=True)
    (root / "__init__.py").write_text("")
    (root / "a" / "__init__.py").write_text("from . import x\nfrom .y import f\n")
    (root / "a" / "x.py").write_text("import dshgs.b.z\n")
    (root / "a" / "y.py").write_text("def f():\n    from ..b import z\n")
    (root / "b").mkdir()
    (root / "b" / "__init__.py").write_text("")
    (root / "b" / "z.py").write_text("def g():\n    from dshgs.a.x import name\n")
    graph = import_graph(root)
    assert graph["dshgs.a"] == {"dshgs.a.x", "dshgs.a.y"}
    assert graph["dshgs.a.y"] == {"dshgs.b.z"}
    assert cycles(graph) == [frozenset({"dshgs.a.x", "dshgs.b.z"})]
    assert one_loop(graph, cycles(graph)[0]) == ["dshgs.a.x", "dshgs.b.z", "dshgs.a.x"]


def test_tests_mirror_the_package():
    areas = {d.name for d in LIB.iterdir() if d.is_dir() and any(d.glob("*.py"))}
    folders = {d.name for d in TESTS.iterdir() if d.is_dir() and any(d.rglob("*.py"))}  # not a stale __pycache__
    stray = folders - NOT_AREAS - areas
    assert not stray, f"tests/ folders that are no lib/dshgs area: {sorted(stray)}"
    assert areas - folders == AREAS_WITHOUT_TESTS, f"areas without tests/<area>/: {sorted(areas - folders)}"
    by_name: dict[str, list[str]] = {}
    for f in sorted(TESTS.rglob("test_*.py")):
        by_name.setdefault(f.name, []).append(f.relative_to(TESTS).as_posix())
    assert not [v for v in by_name.values() if len(v) > 1], {k: v for k, v in by_name.items() if len(v) > 1}
