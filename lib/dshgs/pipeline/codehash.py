"""What a stage's cache key hashes: the code that runs, and nothing else.

    files = code_files(stage_folder)      # {"stage:05_static/stage.py": sha256, "dshgs/static/train.py": ...}
    digest = code_digest(files)

The files are the stage folder's Python sources, every `dshgs` module they import,
transitively (read from the source, so imports inside functions count too), the `__init__`
of every package on the way, and the native sources a module names (a string literal such as
"cpu_kernel.cpp" beside it) with every file they `#include "..."`: compiled kernels are code. Documentation is not code: a README
edit changes no key. A module that imports by computed name (`import_module(f".{x}")`, a
backend registry) pulls in every module of its package, so the set never misses a file that
could run. Third-party packages are not hashed here; their versions are in the manifest.
"""
from __future__ import annotations

import ast
import hashlib
import os
import re
from functools import lru_cache
from pathlib import Path

PACKAGE = "dshgs"
NATIVE_SUFFIXES = (".cpp", ".cc", ".c", ".h", ".hpp", ".cu", ".cuh")
_DYNAMIC_IMPORTS = {"import_module", "__import__"}
_MODULE_NAME = re.compile(rf"^{PACKAGE}(\.[A-Za-z_][A-Za-z0-9_]*)+$")


def package_dir() -> Path:
    """The folder of the `dshgs` package that runs (the checkout's lib/dshgs, or site-packages)."""
    import dshgs

    return Path(dshgs.__file__).resolve().parent


def _file_digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _module_file(name: str, root: Path) -> Path | None:
    """dshgs.a.b -> root/a/b.py or root/a/b/__init__.py (root is the dshgs folder)."""
    parts = name.split(".")[1:]
    base = root.joinpath(*parts)
    for cand in (base.with_suffix(".py") if parts else None, base / "__init__.py"):
        if cand is not None and cand.is_file():
            return cand
    return None


def _module_name(path: Path, root: Path) -> str:
    rel = path.relative_to(root).with_suffix("")
    parts = [PACKAGE, *rel.parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


@lru_cache(maxsize=4096)
def _scan(path: Path, mtime_ns: int, size: int, package: str | None) -> tuple[frozenset, frozenset, bool]:
    """(candidate module names, native files beside it, uses a dynamic import) of one file.
    `package`: the dotted package the file belongs to (None: outside dshgs, e.g. stage.py)."""
    tree = ast.parse(path.read_bytes(), filename=str(path))
    names: set[str] = set()
    native: set[str] = set()
    dynamic = False
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                if package is None:
                    continue
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            names.add(mod)
            names.update(f"{mod}.{a.name}" for a in node.names if a.name != "*")
        elif isinstance(node, ast.Call):
            f = node.func
            fname = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else None
            dynamic |= fname in _DYNAMIC_IMPORTS
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            v = node.value
            if _MODULE_NAME.match(v):
                names.add(v)
            elif v.endswith(NATIVE_SUFFIXES) and "/" not in v and (path.parent / v).is_file():
                native.add(v)
    return frozenset(n for n in names if n == PACKAGE or n.startswith(PACKAGE + ".")), frozenset(native), dynamic


def _scan_file(path: Path, package: str | None):
    st = path.stat()
    return _scan(path, st.st_mtime_ns, st.st_size, package)


_INCLUDE = re.compile(rb'^\s*#\s*include\s*"([^"]+)"', re.M)


def _native_closure(source: Path) -> list[Path]:
    """A native source and every file it #includes with quotes, transitively (relative to
    the including file): the parts of one translation unit."""
    seen: list[Path] = []
    todo = [Path(os.path.normpath(source))]
    while todo:
        f = todo.pop()
        if f in seen or not f.is_file():
            continue
        seen.append(f)
        todo.extend(Path(os.path.normpath(f.parent / m.decode())) for m in _INCLUDE.findall(f.read_bytes()))
    return seen


def code_files(stage_folder: Path, root: Path | None = None) -> dict[str, str]:
    """{label: sha256} of every file whose change can change what the stage computes.
    Labels: "stage:<folder>/<file>" for the stage's own sources, "dshgs/<path>" for the library."""
    root = Path(root) if root is not None else package_dir()
    stage_folder = Path(stage_folder)
    out: dict[str, str] = {}
    todo: list[str] = []
    for f in sorted(stage_folder.rglob("*.py")):
        if "__pycache__" in f.parts:
            continue
        out[f"stage:{stage_folder.name}/{f.relative_to(stage_folder).as_posix()}"] = _file_digest(f)
        names, _, _ = _scan_file(f, None)
        todo.extend(names)
    seen: set[Path] = set()

    def add(path: Path) -> None:
        if path in seen:
            return
        seen.add(path)
        label = f"{PACKAGE}/{path.relative_to(root).as_posix()}"
        out[label] = _file_digest(path)
        mod = _module_name(path, root)
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        names, native, dynamic = _scan_file(path, package)
        todo.extend(names)
        for n in native:
            for f in _native_closure(path.parent / n):
                out[f"{PACKAGE}/{f.relative_to(root).as_posix()}"] = _file_digest(f)
        if dynamic:
            todo.extend(_module_name(p, root) for p in sorted(path.parent.glob("*.py")))
        # importing a.b.c runs a/__init__.py and a/b/__init__.py first
        parent = path.parent if path.name != "__init__.py" else path.parent.parent
        while parent != root.parent and (parent / "__init__.py").is_file() and root in (parent, *parent.parents):
            add(parent / "__init__.py")
            parent = parent.parent

    while todo:
        f = _module_file(todo.pop(), root)
        if f is not None:
            add(f)
    return dict(sorted(out.items()))


def code_digest(files: dict[str, str]) -> str:
    h = hashlib.sha256()
    for label, digest in sorted(files.items()):
        h.update(f"{label}\0{digest}\n".encode())
    return h.hexdigest()


def changed_files(old: dict[str, str] | None, new: dict[str, str]) -> list[str]:
    """Labels added, removed or edited between two code_files() results (sorted)."""
    old = old or {}
    return sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
