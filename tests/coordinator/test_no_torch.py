"""`coordinator serve` and the `pbrl` client commands run where torch is not installed.

Every process here has a `torch` package first on its PYTHONPATH whose import raises ImportError,
as on a machine without torch: the coordinator serves, validates a spec by itself (env registry
and PPO settings, no torch), and `pbrl submit`, `jobs`, `query` and `report` work.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from helpers import free_address

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[2]
NO_TORCH = 'raise ImportError("No module named \'torch\' (tests/coordinator/test_no_torch.py hides it)")\n'


@pytest.fixture(scope="module")
def torchless_env(tmp_path_factory):
    blocker = tmp_path_factory.mktemp("no_torch")
    (blocker / "torch").mkdir()
    (blocker / "torch" / "__init__.py").write_text(NO_TORCH)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(blocker), str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    env.pop("PBRL_HOST", None)
    return env


def run(env, program, *args, timeout=120):
    result = subprocess.run([BIN / program, *args], capture_output=True, text=True, timeout=timeout, env=env,
                            cwd=ROOT)
    assert "Traceback" not in result.stderr, result.stderr
    return result


def test_torch_is_hidden(torchless_env):
    result = subprocess.run([sys.executable, "-c", "import torch"], capture_output=True, text=True,
                            env=torchless_env, cwd=ROOT, timeout=60)
    assert result.returncode == 1 and "hides it" in result.stderr


def test_serve_submit_jobs_query_and_report_without_torch(torchless_env, tmp_path, answering):
    address = free_address()
    log = tmp_path / "coordinator.log"
    with open(log, "w") as out:
        coordinator = subprocess.Popen([BIN / "coordinator", "serve", "--insecure", "--bind", address, "--db",
                                        str(tmp_path / "pbrl.db"), "--store", str(tmp_path / "store")],
                                       stdout=out, stderr=subprocess.STDOUT, env=torchless_env, cwd=ROOT)
    try:
        answering(address, coordinator, log)
        client = ["--insecure", "--host", address]

        submitted = run(torchless_env, "pbrl", "submit", "pbrl", "--env", "simple_push", "--timesteps", "10000",
                        "--opponents", "2", "--side", "defender", "--name", "no-torch", *client)
        assert submitted.returncode == 0, submitted.stderr
        job_id = int(submitted.stdout.strip().splitlines()[-1])

        # The coordinator checks the PPO settings and the env itself, with no torch.
        refused = run(torchless_env, "pbrl", "submit", "selfplay", "--env", "simple_push", "--timesteps", "5000",
                      "--set", "learning_rate=banana", "--env-option", "zero_sum=3", *client)
        assert refused.returncode == 2, refused
        assert "overrides: learning_rate must be a finite number, got 'banana'" in refused.stderr
        assert "env_options: zero_sum must be True or False, got 3" in refused.stderr

        listed = run(torchless_env, "pbrl", "jobs", "--format", "json", *client)
        assert listed.returncode == 0, listed.stderr
        assert [(row["job_id"], row["name"], row["state"]) for row in json.loads(listed.stdout)] == [
            (job_id, "no-torch", "queued")]

        queried = run(torchless_env, "pbrl", "query", "SELECT 1 AS one", "--format", "csv", *client)
        assert queried.returncode == 0 and queried.stdout.splitlines() == ["one", "1"], queried.stderr

        # No attack has run: nothing to report (exit 1), and no ImportError on the way there.
        report = run(torchless_env, "pbrl", "report", "--db", str(tmp_path / "pbrl.db"), "--out",
                     str(tmp_path / "report"))
        assert report.returncode == 1 and "nothing to report" in report.stderr, report
        assert "ImportError" not in report.stderr and "torch" not in report.stderr
    finally:
        coordinator.terminate()
        coordinator.wait(timeout=10)
    assert coordinator.returncode == 0, log.read_text()[-3000:]
    assert "torch" not in log.read_text()
