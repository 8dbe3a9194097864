"""Which code each process may load, checked on the full import closure (tests/import_graph.py).

A role's process builds the ``sonarmap`` parser (services/commands/cli.py and the modules it registers
subcommands from), then imports its role's command (services/commands/ingest.py, mapper.py, api.py) and
runs it. Its closure may hold only its own package,
the domain packages it serves, ``schemas/`` and the shared runtime below; the ingest loads no numba and
no web framework, and nothing the api loads is the mapper's.

The api does load numba, through services/planning only: plans, steering and costmaps are computed on
the api replica that is asked (replicas scale out, docs/architecture.md), from map regions the mappers
send. That is the one jitted package it may import.
"""

from __future__ import annotations

import pytest

from tests.import_graph import closure, imports_of, local_modules, module_level_cycles

# services/runtime: errors, logging, files, the frames between roles, the snapshot files, the API key
# store (read by ``sonarmap keys``, the api and the launchers), geometry, progress lines, a sized LRU
# (the render and costmap caches), the PNG encoder.
RUNTIME = ("services.runtime",)
# The parser every process builds (services/commands/cli.py) and the modules it registers subcommands
# from; not services/commands/run.py, which the other subcommands name as strings.
PARSER = {
    "services", "services.commands", "services.commands.cli", "services.commands.flags", "services.commands.roles",
    "services.commands.keys", "services.commands.status", "services.commands.launch", "services.commands.secure_config",
}  # fmt: skip


def _shared(module: str) -> bool:
    return module in PARSER or _inside(module, RUNTIME)


ROLES = {
    # role: (entry module, packages and modules it may load besides SHARED and schemas)
    "ingest": ("services.commands.ingest", ("services.ingest",)),
    "mapper": ("services.commands.mapper", ("services.mapper", "services.features", "services.planning")),
    "api": ("services.commands.api", ("services.api", "services.planning", "services.quality")),
}
FORBIDDEN_THIRD_PARTY = {
    "ingest": {"numba", "fastapi", "starlette", "uvicorn"},
    "mapper": {"fastapi", "starlette", "uvicorn"},
    "api": set(),
}


def _inside(module: str, prefixes: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def test_the_parser_every_process_builds_loads_no_role() -> None:
    local, third = closure(["services.commands.cli"])
    strays = sorted(m for m in local if not _shared(m) and not _inside(m, ("schemas",)))
    assert not strays, strays
    assert not third & {"numba", "numpy", "fastapi", "starlette", "uvicorn", "pydantic"}, sorted(third)


@pytest.mark.parametrize("role", sorted(ROLES))
def test_a_role_loads_only_its_own_package_schemas_and_shared_runtime(role: str) -> None:
    entry, own = ROLES[role]
    local, third = closure(["services.commands.cli", entry])
    strays = sorted(m for m in local if m != entry and not _shared(m) and not _inside(m, ("schemas", *own)))
    assert not strays, f"sonarmap {role} loads {strays}"
    assert not third & FORBIDDEN_THIRD_PARTY[role], sorted(third & FORBIDDEN_THIRD_PARTY[role])


def test_numba_in_the_api_comes_from_planning_kernels_only() -> None:
    local, _ = closure(["services.commands.cli", "services.commands.api"])
    importers = sorted(m for m in local if "numba" in imports_of(m))
    assert importers, "the api plans with the jitted planning kernels"
    assert all(m.startswith("services.planning.kernels_") for m in importers), importers


def test_schemas_import_no_local_package() -> None:
    for module in local_modules("schemas"):
        local, _ = closure([module])
        assert all(_inside(m, ("schemas",)) for m in local), (module, sorted(local))


def test_clients_never_import_services() -> None:
    for module in local_modules("clients"):
        local, _ = closure([module])
        assert not any(_inside(m, ("services",)) for m in local), (module, sorted(m for m in local if "services" in m))


def test_kernels_import_no_transport_validation_or_web_code() -> None:
    modules = [m for p in ("services", "clients") for m in local_modules(p)]
    kernels = [m for m in modules if m.rpartition(".")[2].startswith("kernels")]
    assert len(kernels) >= 8  # the mapper's, planning's, the line finder's
    for module in kernels:
        _, third = closure([module])
        assert not third & {"zenoh", "pydantic", "fastapi", "starlette", "uvicorn"}, (module, sorted(third))


def test_no_module_level_import_cycles() -> None:
    modules = [m for p in ("services", "schemas", "clients") for m in local_modules(p)]
    assert module_level_cycles(modules) == []


def test_the_closure_follows_lazy_imports_and_skips_typing_only_ones() -> None:
    """The closure follows lazy imports and skips TYPE_CHECKING ones: the ingest's node really reaches
    sqlite3 through its journal, and services/mapper/map_state.py's typing-only import of the service is
    not an edge."""
    local, third = closure(["services.ingest.node"])
    assert "services.ingest.journal" in local and "sqlite3" in third
    assert "services.mapper.service" not in imports_of("services.mapper.map_state")
    assert "services.mapper.service" in imports_of("services.commands.mapper")


def test_every_subcommand_names_a_function_that_exists() -> None:
    """services/commands/cli.py names implementations as ``"module:function"``: each must be a top-level function of
    a module in the tree (read with ast, so nothing of the role is imported here)."""
    import argparse
    import ast

    from services.commands.cli import build_parser
    from tests.import_graph import module_file

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    named = {name: p.get_default("func") for name, p in sub.choices.items()}
    strings = {name: f for name, f in named.items() if isinstance(f, str)}
    assert {"serve", "ingest", "mapper", "api", "sim", "import"} <= set(strings), sorted(strings)
    for name, target in strings.items():
        module, _, func = target.partition(":")
        path = module_file(module)
        assert path is not None, (name, target)
        defs = {n.name for n in ast.parse(path.read_text()).body if isinstance(n, ast.FunctionDef)}
        assert func in defs, (name, target)
    assert all(callable(f) for f in named.values() if not isinstance(f, str))


def test_no_module_imports_another_modules_private_names() -> None:
    """What one module needs of another is public (the kernels' shared helpers live in kernels_common.py);
    a leading underscore means "this module's own"."""
    import ast

    from tests.import_graph import module_file

    strays = []
    for module in (m for p in ("services", "schemas", "clients") for m in local_modules(p)):
        path = module_file(module)
        assert path is not None
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in (
                    "services", "schemas", "clients"):  # fmt: skip
                strays += [f"{module}: {node.module}.{a.name}" for a in node.names
                           if a.name.startswith("_") and not a.name.startswith("__")]  # fmt: skip
    assert not strays, strays
