"""The floors of docs/architecture.md, checked on the source.

import-linter cannot follow the ``package-dir`` layout (``servoid.core`` lives in ``core/`` beside
``servoid/``), so the import graph is built here from the AST: every import, at module level or
inside a function, relative ones resolved.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: Package → folder, and its floor (a floor imports only floors below it, and itself).
FOLDER_OF = {"servoid.core": "core", "servoid.edge": "edge", "servoid.sim": "sim", "servoid.drivers": "drivers",
             "servoid.service": "service", "servoid": "servoid"}
FLOOR = {"servoid.core": 0, "servoid.edge": 1, "servoid.sim": 2, "servoid.drivers": 2, "servoid.service": 2,
         "servoid": 3}
#: Third-party packages each floor may import (core: numerics only; numba compiles core/kernels.py's loops).
THIRD_PARTY = {
    "servoid.core": {"numpy", "scipy", "numba"},
    "servoid.edge": {"numpy", "scipy", "zenoh", "rerun", "pymavlink", "can", "dronecan", "pyulog"},
    "servoid.sim": {"numpy", "scipy", "can", "dronecan", "rerun", "matplotlib"},
    "servoid.drivers": {"numpy", "zenoh", "can", "dronecan"},
    "servoid.service": {"numpy", "zenoh", "pyarrow"},
    "servoid": {"numpy", "zenoh", "matplotlib", "tqdm"},
}
#: The only modules allowed an import-time write to os.environ (each says why in its docstring).
ENVIRONMENT_SETTERS = {"servoid.edge.mavlink", "servoid.edge.recording", "servoid.edge.blas", "servoid.edge.bus"}


def package_of(module: str) -> str:
    return next(p for p in sorted(FOLDER_OF, key=len, reverse=True) if module == p or module.startswith(p + "."))


def source_files() -> dict[str, Path]:
    """Module name → file, for every source module of the six packages."""
    out = {}
    for package, folder in FOLDER_OF.items():
        base = ROOT / folder
        files = base.glob("*.py") if package == "servoid" else base.rglob("*.py")
        for path in files:
            rel = path.relative_to(base).with_suffix("").parts
            name = ".".join((package, *rel))
            out[name[: -len(".__init__")] if name.endswith(".__init__") else name] = path
    return out


def imports_of(source: str, module: str, is_package: bool) -> list[tuple[str, list[str], bool]]:
    """``(imported module, imported names, at module level)`` for every import of a source text."""
    tree = ast.parse(source)
    top = {id(n) for n in tree.body} | {id(n) for stmt in tree.body if isinstance(stmt, (ast.If, ast.Try))
                                        for n in ast.walk(stmt)}
    here = module.split(".") if is_package else module.split(".")[:-1]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(alias.name, [], id(node) in top) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = here[: len(here) - node.level + 1] if node.level else []
            name = ".".join(base + ([node.module] if node.module else []))
            out.append((name, [alias.name for alias in node.names], id(node) in top))
    return out


def graph() -> dict[str, list[tuple[str, list[str], bool]]]:
    files = source_files()
    return {m: imports_of(p.read_text(), m, p.name == "__init__.py") for m, p in files.items()}


GRAPH = graph()
MODULES = set(GRAPH)


def resolve(name: str, names: list[str]) -> list[str]:
    """The servoid modules an import statement loads (``from pkg import mod`` counts ``pkg.mod``)."""
    if name not in MODULES and not name.startswith("servoid"):
        return []
    hits = [f"{name}.{n}" for n in names if f"{name}.{n}" in MODULES]
    return hits + ([name] if name in MODULES else [])


def servoid_edges(module_level_only: bool = False) -> dict[str, set[str]]:
    return {m: {t for name, names, top in imps if top or not module_level_only for t in resolve(name, names) if t != m}
            for m, imps in GRAPH.items()}


def test_checker_sees_relative_and_function_level_imports():
    """The checker itself must see ``from ..x import y`` and imports inside functions (else the rules
    below could never fail)."""
    src = "from ..core import signals\ndef f():\n    from servoid.service import app\n"
    got = imports_of(src, "servoid.drivers.files.x", False)
    assert ("servoid.drivers.core", ["signals"], True) in got
    assert ("servoid.service", ["app"], False) in got
    assert resolve("servoid.service", ["app"]) == ["servoid.service.app", "servoid.service"]
    assert "servoid.sim.plants.specs" in servoid_edges()["servoid.sim.plants.closed_loop"]


@pytest.mark.parametrize("package", sorted(FOLDER_OF))
def test_floors_import_only_floors_below(package):
    """Lower floors never import higher ones, and the floors of one level do not import each other."""
    bad = []
    for module, targets in servoid_edges().items():
        if package_of(module) != package:
            continue
        for target in targets:
            other = package_of(target)
            if other != package and FLOOR[other] >= FLOOR[package]:
                bad.append(f"{module} imports {target}")
    assert bad == []


@pytest.mark.parametrize("package", sorted(FOLDER_OF))
def test_third_party_imports_per_floor(package):
    stdlib = sys.stdlib_module_names
    bad = []
    for module, imps in GRAPH.items():
        if package_of(module) != package:
            continue
        for name, _, _ in imps:
            root = name.split(".")[0]
            if name and root != "servoid" and root not in stdlib and root not in THIRD_PARTY[package]:
                bad.append(f"{module} imports {name}")
    assert bad == []


def test_no_import_cycles():
    """No cycle among servoid modules, counting imports inside functions too (Tarjan's SCCs)."""
    edges = servoid_edges()
    index, low, stack, on_stack, cycles = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for v in sorted(edges):
        if v not in index:
            visit(v)
    assert cycles == []


def test_no_private_names_imported_across_modules():
    bad = [f"{module} imports {name}.{n}" for module, imps in GRAPH.items() for name, names, _ in imps
           if name.startswith("servoid") for n in names if n.startswith("_") and n != "__version__"]
    assert bad == []


def test_no_import_time_environment_writes_outside_the_wrappers():
    bad = []
    for module, path in source_files().items():
        tree = ast.parse(path.read_text())
        for stmt in tree.body:
            text = ast.unparse(stmt)
            if "os.environ" in text and re.search(r"os\.environ(\[|\.setdefault|\.update)", text):
                if module not in ENVIRONMENT_SETTERS:
                    bad.append(module)
    assert bad == []
    assert sum('environ["MAVLINK20"]' in p.read_text() for p in source_files().values()) == 1


@pytest.mark.parametrize("package", sorted(FOLDER_OF))
def test_each_floor_says_what_lives_there_and_what_it_may_import(package):
    doc = ast.get_docstring(ast.parse(source_files()[package].read_text())) or ""
    assert "What lives here" in doc or "top floor" in doc, package
    assert "May import" in doc or "may import" in doc, package


def test_every_error_class_is_a_servoid_error_and_a_builtin():
    from servoid.core.errors import ServoIdError

    bad = []
    for module in sorted(MODULES):
        mod = importlib.import_module(module)
        for _, cls in inspect.getmembers(mod, inspect.isclass):
            if cls.__module__ != module or not issubclass(cls, Exception) or cls.__name__.startswith("_"):
                continue
            builtin = [b for b in cls.__mro__ if b.__module__ == "builtins" and b not in (Exception, BaseException,
                                                                                        object)]
            if not issubclass(cls, ServoIdError) or (cls is not ServoIdError and not builtin):
                bad.append(f"{module}.{cls.__name__}")
    assert bad == []


def test_code_cites_only_documents_of_the_repository():
    """Comments and docstrings cite docs/… files that exist, never the workplace's shared documents."""
    bad = []
    for path in [*source_files().values(), *ROOT.glob("tests/**/*.py"), *ROOT.glob("benchmarks/*.py")]:
        text = path.read_text()
        for match in re.finditer(r"(?<![\w/.-])((?:docs/)?[\w-]+\.md)\b", text):
            cited = match.group(1)
            if not cited.startswith("docs/") or not (ROOT / cited).is_file():
                if cited not in ("README.md", "summary.md"):
                    bad.append(f"{path.relative_to(ROOT)}: {cited}")
    assert bad == []
