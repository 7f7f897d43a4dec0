"""Heartbeat latency while other clients run the heaviest requests the coordinator allows.

    .venv/bin/python tests/benchmarks/bench_heavy_clients.py [--seconds 30] [--query-timeout 10] [--interval 0.05]
    .venv/bin/python tests/benchmarks/bench_heavy_clients.py --clients upload [--upload-mib 64]

A `coordinator serve --insecure` on a SQLite file in a temporary directory and a loopback port, as a
process of its own. One simulated worker (`Ready`, then a `Heartbeat` every `--interval` seconds, one
request in flight, as bench_coordinator_load.py's workers) measures the reply latency of each
heartbeat. Meanwhile, each in a process of its own, other clients load it with the heaviest
requests allowed, back to back:

- two run a recursive CTE that never ends, interrupted at the time budget (`--query-timeout`);
- one runs queries whose results fill the size budget (10,000 rows of 1 kB: cut at MAX_QUERY_REPLY_BYTES);
- one submits the largest experiment allowed (`jobs.MAX_EXPERIMENT_JOBS` children training up to
  `jobs.MAX_EXPERIMENT_POLICIES` policies), again and again;
- with `--clients ...,cancel`: one submits it and cancels it, again and again (cancel_job is set-based);
- with `--clients ...,upload`: one uploads checkpoints of `--upload-mib` MiB (64; the frame limit is
  256) under a lease of its own, back to back, each of new content (hashed, checked and written with
  its fsyncs by the coordinator's blob thread, off the loop), heartbeating its lease between them.
  The store is deleted at the end;
- with `--clients ...,fetch`: one uploads one such checkpoint, then asks for it back to back
  (CheckpointRequest: read and re-hashed by the blob thread, sent by the loop).

Printed: heartbeats measured, their latency p50 / p99 / max against the goal (p99 under 50 ms), and
how many requests of each heavy kind were answered (and how: result, error code).
"""

from __future__ import annotations

import argparse
import hashlib
import multiprocessing
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from contract.client import CoordinatorClient, NoReply
from contract.protocol import (
    Cancel, CheckpointMetadata, CheckpointRequest, CheckpointUpload, Error, Heartbeat, HeartbeatReply, Query, QueryResult,
    Ready, Submit, Submitted,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "support"))  # `helpers`, as tests/conftest.py finds it
from helpers import free_address  # noqa: E402

GOAL_P99_MS = 50.0
RECURSIVE = "WITH RECURSIVE c(x) AS (SELECT 1 UNION ALL SELECT x + 1 FROM c) SELECT count(*) FROM c"
BIG = ("WITH RECURSIVE c(x) AS (SELECT 1 UNION ALL SELECT x + 1 FROM c LIMIT 20000) "
       "SELECT x, hex(randomblob(500)) FROM c")
# 5 x (1 + 9) victims, each attacked by 4 adversaries: 250 jobs training 1,245 policies, both limits at once.
LARGEST = {"kind": "experiment", "env": "simple_push_comm10", "victim_timesteps": 200, "selfplay": True,
           "pbrl_opponents": list(range(18, 27)), "victim_seeds": list(range(5)), "adversary_seeds": list(range(4)),
           "victim_side": "agent_0",
           "overrides": {"batch_size": 200, "minibatch_size": 100, "num_envs": 8, "num_epochs": 2}}


UPLOADER_JOB = {"kind": "selfplay", "env": "simple_push_comm10", "timesteps": 200,
                "overrides": {"batch_size": 200, "minibatch_size": 100, "num_envs": 8, "num_epochs": 2}}


def take_a_lease(address: str) -> tuple[int, int]:
    """The lease of a job of its own, for the upload client: claimed by a fake worker before the
    measured worker registers (which would claim it otherwise)."""
    with CoordinatorClient(address) as client:
        client.request(Ready("bench-uploader", "here", 1, "cpu", 1))
        client.request(Submit(dict(UPLOADER_JOB, name="bench-uploads")))
        for _ in range(100):
            reply = client.request(Heartbeat("bench-uploader", []))
            if isinstance(reply, HeartbeatReply) and reply.tasks:
                return reply.tasks[0].task_id, reply.tasks[0].lease_epoch
            time.sleep(0.1)
    raise SystemExit("the upload client's fake worker claimed no task")


