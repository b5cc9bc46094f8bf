"""A digest of the code that makes an artifact: the source of a module and of every htnlift module
it may import (its static import closure: every `import` statement, the ones inside functions
too), and the versions of the libraries it names. An artifact cached under it is never taken for
one that other code would have made, which lets a cache outlive a checkout (the tests' trained
parsers are kept between clones this way, as PANDA's build is)."""

from __future__ import annotations

import ast
import hashlib
from collections.abc import Iterator
from functools import lru_cache
from importlib import metadata
from pathlib import Path

PACKAGE = "htnlift"
ROOT = Path(__file__).resolve().parents[1]  # the htnlift package: services/ in a checkout


def _module_file(module: str, root: Path = ROOT) -> Path | None:
    parts = module.split(".")[1:]
    base = root.joinpath(*parts)
    for candidate in (base / "__init__.py", base.with_suffix(".py")):
        if candidate.is_file():
            return candidate
    return None  # a name imported from a module (`from .x import name`), or not ours


def import_statements(path: Path, module: str) -> Iterator[tuple[str, tuple[str, ...], bool]]:
    """Each htnlift import of a source file (module is its dotted name), at any depth, inside
    functions too, resolved to an absolute name: (the module imported from, the names taken from
    it, whether the statement names no module: `from . import x`). `import a.b` is (a.b, (), False)."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                stem = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(stem + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            if base == PACKAGE or base.startswith(PACKAGE + "."):
                yield base, tuple(a.name for a in node.names), node.module is None
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name == PACKAGE or a.name.startswith(PACKAGE + "."):
                    yield a.name, (), False


def _imported(path: Path, module: str) -> set[str]:
    """The htnlift modules (and names, which _module_file drops) a source file imports."""
    found: set[str] = set()
    for base, names, _ in import_statements(path, module):
        found.add(base)
        found.update(f"{base}.{name}" for name in names)
    return found


def import_closure(module: str, root: Path = ROOT) -> tuple[Path, ...]:
    """The source files of a module and of every htnlift module it may import, and their packages.
    (The standard library's modulefinder would walk torch and every other library too.)"""
    seen: dict[str, Path] = {}
    todo = [module]
    while todo:
        name = todo.pop()
        path = _module_file(name, root)
        if path is None or name in seen:
            continue
        seen[name] = path
        parts = name.split(".")
        todo += [".".join(parts[:i]) for i in range(1, len(parts))]  # its packages' __init__ run first
        todo += _imported(path, name)
    return tuple(sorted(set(seen.values())))


@lru_cache(maxsize=16)
def source_digest(module: str, libraries: tuple[str, ...] = ()) -> str:
    """sha256 of the module's import closure (paths and bytes) and the installed versions of the
    named distributions ("absent" for one not installed)."""
    if _module_file(module) is None:
        raise ValueError(f"{module} is not an htnlift module")
    h = hashlib.sha256()
    for path in import_closure(module):
        h.update(path.relative_to(ROOT).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    for lib in libraries:
        try:
            version = metadata.version(lib)
        except metadata.PackageNotFoundError:
            version = "absent"
        h.update(f"{lib}=={version}\0".encode())
    return h.hexdigest()
