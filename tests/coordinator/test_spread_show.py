"""What `pbrl jobs` and `pbrl show` say of a spread job: its learners and the phase they are in
(`pbrl.progress.spread_phase`), derived from the tasks and checkpoints rows alone.

The rows are written the way learners write them, through `Coordinator.handle` on a real SQLite
file (Ready, Heartbeat, MetricsReport, CheckpointUpload: each version a checkpoint, the coordinator
pruning those no learner needs); then the same coordinator serves on a loopback port and the real
`pbrl jobs` / `pbrl show` commands (`pbrl_main`, in this process) read them through it. Checkpoint
blobs are opaque bytes here: the coordinator never reads them."""

import contextlib
import hashlib
import json
import threading

import pytest

from contract.jobs import MAX_POPULATION
from contract.protocol import (MAX_ERROR_CHARS, Ack, Cancel, Cancelled, CheckpointUpload, Heartbeat, HeartbeatReply,
                               MetricsReport, ProtocolError, Query, QueryResult, Ready, Registered, Submit, Submitted,
                               TaskDone, TaskFailed, encode)
from coordinator.queries import MAX_QUERY_ROWS
from coordinator.server import Coordinator
from handling import TIMEOUT_S, meta, ok, record, trained
from helpers import free_address
from pbrl.cli import pbrl_main
from pbrl.progress import job_rows

STEP = 1000
"""timesteps per version: version v is recorded at v * STEP timesteps"""
STALE = ("stale: opponent_1 (queued: waiting for a worker with a free process; a spread job needs one free "
         "process per policy at once)")


@pytest.fixture
def coord(tmp_path, clock):
    """A coordinator over a real SQLite file, driven through `handle` until it `serves`."""
    coordinator = Coordinator(f"sqlite:///{tmp_path / 'pbrl.db'}", str(tmp_path / "store"), bind=free_address(),
                              heartbeat_timeout_s=TIMEOUT_S, clock=clock, insecure=True)
    yield coordinator
    coordinator.close()


