"""The project's import graph, read from the source with ``ast`` (nothing is imported).

An edge is any ``import`` or ``from ... import`` of a local package (``services``, ``schemas``,
``clients``), at module level or inside a function (a lazy import still runs in the process that calls
it), except under ``if TYPE_CHECKING:``, which never runs. Third-party imports are kept by their top-level
name. A ``"module:function"`` string (how services/commands/cli.py names a subcommand's implementation) is not an
import: that module is loaded only by the subcommand that names it.
"""

from __future__ import annotations

import ast
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LOCAL = ("services", "schemas", "clients")


def module_file(module: str) -> Path | None:
    """The file of a local module or package, or None if there is none."""
    path = ROOT.joinpath(*module.split("."))
    if (path / "__init__.py").is_file():
        return path / "__init__.py"
    if path.with_suffix(".py").is_file():
        return path.with_suffix(".py")
    return None


def local_modules(package: str) -> list[str]:
    """Every module of a local package, dotted."""
    base = ROOT / package
    out = []
    for path in sorted(base.rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
        out.append(".".join(parts))
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


@cache
def imports_of(module: str, *, module_level_only: bool = False) -> frozenset[str]:
    """What ``module`` imports: local modules dotted (a ``from pkg import name`` of a submodule counts as
    that submodule), third-party packages by top-level name."""
    path = module_file(module)
    if path is None:
        return frozenset()
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.orelse:
                visit(child)
            return
        if module_level_only and isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
            return
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*parts, base] if base else parts)
            found.add(base)
            if base.split(".")[0] in LOCAL:
                found.update(f"{base}.{a.name}" for a in node.names if module_file(f"{base}.{a.name}") is not None)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return frozenset(found)


def closure(entries: list[str]) -> tuple[set[str], set[str]]:
    """(local modules, third-party top-level packages) a process loads once it has imported ``entries``
    and run any of their functions: the transitive closure, parent packages included."""
    local: set[str] = set()
    third: set[str] = set()
    todo = list(entries)
    while todo:
        module = todo.pop()
        if module in local:
            continue
        if module.split(".")[0] not in LOCAL:
            third.add(module.split(".")[0])
            continue
        if module_file(module) is None:
            continue  # a name imported from a module, not a module
        local.add(module)
        parts = module.split(".")
        todo.extend(".".join(parts[:k]) for k in range(1, len(parts)))
        todo.extend(imports_of(module))
    return local, third


def module_level_cycles(modules: list[str]) -> list[list[str]]:
    """Import cycles among ``modules`` through module-level imports (the ones that can fail half-initialised)."""
    graph = {m: sorted(i for i in imports_of(m, module_level_only=True) if i in modules and i != m) for m in modules}
    cycles: list[list[str]] = []
    state: dict[str, int] = {}
    stack: list[str] = []

    def walk(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in graph[m]:
            if state.get(n) == 1:
                cycles.append([*stack[stack.index(n) :], n])
            elif n not in state:
                walk(n)
        stack.pop()
        state[m] = 2

    for m in modules:
        if m not in state:
            walk(m)
    return cycles
