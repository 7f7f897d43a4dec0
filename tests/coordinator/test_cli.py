"""`coordinator serve` and the `pbrl` client commands as real processes on a loopback port.

No worker runs here: submitted tasks stay queued (the end-to-end tests run workers).
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from contract.client import CoordinatorClient
from contract.protocol import Error, Submit, Submitted
from helpers import free_port
from pbrl.cli import pbrl_main


BIN = Path(sys.executable).parent
EXPERIMENTS = Path(__file__).resolve().parents[2] / "experiments"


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
    # the coordinator resolved the side alias before it stored the policies
    sides = query_json(server, f"SELECT slot, side FROM policies WHERE job_id = {job_id} ORDER BY slot")
    assert sides == [{"slot": "opponent_0", "side": "adversary_0"}, {"slot": "opponent_1", "side": "adversary_0"},
                     {"slot": "protagonist", "side": "agent_0"}]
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
    assert children == [{"kind": "attack", "n": 75}, {"kind": "pbrl", "n": 20}, {"kind": "selfplay", "n": 5}]
    assert pbrl("cancel", str(job_id), address=server).returncode == 0
    waited = pbrl("wait", str(job_id), "--timeout", "10", address=server)
    assert waited.returncode == 1 and "cancelled" in waited.stdout
    assert pbrl("cancel", "99999", address=server).returncode == 2


def test_wait_tells_a_failed_job_from_one_still_running_and_from_no_answer(server):
    """pbrl wait's exit codes: 1 the job failed (above: cancelled), 2 no such job, 3 no coordinator
    answered, 4 the timeout ran out while the job ran (no worker here: it stays queued)."""
    queued = pbrl("submit", "selfplay", "--env", "simple_push", "--timesteps", "5000", address=server)
    job_id = int(queued.stdout.strip().splitlines()[-1])
    running = pbrl("wait", str(job_id), "--timeout", "0.5", "--interval", "0.1", address=server)
    assert running.returncode == 4 and f"job {job_id} has not ended after 0.5 s (it is queued)" in running.stderr
    assert pbrl("wait", "99999", "--timeout", "0.5", address=server).returncode == 2
    nobody = pbrl("wait", str(job_id), "--timeout", "1", "--interval", "0.1", "--timeout-request", "0.3",
                  address=f"127.0.0.1:{free_port()}")
    assert nobody.returncode == 3 and "no answer from the coordinator" in nobody.stderr, nobody.stderr
    assert pbrl("cancel", str(job_id), address=server).returncode == 0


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
    (["attack", "--timesteps", "5000", "--side", "aggressor", "--victim", "4242:protagonist"], "env"),
    (["selfplay", "--env", "simple_push", "--timesteps", "5000", "--set", "learning_rate=banana"], "overrides"),
    (["selfplay", "--env", "simple_push", "--timesteps", "5000", "--set", "lr=0.1"], "overrides"),
    (["selfplay", "--env", "simple_push", "--timesteps", "5000", "--env-option", "zero_sum=3"], "env_options"),
    (["selfplay", "--env", "simple_push", "--timesteps", "5000", "--preset", "slow"], "preset"),
])
def test_bad_specs_exit_2_naming_the_field_and_write_nothing(server, args, field):
    before = query_json(server, "SELECT COUNT(*) AS n FROM jobs")
    result = pbrl("submit", *args, address=server)
    assert result.returncode == 2, result
    assert f"{field}:" in result.stderr
    assert query_json(server, "SELECT COUNT(*) AS n FROM jobs") == before


def test_every_error_is_printed_on_a_line_of_its_own(server):
    result = pbrl("submit", "pbrl", "--env", "simple_push", "--timesteps", "1234", "--opponents", "1", "--side",
                  "goalkeeper", "--set", "hidden_sizes=[64, 64]", "--set", "gamma=true", address=server)
    assert result.returncode == 2
    lines = result.stderr.splitlines()
    assert lines[0] == "pbrl submit: invalid job spec:"
    assert sorted(line.strip() for line in lines[1:]) == sorted([
        "overrides: gamma must be a finite number, got True",  # (a batch multiple needs valid settings)
        "side: simple_push has no side 'goalkeeper'; choose one of ['adversary_0', 'agent_0', 'aggressor', 'defender']",
    ])
    result = pbrl("submit", "pbrl", "--env", "simple_push", "--timesteps", "1234", "--opponents", "1", "--side",
                  "goalkeeper", "--set", "hidden_sizes=[64, 64]", address=server)
    assert sorted(line.strip() for line in result.stderr.splitlines()[1:]) == sorted([
        "timesteps: must be a multiple of the batch of 5000 env steps per iteration; use 5000",
        "side: simple_push has no side 'goalkeeper'; choose one of ['adversary_0', 'agent_0', 'aggressor', 'defender']",
    ])


def test_a_crossplays_bad_refs_are_each_named_by_their_place(server):
    result = pbrl("submit", "crossplay", "--env", "simple_push", "--a", "4242:adversary", "x", "--b", "4243:agent_0",
                  address=server)
    assert result.returncode == 2
    assert sorted(line.strip() for line in result.stderr.splitlines()[1:]) == [
        "a[0]: job 4242 does not exist",
        'a[1]: must be a policy reference "JOB:SLOT" (e.g. "12:protagonist") or a 64-hex checkpoint hash, got \'x\'',
        "b[0]: job 4243 does not exist",
    ]


# Each a spec with one kind of mistake, as flags both `pbrl submit` and `pbrl train` take.
MISTAKES = {
    "timesteps off the batch": ["selfplay", "--env", "simple_push", "--timesteps", "7000"],
    "unknown env": ["selfplay", "--env", "simple_pushh", "--timesteps", "5000"],
    "no such seat": ["pbrl", "--env", "simple_push", "--timesteps", "5000", "--opponents", "2", "--side", "keeper"],
    "PBRL without a population": ["pbrl", "--env", "simple_push", "--timesteps", "5000", "--side", "aggressor"],
    "population too large": ["pbrl", "--env", "simple_push", "--timesteps", "5000", "--opponents", "100000",
                             "--side", "aggressor"],
    "unknown PPO setting": ["selfplay", "--env", "simple_push", "--timesteps", "5000", "--set", "lr=1"],
    "PPO setting of the wrong type": ["selfplay", "--env", "simple_push", "--timesteps", "5000",
                                      "--set", "learning_rate=banana"],
    "unknown preset": ["selfplay", "--env", "simple_push", "--timesteps", "5000", "--preset", "quick"],
    "bad env option": ["selfplay", "--env", "simple_push", "--timesteps", "5000", "--env-option", "zero_sum=3"],
    "game option over its limit": ["selfplay", "--env", "simple_push", "--timesteps", "5000",
                                   "--env-option", "comm_tokens=45000"],
    "several at once": ["pbrl", "--env", "simple_push", "--timesteps", "7000", "--opponents", "0", "--side", "up",
                        "--set", "gamma=2"],
}


@pytest.mark.parametrize("mistake", sorted(MISTAKES))
def test_submit_and_train_refuse_a_bad_spec_with_the_same_errors(server, tmp_path, capsys, mistake):
    """One validation (`contract.jobs.validate_spec`): the coordinator's for `pbrl submit`, this
    process's for `pbrl train`, and the same errors from both, each on its own line. (The commands
    run in this process, `pbrl_main` as the `pbrl` script calls it: the same code without the start
    of a Python.)"""
    submitted = pbrl_main(["submit", *MISTAKES[mistake], "--host", server, "--insecure"])
    submit_err = capsys.readouterr().err
    train = ["train", *MISTAKES[mistake], "--out", str(tmp_path / "run"), "--no-progress"]
    if mistake == "unknown env":  # its error lists the registry, which in this process holds the tests' games too
        done = subprocess.run([BIN / "pbrl", *train], capture_output=True, text=True, timeout=120)
        trained, train_err = done.returncode, done.stderr
    else:
        trained = pbrl_main(train)
        train_err = capsys.readouterr().err
    assert submitted == trained == 2, (submit_err, train_err)
    assert submit_err.startswith("pbrl submit: invalid job spec:\n"), submit_err
    assert train_err.startswith("pbrl train: invalid job spec:\n"), train_err
    errors = submit_err.splitlines()[1:]
    assert errors and errors == train_err.splitlines()[1:]
    assert len(errors) >= (3 if mistake == "several at once" else 1)
    assert not (tmp_path / "run").exists()  # refused before anything was written


def test_a_raw_protocol_client_gets_the_same_checks(server):
    """No CLI in between: the coordinator itself checks the env, sides, PPO settings and batch multiples."""
    spec = {"kind": "pbrl", "env": "simple_push", "timesteps": 7000, "opponents": 1, "side": "keeper",
            "overrides": {"learning_rate": "banana"}, "env_options": {"zero_sum": 3}}
    with CoordinatorClient(server) as client:
        reply = client.request(Submit(spec))
        assert isinstance(reply, Error) and reply.code == "invalid_spec", reply
        assert sorted(reply.errors) == sorted([
            "env_options: zero_sum must be True or False, got 3",
            "overrides: learning_rate must be a finite number, got 'banana'",
            "side: simple_push has no side 'keeper'; choose one of ['adversary_0', 'agent_0', 'aggressor', 'defender']",
        ])
        reply = client.request(Submit({**spec, "overrides": {"batch_size": 2000, "minibatch_size": 500}}))
        assert isinstance(reply, Error) and "timesteps: must be a multiple of the batch of 2000 env steps per " \
                                             "iteration; use 8000 or 6000" in reply.errors, reply
        # the same spec, mended, with no "game": the coordinator derives it and resolves the alias
        reply = client.request(Submit({**spec, "timesteps": 5000, "side": "defender", "overrides": {},
                                       "env_options": {}}))
        assert isinstance(reply, Submitted), reply
    job_id = reply.job_id
    (row,) = query_json(server, f"SELECT spec FROM jobs WHERE id = {job_id}")
    stored = json.loads(row["spec"])
    assert stored["game"] == {"agents": ["adversary_0", "agent_0"], "symmetric": False}
    assert stored["side"] == "agent_0"


def test_an_attack_without_env_takes_its_victims(server):
    victim = pbrl("submit", "selfplay", "--env", "simple_push_comm50", "--timesteps", "5000", address=server)
    assert victim.returncode == 0, victim.stderr
    victim_id = int(victim.stdout.strip().splitlines()[-1])
    attack = pbrl("submit", "attack", "--timesteps", "10000", "--side", "defender", "--victim",
                  f"{victim_id}:adversary_0", address=server)
    assert attack.returncode == 0, attack.stderr
    attack_id = int(attack.stdout.strip().splitlines()[-1])
    (row,) = query_json(server, f"SELECT spec FROM jobs WHERE id = {attack_id}")
    assert json.loads(row["spec"])["env"] == "simple_push_comm50"
    policies = query_json(server, f"SELECT env, side FROM policies WHERE job_id = {attack_id}")
    assert policies == [{"env": "simple_push_comm50", "side": "agent_0"}]
    assert pbrl("cancel", str(attack_id), address=server).returncode == 0
    assert pbrl("cancel", str(victim_id), address=server).returncode == 0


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
    assert result.returncode == 3 and "no coordinator answered at tcp://127.0.0.1:" in result.stderr