def heavy(kind: str, address: str, stop_at: float, counts, lease=None, upload_mib: int = 64) -> None:
    content = bytearray(os.urandom(upload_mib * 1024**2)) if kind in ("upload", "fetch") else None
    uploaded = 0
    with CoordinatorClient(address) as client:
        if kind == "fetch":
            fetched = hashlib.sha256(content).hexdigest()
            meta = CheckpointMetadata("agent_0", "agent_0", "agent_0", 10**9, 10**9)
            reply = client.request(CheckpointUpload(*lease, fetched, meta, bytes(content)), timeout_s=120)
            assert not isinstance(reply, Error), reply
        while time.time() < stop_at:
            try:
                if kind == "fetch":
                    reply = client.request(CheckpointRequest(fetched), timeout_s=120)
                elif kind == "upload":
                    uploaded += 1
                    content[:8] = uploaded.to_bytes(8, "little")  # new content, a new blob
                    blob = bytes(content)
                    meta = CheckpointMetadata("agent_0", "agent_0", "agent_0", uploaded, uploaded)
                    reply = client.request(CheckpointUpload(*lease, hashlib.sha256(blob).hexdigest(), meta, blob),
                                           timeout_s=120)
                    client.request(Heartbeat("bench-uploader", [lease]), timeout_s=60)  # renews the lease
                elif kind == "submit":
                    reply = client.request(Submit(LARGEST), timeout_s=60)
                elif kind == "cancel":
                    reply = client.request(Submit(LARGEST), timeout_s=60)
                    if isinstance(reply, Submitted):
                        reply = client.request(Cancel(reply.job_id), timeout_s=60)
                else:
                    reply = client.request(Query(RECURSIVE if kind == "cte" else BIG), timeout_s=60)
            except NoReply:
                counts[f"{kind}: no reply"] = counts.get(f"{kind}: no reply", 0) + 1
                continue
            how = reply.code if isinstance(reply, Error) else type(reply).__name__
            if isinstance(reply, QueryResult) and reply.truncated:
                how += " (truncated)"
            key = f"{kind}: {how}"
            counts[key] = counts.get(key, 0) + 1


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--query-timeout", type=float, default=10.0)
    parser.add_argument("--interval", type=float, default=0.05, help="seconds between the worker's heartbeats")
    parser.add_argument("--clients", default="cte,cte,big,submit",
                        help="the heavy clients, comma-separated: cte, big, submit, cancel, upload, fetch "
                             "(default: cte,cte,big,submit)")
    parser.add_argument("--upload-mib", type=int, default=64, help="size of the upload client's checkpoints (MiB)")
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-heavy-"))
    address = free_address()
    log = open(tmp / "coordinator.log", "w")
    server = subprocess.Popen([str(Path(sys.executable).parent / "coordinator"), "serve", "--db",
                               f"sqlite:///{tmp}/pbrl.db", "--store", str(tmp / "store"), "--bind", address,
                               "--insecure", "--query-timeout", str(args.query_timeout), "--log-level", "WARNING"],
                              stdout=log, stderr=subprocess.STDOUT)
    try:
        with CoordinatorClient(address) as worker:
            for _ in range(60):
                try:
                    worker.request(Query("SELECT 1"), timeout_s=1)
                    break
                except NoReply:
                    pass
            kinds = args.clients.split(",")
            lease = take_a_lease(address) if {"upload", "fetch"} & set(kinds) else None
            worker.request(Ready("bench-worker", "here", 1, "cpu", 1))
            manager = multiprocessing.Manager()
            counts = manager.dict()
            stop_at = time.time() + args.seconds
            clients = [multiprocessing.Process(target=heavy, args=(kind, address, stop_at, counts, lease,
                                                                   args.upload_mib))
                       for kind in kinds]
            for client in clients:
                client.start()
            time.sleep(1.0)  # let the heavy load start
            latencies = []
            while time.time() < stop_at:
                start = time.perf_counter()
                worker.request(Heartbeat("bench-worker", []), timeout_s=30)
                latencies.append(time.perf_counter() - start)
                time.sleep(args.interval)
            for client in clients:
                client.join(args.query_timeout + 60)
        ms = np.array(latencies) * 1000
        p50, p99, worst = np.percentile(ms, 50), np.percentile(ms, 99), ms.max()
        uploads = f", checkpoints of {args.upload_mib} MiB" if {"upload", "fetch"} & set(kinds) else ""
        print(f"heartbeats measured: {len(ms)} over {args.seconds:g} s, heavy clients {args.clients} (query budget "
              f"{args.query_timeout:g} s{uploads})")
        print(f"{'':24}{'p50':>10}{'p99':>10}{'max':>10}{'goal p99':>12}")
        print(f"{'heartbeat reply (ms)':24}{p50:10.1f}{p99:10.1f}{worst:10.1f}{GOAL_P99_MS:12.0f}   "
              f"{'met' if p99 < GOAL_P99_MS else 'MISSED'}")
        print("heavy requests answered:", ", ".join(f"{k} x{v}" for k, v in sorted(counts.items())))
        print(f"cores: {os.cpu_count()}")
    finally:
        server.terminate()
        server.wait(10)
        shutil.rmtree(tmp / "store", ignore_errors=True)


if __name__ == "__main__":
    main()
