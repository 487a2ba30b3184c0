"""Which source files a stage's results depend on, found from its entry module's imports.

A stage's code hash (see :mod:`facepipe.runner`) covers its stage file, every project
module its entry module imports, directly or not, and the non-Python files those
modules read (``kernels/*.cl`` once ``facepipe.render`` is reached) or the stage
file's ``code`` globs name. The imports are read with :mod:`ast`, without importing
anything: ``import a.b``, ``from a import b`` (``a.b`` when that is a module),
relative imports, and imports inside functions or ``if`` blocks all count; a module
counts with the ``__init__.py`` of every package above it, since importing it runs
them. Only modules whose source lies in one of the search roots (the project, the
pipeline's directory) are followed; third-party packages are pinned by
``pyproject.toml`` instead. Imports by computed name (``importlib.import_module(s)``)
cannot be seen; the stage's ``entry`` and ``items`` functions are the only ones the
runner resolves that way.
"""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

from facepipe import KERNEL_DIR, PROJECT_ROOT

# Non-Python files read by a package's modules at run time: package -> (folder, glob).
DATA_FILES: dict[str, tuple[Path, str]] = {
    "facepipe.render": (KERNEL_DIR, "*.cl"),
}


def _module_file(name: str, roots: tuple[Path, ...]) -> Path | None:
    """Source file of module ``name`` under one of ``roots`` (``a/b.py`` or ``a/b/__init__.py``)."""
    rel = Path(*name.split("."))
    for root in roots:
        for candidate in (root / rel.with_suffix(".py"), root / rel / "__init__.py"):
            if candidate.is_file():
                return candidate
    return None


def _imported_names(path: Path, module: str) -> set[str]:
    """Module names ``path`` (module ``module``) may import, relative imports made absolute.

    ``from a import b`` yields ``a`` and ``a.b`` (the caller keeps ``a.b`` only when it
    is a module). A file that does not parse yields nothing here; importing it fails
    at run time with Python's own message.
    """
    try:
        tree = ast.parse(path.read_bytes(), filename=str(path))
    except (SyntaxError, ValueError):
        return set()
    is_package = path.name == "__init__.py"
    parts = module.split(".")
    package = parts if is_package else parts[:-1]
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)] if node.level - 1 <= len(package) else []
                if not base:
                    continue
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            if not prefix:
                continue
            names.add(prefix)
            names.update(f"{prefix}.{alias.name}" for alias in node.names if alias.name != "*")
    return names


def _with_parents(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[: i + 1]) for i in range(len(parts))]


def entry_roots(entry_module: str, extra: tuple[Path, ...] = ()) -> tuple[Path, ...]:
    """Search roots: ``extra`` and the project root, then wherever ``entry_module``'s top package lies.

    The last is found with :func:`importlib.util.find_spec` on the top-level name only,
    which imports nothing.
    """
    roots = list(dict.fromkeys([*(Path(r) for r in extra), PROJECT_ROOT]))
    if _module_file(entry_module, tuple(roots)) is None:
        spec = importlib.util.find_spec(entry_module.split(".")[0])
        if spec is not None and spec.origin and spec.origin not in ("built-in", "frozen"):
            origin = Path(spec.origin)
            roots.append(origin.parent.parent if origin.name == "__init__.py" else origin.parent)
    return tuple(roots)


def module_closure(entry_module: str, roots: tuple[Path, ...]) -> dict[str, Path]:
    """Every module ``entry_module`` reaches through imports, found under ``roots``: name -> file.

    Raises ``ModuleNotFoundError`` when the entry module itself is not under ``roots``.
    """
    if _module_file(entry_module, roots) is None:
        raise ModuleNotFoundError(f"module {entry_module!r} not found under {', '.join(map(str, roots))}")
    found: dict[str, Path] = {}
    todo = [entry_module]
    while todo:
        name = todo.pop()
        for candidate in _with_parents(name):
            if candidate in found:
                continue
            path = _module_file(candidate, roots)
            if path is None:
                continue  # third-party, standard library, a namespace package, or not a module (a name)
            found[candidate] = path
            todo.extend(n for n in _imported_names(path, candidate) if n not in found)
    return dict(sorted(found.items()))


def data_files(modules: dict[str, Path]) -> list[Path]:
    """The non-Python files (:data:`DATA_FILES`) of the packages among ``modules``."""
    out: list[Path] = []
    for package, (folder, pattern) in DATA_FILES.items():
        if any(m == package or m.startswith(package + ".") for m in modules):
            out.extend(sorted(folder.glob(pattern)))
    return out
