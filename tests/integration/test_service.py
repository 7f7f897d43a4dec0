"""The service end to end: a real `coordinator serve`, real `worker join` processes, real ZeroMQ
sockets over TCP and a real database: a SQLite file, and on loopback also a PostgreSQL server when
PBRL_TEST_POSTGRES_URL is set; results read back with plain DB-API drivers (sqlite3, psycopg).

- on loopback: a self-play job, a PBRL job with n=2 and an attack on the PBRL protagonist;
- across hosts: the coordinator and two workers each in its own network namespace (veth links),
  each worker with its own checkpoint cache, completing a PBRL job and an attack on it, every
  connection CURVE with keys made by `coordinator keys`. The PBRL job asks for a rollout helper:
  the other worker, idle while the attack waits for its victim, plays shares of the PBRL
  learner's rollouts over the network. Where namespaces cannot be made, the test says so and
  falls back to a distinct 127.0.0.x address.

On loopback everything is plaintext (`--insecure`), as a single machine's service may be.
"""

from __future__ import annotations

import contextlib
import json
import sqlite3

from harness import BIN, HELPER_PLAYED, check_results, curve_flags, make_keys, service
from helpers import free_port, query
import netns


def test_selfplay_pbrl_and_attack_on_loopback(tmp_path, database):
    port = free_port()
    host = f"127.0.0.1:{port}"
    with service(tmp_path) as svc:
        svc.coordinator(f"tcp://{host}", db=database)
        for i in (1, 2):
            svc.worker(f"worker{i}", host)
        every = 400
        jobs = {
            "selfplay": svc.submit(host, "selfplay", "--env", "simple_push_comm10", "--timesteps", "1000",
                                   "--checkpoint-every", str(every)),
            "pbrl": svc.submit(host, "pbrl", "--env", "simple_push_comm10", "--timesteps", "800", "--opponents", "2",
                               "--side", "aggressor", "--checkpoint-every", str(every)),
        }
        jobs["attack"] = svc.submit(host, "attack", "--env", "simple_push_comm10", "--timesteps", "800",
                                    "--side", "defender", "--victim", f"{jobs['pbrl']}:protagonist",
                                    "--checkpoint-every", str(every))
        for job_id in jobs.values():
            svc.wait(host, job_id)
        listing = json.loads(svc.pbrl("jobs", "--host", host, "--format", "json").stdout)
        assert {row["id"] if "id" in row else row["job_id"] for row in listing} >= set(jobs.values())

    check_results(database, jobs, {"selfplay": 1000, "pbrl": 800, "attack": 800}, every)
    rows = query(database, "SELECT attack_job_id, victim_job_id, victim_kind, population_size, threshold "
                           "FROM exploitability")
    assert len(rows) == 1
    attack_job, victim_job, victim_kind, population, threshold = rows[0]
    assert (attack_job, victim_job, victim_kind, population) == (jobs["attack"], jobs["pbrl"], "pbrl", 2)
    assert threshold is not None


def test_multi_host_pbrl(tmp_path, capsys):
    usable, reason = netns.available()
    port = free_port()
    keys = make_keys(tmp_path, {"worker1": "worker", "worker2": "worker", "cli": "user"})
    with service(tmp_path) as svc, contextlib.ExitStack() as stack:
        svc.client_flags = curve_flags(keys, "cli")
        if usable:
            coordinator, workers = stack.enter_context(netns.hosts(2))
            bind = f"tcp://0.0.0.0:{port}"
            worker_hosts = [(w.command, f"{w.coordinator_address}:{port}") for w in workers]
            cli = (coordinator.command([]), f"127.0.0.1:{port}")
            with capsys.disabled():
                print(f"\n[multi-host] coordinator in netns {coordinator.namespace}, workers in "
                      f"{', '.join(w.namespace + ' (' + w.address + ')' for w in workers)}")
        else:
            address = "127.0.0.3"
            bind = f"tcp://{address}:{port}"
            worker_hosts = [(lambda argv: argv, f"{address}:{port}")] * 2
            cli = ([], f"{address}:{port}")
            with capsys.disabled():
                print(f"\n[multi-host] network namespaces unavailable ({reason}); "
                      f"falling back to the coordinator on {address}")
        svc.start("coordinator", (coordinator.command if usable else (lambda a: a))(
            [str(BIN / "coordinator"), "serve", "--db", str(tmp_path / "pbrl.db"), "--store",
             str(tmp_path / "store"), "--bind", bind, "--keys", str(keys)]))
        for i, (wrap, host) in enumerate(worker_hosts, start=1):
            svc.start(f"worker{i}", wrap([str(BIN / "worker"), "join", "--host", host, "--procs", "1",
                                          "--cache", str(tmp_path / f"cache{i}"), *curve_flags(keys, f"worker{i}")]))
        prefix, host = cli
        every = 400
        # Long enough (40 rollouts, ~12 s) for the other worker's helper to start (spawn, torch) and
        # play: it is placed about a second after the learner starts, and gives way to the attack.
        jobs = {"pbrl": svc.submit(host, "pbrl", "--env", "simple_push_comm10", "--timesteps", "4000",
                                   "--opponents", "2", "--side", "aggressor", "--checkpoint-every", str(every),
                                   "--rollout-helpers", "1", prefix=prefix)}
        jobs["attack"] = svc.submit(host, "attack", "--env", "simple_push_comm10", "--timesteps", "800",
                                    "--side", "defender", "--victim", f"{jobs['pbrl']}:protagonist",
                                    "--checkpoint-every", str(every), prefix=prefix)
        for job_id in jobs.values():
            svc.wait(host, job_id, prefix=prefix)

        logs = svc.log("worker1") + svc.log("worker2")

    check_results(tmp_path / "pbrl.db", jobs, {"pbrl": 4000, "attack": 800}, every)
    # The PBRL learner's worker and its helper's are the two hosts; the helper played shares.
    assert "rollout helper" in logs and HELPER_PLAYED.search(logs), logs[-3000:]
    with sqlite3.connect(tmp_path / "pbrl.db") as con:
        workers_seen = con.execute("SELECT COUNT(*) FROM workers").fetchone()[0]
        owners = {r[0] for r in con.execute("SELECT lease_owner FROM tasks")}
    assert workers_seen == 2
    # The attack's victim came from the store through the coordinator into a worker's own cache.
    caches = [p for i in (1, 2) for p in (tmp_path / f"cache{i}").rglob("*") if p.is_file()]
    assert caches and owners
