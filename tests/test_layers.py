"""The layers of pbrl, bottom to top, and what each package may import.

    envs/          the games
    policies/      the learning code: networks, PPO, checkpoints
    contract/      what the coordinator and the worker both speak: the wire protocol, the job
                   specs and their validation, policy references, crossings, the blob store
    coordinator/   the server (`coordinator serve`)     worker/   the worker (`worker join`)
    pbrl/          the user's tools: the `pbrl` command, report, dashboard, quickstart

A module may import its own package and the packages of lower layers, never a package of its own
layer or above. Every import counts: module level, inside functions (the lazy ones) and under
TYPE_CHECKING, since a lazy import is still a dependency. Nor may there be any import cycle,
among modules or among packages.

The graph is built from every import of every source file: module level and inside functions (a
lazy import is still a dependency, and a cycle through one is a design knot that only the order of
calls keeps from failing). Importing `a.b.c` also runs `a/__init__.py` and `a/b/__init__.py`, so
the graph has an edge to each package above the imported module, except the importer's own
ancestors (they are already running when it is imported).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("envs", "policies", "contract", "coordinator", "worker", "pbrl")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_names(path: Path, module: str | None = None) -> set[str]:
    """Every dotted name that `path` (module `module`) imports, anywhere in it; `from p import n`
    gives both p and p.n, since n may be a module."""
    module = module or module_name(path)
    is_package = path.name == "__init__.py"
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from the package of this module
                package = module.split(".") if is_package else module.split(".")[:-1]
                base = package[:len(package) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module
            found.add(name)
            found.update(f"{name}.{alias.name}" for alias in node.names)
    return found


def imported_modules(path: Path, module: str, modules: set[str]) -> set[str]:
    """The project modules that `path` (module `module`) makes Python run when it imports."""
    ancestors = {".".join(module.split(".")[:end]) for end in range(1, module.count(".") + 1)}
    edges = set()
    for name in imported_names(path, module):
        parts = name.split(".")
        # the longest project module the name starts with, and the packages above it
        for end in range(len(parts), 0, -1):
            if ".".join(parts[:end]) in modules:
                edges.update(".".join(parts[:stop]) for stop in range(1, end + 1))
                break
    return {edge for edge in edges if edge in modules and edge != module and edge not in ancestors}


def import_graph() -> dict[str, set[str]]:
    paths = {module_name(path): path for package in PACKAGES for path in sorted((ROOT / package).rglob("*.py"))}
    modules = set(paths)
    return {module: imported_modules(path, module, modules) for module, path in paths.items()}


def package_graph(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """The graph between top-level packages: an edge where any module of one imports any of another."""
    packages: dict[str, set[str]] = {}
    for module, imported in graph.items():
        package = module.split(".")[0]
        packages.setdefault(package, set()).update(other.split(".")[0] for other in imported)
        packages[package].discard(package)
    return packages


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of `graph` as [a, b, ..., a], or None."""
    done, on_path, path = set(), set(), []

    def visit(node: str) -> list[str] | None:
        on_path.add(node)
        path.append(node)
        for other in sorted(graph.get(node, ())):
            if other in on_path:
                return path[path.index(other):] + [other]
            if other not in done:
                cycle = visit(other)
                if cycle:
                    return cycle
        on_path.discard(node)
        path.pop()
        done.add(node)
        return None

    for node in sorted(graph):
        if node not in done:
            cycle = visit(node)
            if cycle:
                return cycle
    return None


def test_the_graph_sees_lazy_relative_and_parent_imports():
    graph = import_graph()
    assert "worker.training" in graph["worker.task"]  # imported inside run_train_task
    assert "contract.protocol" in graph["coordinator.server"]
    assert "envs.laser_tag" in graph["envs"]  # `import envs.laser_tag` registers the game
    assert "envs" not in graph["envs.registry"]  # its own ancestor: already running


def test_a_parent_package_counts(tmp_path):
    (tmp_path / "game").mkdir()
    (tmp_path / "game" / "__init__.py").write_text("from game import registry\n")
    (tmp_path / "game" / "registry.py").write_text("def lookup():\n    from game.board import core\n")
    (tmp_path / "game" / "board").mkdir()
    (tmp_path / "game" / "board" / "__init__.py").write_text("from game import registry\n")
    (tmp_path / "game" / "board" / "core.py").write_text("")
    modules = {"game", "game.registry", "game.board", "game.board.core"}
    registry = tmp_path / "game" / "registry.py"
    assert imported_modules(registry, "game.registry", modules) == {"game.board", "game.board.core"}
    board = tmp_path / "game" / "board" / "__init__.py"
    graph = {"game.registry": imported_modules(registry, "game.registry", modules),
             "game.board": imported_modules(board, "game.board", modules)}
    assert find_cycle(graph) == ["game.board", "game.registry", "game.board"]