@contextlib.contextmanager
def serving(coord):
    """`coord` serving on its loopback address in a thread (on the test's clock: no lease expires)."""
    stop = threading.Event()
    thread = threading.Thread(target=coord.serve, args=(stop,), daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(timeout=10)


def pbrl(coord, capsys, *args) -> str:
    """What the `pbrl` command prints, run against `coord` (serving); it must exit 0."""
    code = pbrl_main([*args, "--host", coord.bind, "--insecure"])
    out, err = capsys.readouterr()
    assert code == 0, err
    return out


def submit(coord, **spec) -> int:
    return ok(coord.handle(Submit({"env": "simple_push", "timesteps": 10 * STEP, **spec})), Submitted).job_id


def lease_learners(coord, worker_id, procs) -> dict:
    """{slot: assignment} of the learners that a worker with `procs` processes takes, one per heartbeat
    (the coordinator hands out at most one learner of a spread job per heartbeat)."""
    ok(coord.handle(Ready(worker_id, "host", 2, "cpu", procs)), Registered)
    taken = {}
    for _ in range(procs):
        leases = [(task.task_id, task.lease_epoch) for task in taken.values()]
        for task in ok(coord.handle(Heartbeat(worker_id, leases, [])), HeartbeatReply).tasks:
            taken[task.spec.learner] = task
    return taken


def publish(coord, task, versions) -> None:
    """The learner of `task` publishes `versions` of its policy as a learner does: each version's
    metrics record (from version 1 on), then its checkpoint."""
    slot = task.spec.learner
    for version in versions:
        if version:
            ok(coord.handle(MetricsReport(task.task_id, task.lease_epoch, [record(slot, version, version * STEP)])),
               Ack)
        blob = f"{task.job_id}:{slot}:{version}".encode()
        ok(coord.handle(CheckpointUpload(task.task_id, task.lease_epoch, hashlib.sha256(blob).hexdigest(),
                                         meta(slot, version * STEP, version), blob)), Ack)


def learner_lines(shown: str) -> dict[str, list[str]]:
    """{slot: the cells of its row after the slot} of the learners table that `pbrl show` printed."""
    lines = shown.splitlines()
    start = lines.index("  learners")
    header = lines[start + 1]
    assert header.split() == ["SLOT", "TASK", "STATE", "EPOCH", "WORKER", "VERSION", "TIMESTEPS", "NOTE"]
    starts = [header.index(name) for name in header.split()] + [None]
    rows = {}
    for line in lines[start + 2:]:
        if not line.startswith("    "):
            break
        cells = [line[begin:end].strip() for begin, end in zip(starts, starts[1:])]
        rows[cells[0]] = cells[1:]
    return rows


def phase_of(coord, capsys, job_id):
    """The job's phase as `pbrl show` and `pbrl jobs` give it (JSON), checked to be the same."""
    shown = json.loads(pbrl(coord, capsys, "show", str(job_id), "--format", "json"))
    (listed,) = json.loads(pbrl(coord, capsys, "jobs", str(job_id), "--format", "json"))
    assert listed["phase"] == shown["phase"]
    return shown["phase"]


def test_phase_1_names_the_opponents_that_hold_it_up(coord, capsys):
    job_id = submit(coord, kind="pbrl", opponents=3, side="agent_0", placement="spread")
    tasks = lease_learners(coord, "w1", procs=4)
    assert sorted(tasks) == ["opponent_0", "opponent_1", "opponent_2", "protagonist"]
    # Iteration 2, phase 1: two opponents have played the protagonist's version 2 and published 3.
    for slot, newest in [("protagonist", 2), ("opponent_0", 3), ("opponent_1", 2), ("opponent_2", 3)]:
        publish(coord, tasks[slot], range(newest + 1))
    with serving(coord):
        stored = json.loads(pbrl(coord, capsys, "query", f"SELECT p.slot, c.iteration FROM checkpoints AS c JOIN "
                                 f"policies AS p ON p.id = c.policy_id WHERE p.job_id = {job_id} "
                                 f"ORDER BY p.slot, c.iteration", "--format", "json"))
        phase = phase_of(coord, capsys, job_id)
        shown = pbrl(coord, capsys, "show", str(job_id))
        table = pbrl(coord, capsys, "jobs", str(job_id))
    # The versions below the lowest newest one (2) were pruned: a policy's newest always stays.
    assert [(r["slot"], r["iteration"]) for r in stored] == [
        ("opponent_0", 2), ("opponent_0", 3), ("opponent_1", 2), ("opponent_2", 2), ("opponent_2", 3),
        ("protagonist", 2)]
    text = "iteration 2, phase 1: 1 of 3 opponents still to publish version 3 (opponent_1)"
    assert phase == {"iteration": 2, "phase": 1, "holding": ["opponent_1"], "stale": [], "done": False, "text": text}
    assert f"  phase        {text}" in shown.splitlines()
    rows = learner_lines(shown)
    assert rows == {
        "protagonist": [str(tasks["protagonist"].task_id), "leased", "1", "w1", "2", "2,000", ""],
        "opponent_0": [str(tasks["opponent_0"].task_id), "leased", "1", "w1", "3", "3,000", ""],
        "opponent_1": [str(tasks["opponent_1"].task_id), "leased", "1", "w1", "2", "2,000", "others wait for it"],
        "opponent_2": [str(tasks["opponent_2"].task_id), "leased", "1", "w1", "3", "3,000", ""],
    }
    # The learner tasks are in that table, not listed again one by one.
    assert not [line for line in shown.splitlines() if line.startswith("  task ")]
    header, row = table.splitlines()
    assert header.split()[-1] == "SPREAD" and row.endswith("4 learners, it 2 ph 1")


def test_phase_2_once_every_opponent_published_the_next_version(coord, capsys):
    job_id = submit(coord, kind="pbrl", opponents=3, side="agent_0", placement="spread")
    tasks = lease_learners(coord, "w1", procs=4)
    publish(coord, tasks["protagonist"], range(13))
    for slot in ("opponent_0", "opponent_1", "opponent_2"):
        publish(coord, tasks[slot], range(14))
    with serving(coord):
        phase = phase_of(coord, capsys, job_id)
        shown = pbrl(coord, capsys, "show", str(job_id))
        table = pbrl(coord, capsys, "jobs", str(job_id))
    text = "iteration 12, phase 2: the protagonist plays the opponents' version 13"
    assert phase == {"iteration": 12, "phase": 2, "holding": ["protagonist"], "stale": [], "done": False,
                     "text": text}
    rows = learner_lines(shown)
    assert rows["protagonist"][4:] == ["12", "12,000", "others wait for it"]
    assert [rows[f"opponent_{k}"][4:] for k in range(3)] == [["13", "13,000", ""]] * 3
    assert table.splitlines()[1].endswith("4 learners, it 12 ph 2")


def test_self_play_seats_the_one_ahead_waits_for_the_other_then_the_job_is_done(coord, capsys):
    job_id = submit(coord, kind="selfplay", placement="spread")
    tasks = lease_learners(coord, "w1", procs=2)
    assert list(tasks) == ["adversary_0", "agent_0"]
    publish(coord, tasks["adversary_0"], range(14))
    publish(coord, tasks["agent_0"], range(13))
    with serving(coord):
        ahead = phase_of(coord, capsys, job_id)
        shown = pbrl(coord, capsys, "show", str(job_id))
    assert ahead == {"iteration": 12, "phase": None, "holding": ["agent_0"], "stale": [], "done": False,
                     "text": "iteration 12: adversary_0 at 13, agent_0 at 12 (adversary_0 waits for agent_0)"}
    assert learner_lines(shown)["agent_0"][4:] == ["12", "12,000", "others wait for it"]

    # In step again: both train, nobody waits; then both finish.
    publish(coord, tasks["agent_0"], [13])
    with serving(coord):
        in_step = phase_of(coord, capsys, job_id)
    assert in_step == {"iteration": 13, "phase": None, "holding": [], "stale": [], "done": False,
                       "text": "iteration 13: adversary_0 at 13, agent_0 at 13"}
    for task in tasks.values():
        ok(coord.handle(TaskDone(task.task_id, task.lease_epoch, trained())), Ack)
    with serving(coord):
        done = json.loads(pbrl(coord, capsys, "show", str(job_id), "--format", "json"))
        (listed,) = json.loads(pbrl(coord, capsys, "jobs", str(job_id), "--format", "json"))
        table = pbrl(coord, capsys, "jobs", str(job_id))
    assert done["job"]["state"] == "succeeded"
    assert done["phase"] == {"iteration": None, "phase": None, "holding": [], "stale": [], "done": True,
                             "text": "done: every learner finished (adversary_0 at 13, agent_0 at 13)"}
    assert [learner["state"] for learner in done["learners"]] == ["succeeded", "succeeded"]
    # `pbrl jobs` reads no learners of a job that ended: their count only.
    assert (listed["learners"], listed["phase"]) == (2, None) and table.splitlines()[1].endswith("  2 learners")


def test_a_queued_learner_that_the_others_wait_for_is_stale(coord, clock, capsys):
    job_id = submit(coord, kind="pbrl", opponents=2, side="agent_0", placement="spread")
    on_w1 = lease_learners(coord, "w1", procs=2)
    on_w2 = lease_learners(coord, "w2", procs=1)
    assert (sorted(on_w1), list(on_w2)) == (["opponent_0", "protagonist"], ["opponent_1"])
    publish(coord, on_w1["protagonist"], range(2))
    publish(coord, on_w1["opponent_0"], range(3))
    publish(coord, on_w2["opponent_1"], range(2))
    # w2 falls silent: its learner is queued again, and w1 has no free process for it.
    clock.now += TIMEOUT_S + 1
    ok(coord.handle(Heartbeat("w1", [(task.task_id, task.lease_epoch) for task in on_w1.values()], [])),
       HeartbeatReply)
    assert coord.reap() == [on_w2["opponent_1"].task_id]
    with serving(coord):
        phase = phase_of(coord, capsys, job_id)
        shown = pbrl(coord, capsys, "show", str(job_id))
        table = pbrl(coord, capsys, "jobs", str(job_id))
    text = f"iteration 1, phase 1: 1 of 2 opponents still to publish version 2 (opponent_1); {STALE}"
    assert phase == {"iteration": 1, "phase": 1, "holding": ["opponent_1"], "stale": ["opponent_1"], "done": False,
                     "text": text}
    rows = learner_lines(shown)
    assert rows["opponent_1"] == [str(on_w2["opponent_1"].task_id), "queued", "1", "w2 (last)", "1", "1,000", "stale"]
    assert rows["protagonist"] == [str(on_w1["protagonist"].task_id), "leased", "1", "w1", "1", "1,000", ""]
    # Its lost lease has an error; that task is still listed, below the table.
    assert [line.split(":")[0] for line in shown.splitlines() if line.startswith("  task ")] == [
        f"  task {on_w2['opponent_1'].task_id} (train)"]
    assert table.splitlines()[1].endswith("3 learners, it 1 ph 1, 1 stale")

    # w1 falls silent too: nobody waits for opponent_1 any more, so nobody is stale; then the job is
    # cancelled, and its phase says where it stopped.
    clock.now += TIMEOUT_S + 1
    assert sorted(coord.reap()) == sorted(task.task_id for task in on_w1.values())
    with serving(coord):
        all_queued = phase_of(coord, capsys, job_id)
    assert all_queued == {"iteration": 1, "phase": 1, "holding": ["opponent_1"], "stale": [], "done": False,
                          "text": "iteration 1, phase 1: 1 of 2 opponents still to publish version 2 (opponent_1)"}
    ok(coord.handle(Cancel(job_id)), Cancelled)
    with serving(coord):
        cancelled = json.loads(pbrl(coord, capsys, "show", str(job_id), "--format", "json"))["phase"]
    assert cancelled["text"] == ("iteration 1, phase 1: 1 of 2 opponents still to publish version 2 (opponent_1); "
                                 "stopped: every learner's task has ended")


def test_a_learner_that_never_published_holds_the_start_up(coord, capsys):
    job_id = submit(coord, kind="pbrl", opponents=2, side="agent_0", placement="spread")
    tasks = lease_learners(coord, "w1", procs=2)  # opponent_1 finds no free process
    for task in tasks.values():
        publish(coord, task, [0])
    with serving(coord):
        phase = phase_of(coord, capsys, job_id)
    assert phase == {"iteration": None, "phase": None, "holding": ["opponent_1"], "stale": ["opponent_1"],
                     "done": False, "text": "starting: 1 of 3 learners still to publish version 0 (opponent_1); "
                                            + STALE}


def test_a_job_of_placement_one_has_no_learners(coord, capsys):
    one = submit(coord, kind="pbrl", opponents=2, side="agent_0")
    spread = submit(coord, kind="pbrl", opponents=2, side="agent_0", placement="spread")
    with serving(coord):
        details = json.loads(pbrl(coord, capsys, "show", str(one), "--format", "json"))
        shown = pbrl(coord, capsys, "show", str(one))
        listed = json.loads(pbrl(coord, capsys, "jobs", "--format", "json"))
        alone = pbrl(coord, capsys, "jobs", str(one))
        both = pbrl(coord, capsys, "jobs")
    assert (details["learners"], details["phase"]) == ([], None)
    assert "learners" not in shown and "phase" not in shown
    assert [line.split(":")[0] for line in shown.splitlines() if line.startswith("  task ")] == [
        f"  task {details['tasks'][0]['id']} (train)"]
    assert [(row["job_id"], row["learners"]) for row in listed] == [(one, 0), (spread, 3)]
    assert listed[0]["phase"] is None
    # Nothing published yet, nobody leased: every learner is still to start, none stale.
    assert listed[1]["phase"]["text"] == ("starting: 3 of 3 learners still to publish version 0 (protagonist, "
                                          "opponent_0, opponent_1)")
    assert "SPREAD" not in alone
    header, first, second = both.splitlines()
    assert header.split()[-1] == "SPREAD" and first.endswith("  -") and second.endswith("3 learners, starting")


def test_a_task_error_is_bounded_and_shown_with_its_control_characters_escaped(coord, capsys):
    job = submit(coord, kind="selfplay")
    ok(coord.handle(Ready("w1", "host", 2, "cpu", 1)), Registered)
    (task,) = ok(coord.handle(Heartbeat("w1", [], [])), HeartbeatReply).tasks
    with pytest.raises(ProtocolError, match="TaskFailed.error"):  # the bound: refused on the wire
        encode(TaskFailed(task.task_id, task.lease_epoch, "x" * (MAX_ERROR_CHARS + 1), True))
    ansi = "boom \x1b[2J\x1b[31mred\x07 at line 3\nnext line"
    ok(coord.handle(TaskFailed(task.task_id, task.lease_epoch, ansi, True)), Ack)
    with serving(coord):
        shown = pbrl(coord, capsys, "show", str(job))
    assert "\x1b" not in shown and "\x07" not in shown
    assert "last error: boom \\x1b[2J\\x1b[31mred\\x07 at line 3\nnext line" in shown


def test_a_job_whose_learners_a_query_reply_cut_short_gets_no_phase(coord):
    # More learners than a Query returns rows (`MAX_QUERY_ROWS`): the last job's are cut short, and
    # `pbrl jobs` gives it no phase rather than a wrong one.
    jobs = -(-(MAX_QUERY_ROWS + 1) // (MAX_POPULATION + 1))
    ids = [submit(coord, kind="pbrl", opponents=MAX_POPULATION, side="agent_0", placement="spread")
           for _ in range(jobs)]

    def rows_of(sql):
        reply = ok(coord.handle(Query(sql)), QueryResult)
        return [dict(zip(reply.columns, row)) for row in reply.rows]

    rows = job_rows(rows_of)
    assert [row["job_id"] for row in rows] == ids and {row["learners"] for row in rows} == {MAX_POPULATION + 1}
    assert [row["phase"] is None for row in rows] == [False] * (jobs - 1) + [True]
    assert rows[0]["phase"]["text"].startswith(f"starting: {MAX_POPULATION + 1} of {MAX_POPULATION + 1} learners")
