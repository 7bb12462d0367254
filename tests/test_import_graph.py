"""The import graph the architecture promises (docs/design.md §4), read statically from the source:
the library never imports the app or the commands, the app never imports the commands, no two
project modules import each other (directly or around a loop; an import under `if TYPE_CHECKING:`
counts too: a circle of annotations is still two modules that each need the other), and only the
commands import lazily (inside functions, to keep `main.py --help` fast): a library or app module
says what it needs at its top."""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("lirafusion", "app", "commands")
# Who may import whom: a package may never import one listed for it.
FORBIDDEN = {"lirafusion": ("app", "commands"), "app": ("commands",)}
LAZY_IMPORTS_ALLOWED = ("commands",)
# (importing module, imported module): the one measured exception in the library. Importing
# `nuscenes.utils.splits` runs the devkit package's __init__ (matplotlib, scikit-learn): 3.0 s here
# (`python -X importtime -c "import nuscenes.utils.splits"`), paid by every simulation worker, while
# only the bench preset's scene list needs it.
LAZY_IMPORT_EXCEPTIONS = {("lirafusion.sim.datasets", "nuscenes.utils.splits")}


@dataclass(frozen=True)
class Import:
    source: str  # importing module
    target: str  # imported module: the deepest project module the statement names, else the name itself
    line: int
    in_function: bool
    type_checking: bool
    in_project: bool


def module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def project_modules() -> dict[str, Path]:
    return {module_name(p): p for pkg in PACKAGES for p in sorted((REPO / pkg).rglob("*.py"))}


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The deepest project module `name` (a.b.c, maybe a.b.attribute) refers to."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in modules:
            return candidate
    return None


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def imports_of(module: str, path: Path, modules: dict[str, Path]) -> list[Import]:
    out: list[Import] = []

    def visit(node: ast.AST, in_function: bool, type_checking: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                visit(child, True, type_checking)
            elif isinstance(child, ast.If) and _is_type_checking(child):
                visit(child, in_function, True)
            elif isinstance(child, ast.Import):
                for alias in child.names:
                    target = _resolve(alias.name, modules)
                    out.append(Import(module, target or alias.name, child.lineno, in_function, type_checking,
                                      target is not None))
            elif isinstance(child, ast.ImportFrom):
                if child.level:  # relative: from the module's package, up level - 1 packages
                    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
                    base = package[: len(package) - child.level + 1]
                    name = ".".join([*base, *([child.module] if child.module else [])])
                else:
                    name = child.module or ""
                for alias in child.names:
                    target = _resolve(f"{name}.{alias.name}", modules) or _resolve(name, modules)
                    if target != module:
                        out.append(Import(module, target or name, child.lineno, in_function, type_checking,
                                          target is not None))
            else:
                visit(child, in_function, type_checking)

    visit(ast.parse(path.read_text(), str(path)), False, False)
    return out


def all_imports() -> list[Import]:
    modules = project_modules()
    return [imp for name, path in modules.items() for imp in imports_of(name, path, modules)]


def find_cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each as a sorted list."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []
    counter = [0]

    def strongconnect(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                strongconnect(w)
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

    for v in sorted(edges):
        if v not in index:
            strongconnect(v)
    return cycles


def _where(imp: Import) -> str:
    return f"{imp.source} (line {imp.line}) imports {imp.target}"


def test_the_library_never_imports_the_app_or_the_commands():
    bad = [_where(i) for i in all_imports()
           if i.in_project and i.target.split(".")[0] in FORBIDDEN.get(i.source.split(".")[0], ())]
    assert not bad, "layering broken:\n" + "\n".join(bad)


def test_no_import_circles():
    edges: dict[str, set[str]] = {}
    for imp in all_imports():
        if imp.in_project:  # TYPE_CHECKING imports included
            edges.setdefault(imp.source, set()).add(imp.target)
    cycles = find_cycles(edges)
    assert not cycles, "import circles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_only_the_commands_import_inside_functions():
    bad = [_where(i) for i in all_imports()
           if i.in_function and not i.type_checking and i.source.split(".")[0] not in LAZY_IMPORTS_ALLOWED
           and (i.source, i.target) not in LAZY_IMPORT_EXCEPTIONS]
    assert not bad, "lazy imports outside commands/ (import at the module's top):\n" + "\n".join(bad)


def test_the_checker_sees_a_circle_and_a_lazy_import(tmp_path):
    # The rules above pass vacuously if the walker sees nothing: check it on a known graph.
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    src = tmp_path / "m.py"
    src.write_text("import lirafusion.config\nfrom typing import TYPE_CHECKING\n\nif TYPE_CHECKING:\n"
                   "    from lirafusion.sim.world import World\n\ndef f():\n    from lirafusion.model import detector\n"
                   "    import torch\n")
    found = imports_of("x", src, project_modules())
    assert [(i.target, i.in_function, i.type_checking, i.in_project) for i in found] == [
        ("lirafusion.config", False, False, True), ("typing", False, False, False),
        ("lirafusion.sim.world", False, True, True), ("lirafusion.model.detector", True, False, True),
        ("torch", True, False, False)]
    assert len(all_imports()) > 200
