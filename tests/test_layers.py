"""The package's layers, read from the source: who may import whom, no import cycles, and no import
of the package's own modules hidden inside a function (which is how a cycle hides)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "ddpg_jax"

CORE = {
    "types",
    "config",
    "networks",
    "normalizer",
    "optim",
    "replay",
    "flat_replay",
    "noise",
    "augment",
    "inline_eval",
    "train",
}
FACADES = {"ddpg_jax", "ddpg_jax.ilqg", "ddpg_jax.dynamics"}


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path) -> list[tuple[str, bool]]:
    """(imported ddpg_jax module, imported inside a function) for every import in the file."""
    tree = ast.parse(path.read_text())
    local: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            local |= {id(n) for n in ast.walk(node) if isinstance(n, ast.Import | ast.ImportFrom)}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            # `from ddpg_jax.host import rundir` imports the module ddpg_jax.host.rundir; `from
            # ddpg_jax.config import Config` imports ddpg_jax.config
            subs = [f"{node.module}.{a.name}" for a in node.names]
            names = [s for s in subs if s in MODULES] or [node.module]
        else:
            continue
        for name in names:
            if name.split(".")[0] == "ddpg_jax" and (name in MODULES or name == "ddpg_jax"):
                found.append((name, id(node) in local))
    return found


MODULES = {module_name(p): p for p in PACKAGE.rglob("*.py")}
GRAPH = {m: {dep for dep, _ in imports(p) if dep != m} for m, p in MODULES.items()}


def layer(module: str) -> str:
    if module in FACADES:
        return "facade"
    parts = module.split(".")
    if len(parts) == 2 and parts[1] in CORE:
        return "core"
    if parts[1] == "cli":
        return "cli"
    return parts[1]  # agents, control, model_based, host


ALLOWED = {
    "core": {"core"},
    "agents": {"core", "agents"},
    "control": {"core", "control"},
    "model_based": {"core", "agents", "control", "model_based"},
    "host": {"core", "agents", "control", "model_based", "host"},
    "cli": {"core", "agents", "control", "model_based", "host", "cli"},
    "facade": {"core", "agents", "control", "model_based", "host", "facade"},
}


def test_every_module_is_in_a_layer():
    assert {layer(m) for m in MODULES} <= set(ALLOWED)
    assert {m for m in MODULES if layer(m) == "core"} == {f"ddpg_jax.{c}" for c in CORE}


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_respect_the_layers(module):
    bad = []
    for dep in GRAPH[module]:
        if dep == "ddpg_jax":
            bad.append(dep)  # the facade: nothing inside the package goes through it
            continue
        ok = layer(dep) in ALLOWED[layer(module)]
        if layer(module) == "core" and layer(dep) == "agents":
            ok = module == "ddpg_jax.train" and dep == "ddpg_jax.agents"  # the loop's default agent
        if layer(module) == "core" and module != "ddpg_jax.train" and dep == "ddpg_jax.train":
            ok = False  # the loop is the top of the core
        if layer(module) == "agents" and dep == "ddpg_jax.train":
            ok = False  # agents know nothing of the loop
        if not ok:
            bad.append(dep)
    assert not bad, f"{module} ({layer(module)}) imports {sorted(bad)}"


def test_only_the_host_the_cli_and_the_facade_import_the_host():
    importers = {m for m, deps in GRAPH.items() if any(layer(d) == "host" for d in deps)}
    assert {layer(m) for m in importers} <= {"host", "cli", "facade"}, sorted(importers)


def test_no_function_local_imports_of_the_package():
    local = {m: [d for d, inside in imports(p) if inside] for m, p in MODULES.items()}
    assert not {m: d for m, d in local.items() if d}


def test_no_import_cycles():
    # Depth-first search for a back edge; the facades sit on top and are left out of the graph
    # (every module implicitly runs the package's __init__ first, by Python's import system).
    graph = {m: {d for d in deps if d not in FACADES} for m, deps in GRAPH.items() if m not in FACADES}
    state: dict[str, int] = {}
    path: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        path.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                return path[path.index(d) :] + [d]
            if d not in state and (cycle := visit(d)):
                return cycle
        state[m] = 2
        path.pop()
        return None

    for m in sorted(graph):
        if m not in state:
            cycle = visit(m)
            assert cycle is None, " -> ".join(cycle)


def test_envs_know_nothing_of_the_trainer():
    for path in (ROOT / "envs").rglob("*.py"):
        assert not imports(path), path


def test_no_file_over_the_size_budget():
    # One concept a file: none over ~400 lines (the CLI is split by kind of command).
    sizes = {m: len(p.read_text().splitlines()) for m, p in MODULES.items()}
    assert {m: n for m, n in sizes.items() if n > 420} == {}
