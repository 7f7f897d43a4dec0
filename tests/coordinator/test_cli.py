"""`coordinator serve` and the `pbrl` client commands as real processes on a loopback port.

No worker runs here: submitted tasks stay queued (the end-to-end tests run workers).
"""

import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest


BIN = Path(sys.executable).parent
EXPERIMENTS = Path(__file__).resolve().parents[2] / "experiments"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server(served):
    return served.address


def pbrl(*args, address=None):
    command = [BIN / "pbrl", *args, "--insecure"] + (["--host", address] if address else [])
    return subprocess.run(command, capture_output=True, text=True, timeout=120)


def query_json(address, sql):
    result = pbrl("query", sql, "--format", "json", address=address)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


def test_submit_prints_the_job_id_and_jobs_lists_it(server):
    result = pbrl("submit", "pbrl", "--env", "simple_push", "--timesteps", "10000", "--opponents", "2",
                  "--side", "defender", "--name", "tiny", address=server)
    assert result.returncode == 0, result.stderr
    job_id = int(result.stdout.strip().splitlines()[-1])
    listed = pbrl("jobs", "--format", "json", address=server)
    assert listed.returncode == 0, listed.stderr
    (row,) = [r for r in json.loads(listed.stdout) if r["job_id"] == job_id]
    assert row["kind"] == "pbrl" and row["name"] == "tiny" and row["state"] == "queued"
    assert row["timesteps_done"] == 0 and row["timesteps_total"] == 10000
    # the side alias was resolved by the CLI before the coordinator stored the policies
    sides = query_json(server, f"SELECT role, side FROM policies WHERE job_id = {job_id} ORDER BY role")
    assert sides == [{"role": "opponent_0", "side": "adversary_0"}, {"role": "opponent_1", "side": "adversary_0"},
                     {"role": "protagonist", "side": "agent_0"}]
    table = pbrl("jobs", address=server)
    assert table.returncode == 0 and "tiny" in table.stdout and "0/10,000" in table.stdout
    shown = pbrl("show", str(job_id), address=server)
    assert shown.returncode == 0 and f"policy {job_id}:protagonist" in shown.stdout


def test_experiment_file_cancel_and_wait(server):
    result = pbrl("submit", "experiment", "--file", str(EXPERIMENTS / "experiment.toml"), address=server)
    assert result.returncode == 0, result.stderr
    job_id = int(result.stdout.strip().splitlines()[-1])
    children = query_json(server, f"SELECT kind, COUNT(*) AS n FROM jobs WHERE parent_id = {job_id} "
                                  "GROUP BY kind ORDER BY kind")
    assert children == [{"kind": "attack", "n": 16}, {"kind": "pbrl", "n": 6}, {"kind": "selfplay", "n": 2}]
    assert pbrl("cancel", str(job_id), address=server).returncode == 0
    waited = pbrl("wait", str(job_id), "--timeout", "10", address=server)
    assert waited.returncode == 1 and "cancelled" in waited.stdout
    assert pbrl("cancel", "99999", address=server).returncode == 2


def test_query_formats_and_read_only(server):
    csv_out = pbrl("query", "SELECT 1 AS one, 'a' AS two", "--format", "csv", address=server)
    assert csv_out.returncode == 0 and csv_out.stdout.splitlines() == ["one,two", "1,a"]
    before = query_json(server, "SELECT COUNT(*) AS n FROM jobs")
    refused = pbrl("query", "DELETE FROM jobs", address=server)
    assert refused.returncode == 2 and "bad_query" in refused.stderr
    assert query_json(server, "SELECT COUNT(*) AS n FROM jobs") == before


@pytest.mark.parametrize("args, field", [
    (["selfplay", "--env", "simple_push", "--timesteps", "0"], "timesteps"),
    (["selfplay", "--env", "simple_push", "--timesteps", "-5000"], "timesteps"),
    (["selfplay", "--env", "simple_push", "--timesteps", "1234"], "timesteps"),  # not a batch multiple
    (["selfplay", "--env", "no_such_env", "--timesteps", "5000"], "env"),
    (["pbrl", "--env", "simple_push", "--timesteps", "5000", "--opponents", "0", "--side", "defender"], "opponents"),
    (["attack", "--env", "simple_push", "--timesteps", "5000", "--side", "goalkeeper", "--victim", "1:protagonist"],
     "side"),
    (["attack", "--env", "simple_push", "--timesteps", "5000", "--side", "aggressor", "--victim", "4242:protagonist"],
     "victim"),
])
def test_bad_specs_exit_2_naming_the_field_and_write_nothing(server, args, field):
    before = query_json(server, "SELECT COUNT(*) AS n FROM jobs")
    result = pbrl("submit", *args, address=server)
    assert result.returncode == 2, result
    assert f"{field}:" in result.stderr
    assert query_json(server, "SELECT COUNT(*) AS n FROM jobs") == before


def test_an_unknown_kind_is_refused_by_name(server):
    result = pbrl("submit", "tournament", "--env", "simple_push", address=server)
    assert result.returncode == 2 and "invalid choice: 'tournament'" in result.stderr


def test_a_victim_that_will_never_finish_is_refused(server):
    submitted = pbrl("submit", "selfplay", "--env", "simple_push", "--timesteps", "5000", address=server)
    victim = int(submitted.stdout.strip().splitlines()[-1])
    assert pbrl("cancel", str(victim), address=server).returncode == 0
    before = query_json(server, "SELECT COUNT(*) AS n FROM jobs")
    result = pbrl("submit", "attack", "--env", "simple_push", "--timesteps", "5000", "--side", "defender",
                  "--victim", f"{victim}:adversary_0", address=server)
    assert result.returncode == 2 and "victim:" in result.stderr and "cancelled" in result.stderr
    assert query_json(server, "SELECT COUNT(*) AS n FROM jobs") == before


def test_malformed_toml_exits_2(server, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("kind = 'selfplay'\ntimesteps = = 5\n")
    result = pbrl("submit", "selfplay", "--file", str(bad), address=server)
    assert result.returncode == 2 and "not valid TOML" in result.stderr


def test_no_coordinator_is_a_clear_error():
    result = pbrl("jobs", "--timeout-request", "0.5", address=f"127.0.0.1:{free_port()}")
    assert result.returncode == 1 and "no coordinator answered at tcp://127.0.0.1:" in result.stderr