def test_find_cycle_names_the_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycles_among_modules():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_no_import_cycles_among_packages():
    cycle = find_cycle(package_graph(import_graph()))
    assert cycle is None, "import cycle between packages: " + " -> ".join(cycle)

LAYERS = (("envs",), ("policies",), ("contract",), ("coordinator", "worker"), ("pbrl",))
LAYER = {package: level for level, packages in enumerate(LAYERS) for package in packages}
# Third-party packages a layer must not import (anywhere): the games and the contract never
# need torch's weight, the learning code never talks to sockets or databases.
FORBIDDEN = {
    "envs": {"torch", "zmq", "sqlalchemy", "msgpack"},
    "policies": {"zmq", "sqlalchemy", "msgpack"},
    "contract": {"torch", "sqlalchemy", "safetensors"},
    "coordinator": {"torch", "safetensors"},
    "worker": {"sqlalchemy"},
}
# The contract validates specs against the PPO settings: of `policies`, only the torch-free module.
CONTRACT_MAY_USE = {"policies", "policies.settings"}
# What must import without torch: the settings, the contract, the server and the user's commands
# (`coordinator serve` and the `pbrl` client commands run where torch is not installed;
# tests/coordinator/test_no_torch.py runs them so).
TORCH_FREE = ["policies.settings", "contract.jobs", "contract.client", "coordinator.cli", "coordinator.server",
              "pbrl.cli", "pbrl.quickstart", "pbrl.report", "pbrl.dashboard"]


def test_every_package_has_a_layer():
    assert set(PACKAGES) == set(LAYER)
    assert sorted(path.name for path in ROOT.iterdir() if (path / "__init__.py").is_file()) == sorted(PACKAGES)


def test_imports_point_down_the_layers():
    violations = []
    for module, imported in sorted(import_graph().items()):
        package = module.split(".")[0]
        for other in sorted(imported):
            target = other.split(".")[0]
            if target != package and LAYER[target] >= LAYER[package]:
                violations.append(f"{module} imports {other}: {target} is not below {package}")
            if package == "contract" and target == "policies" and other not in CONTRACT_MAY_USE:
                violations.append(f"{module} imports {other} (of policies, only {sorted(CONTRACT_MAY_USE)})")
    assert not violations, "\n".join(violations)


def test_the_layer_check_counts_lazy_imports_and_parent_packages():
    graph = import_graph()
    assert "worker.training" in graph["pbrl.cli"]  # inside `pbrl train`'s function
    assert "envs" in graph["worker.render"]  # `envs.spec(...)`: the package's __init__


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_packages_import_no_forbidden_third_party(package):
    violations = [f"{path.relative_to(ROOT)} imports {name}"
                  for path in sorted((ROOT / package).rglob("*.py"))
                  for name in imported_names(path) if name.split(".")[0] in FORBIDDEN[package]]
    assert not violations, "\n".join(violations)


def test_the_torch_free_modules_import_without_torch():
    """Module-level imports are not all: `policies` itself must import its torch-based names lazily."""
    code = ("import importlib, sys\n"
            f"for name in {TORCH_FREE!r}:\n"
            "    importlib.import_module(name)\n"
            "    heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'worker', 'safetensors'))\n"
            "    assert not heavy, f'importing {name} imported {heavy[:5]}'\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert result.returncode == 0, result.stderr


def test_policies_still_exports_its_torch_based_names():
    code = ("import policies, policies.settings\n"
            "from policies import ActorCritic, PPOConfig, PPOLearner, compute_gae, save_checkpoint\n"
            "assert PPOConfig is policies.settings.PPOConfig\n"
            "import policies.ppo\n"
            "assert policies.ppo.PPOConfig is PPOConfig\n"
            "assert all(hasattr(policies, name) for name in policies.__all__)\n"
            "assert set(policies.__all__) <= set(dir(policies))\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert result.returncode == 0, result.stderr
