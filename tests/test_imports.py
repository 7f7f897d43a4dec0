"""The design's table of what each package may import, checked on the module-level imports of
every source file (imports inside functions are the sanctioned lazy ones, e.g. `pbrl train`)."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {
    "envs": {"torch", "zmq", "sqlalchemy", "msgpack", "policies", "worker", "coordinator"},
    "policies": {"zmq", "sqlalchemy", "msgpack", "worker", "coordinator"},
    "worker": {"sqlalchemy"},
    "coordinator": {"torch", "envs", "policies", "worker"},
}
# The only coordinator modules a worker may use: the wire (protocol: messages; transport: the
# client socket) and the blob store.
WORKER_MAY_USE = {"coordinator.protocol", "coordinator.transport", "coordinator.store"}


def module_level_imports(path: Path) -> set[str]:
    names = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            # `from coordinator import protocol` imports the module coordinator.protocol
            if "." not in node.module:
                names.update(f"{node.module}.{alias.name}" for alias in node.names)
            else:
                names.add(node.module)
    return names


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_packages_import_only_what_the_design_allows(package):
    violations = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for name in module_level_imports(path):
            top = name.split(".")[0]
            if top in FORBIDDEN[package]:
                violations.append(f"{path.relative_to(ROOT)} imports {name}")
            if package == "worker" and top == "coordinator" and ".".join(name.split(".")[:2]) not in WORKER_MAY_USE:
                violations.append(f"{path.relative_to(ROOT)} imports {name} (only {sorted(WORKER_MAY_USE)})")
    assert not violations, "\n".join(violations)
