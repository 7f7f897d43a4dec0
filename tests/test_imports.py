"""The design's table of what each package may import, checked on the module-level imports of
every source file (imports inside functions are the sanctioned lazy ones, e.g. `pbrl train`)."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {
    "envs": {"torch", "zmq", "sqlalchemy", "msgpack", "policies", "worker", "coordinator"},
    "policies": {"zmq", "sqlalchemy", "msgpack", "worker", "coordinator"},
    "worker": {"sqlalchemy"},
    "coordinator": {"torch", "worker"},
}
# The coordinator validates specs against the env registry (`envs`, numpy only) and the PPO
# settings; of `policies` it may use only the torch-free settings module.
COORDINATOR_MAY_USE = {"policies": {"policies.settings"}}
# The only coordinator modules a worker may use: the wire (protocol: messages; transport: the
# socket; client: the request/reply client), the blob store, and the pure job-spec and
# exploitability definitions.
WORKER_MAY_USE = {"coordinator.protocol", "coordinator.transport", "coordinator.store", "coordinator.client",
                  "coordinator.jobs", "coordinator.exploitability"}
# What must import without torch: the settings, and every coordinator module (`coordinator serve`
# and the `pbrl` client commands run where torch is not installed; tests/coordinator/test_no_torch.py
# runs them so).
TORCH_FREE = ["policies.settings", "coordinator.jobs", "coordinator.cli", "coordinator.server",
              "coordinator.quickstart", "coordinator.report", "coordinator.dashboard"]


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
            allowed = COORDINATOR_MAY_USE.get(top) if package == "coordinator" else None
            if allowed is not None and ".".join(name.split(".")[:2]) not in allowed:
                violations.append(f"{path.relative_to(ROOT)} imports {name} (of {top}, only {sorted(allowed)})")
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
