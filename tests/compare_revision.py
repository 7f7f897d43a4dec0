"""Same seed, same curve: the learning metrics of this checkout against those of another revision, by hand.

    .venv/bin/python tests/compare_revision.py --base REV [--head REV] [--keep DIR]

For a redesign that must not change what is learned. Checks REV out into a temporary git worktree
(and `--head`, if given, into another; else this checkout is compared as it is) and, for each tree
(REV's, then the other), runs a fixed self-play, PBRL-2 and attack run on simple_push_comm10,
twice: in process (`pbrl train`) and through the service (`coordinator serve`, one `worker join`
with three processes, `pbrl submit`), plus the PBRL-2 run as a spread job (one learner per policy)
through the service. Each command runs the tree's own code (its modules on `PYTHONPATH`, started
from its own entry point: the console scripts are this checkout's). Then it compares every
metrics record, field by field, except the timing fields (seconds and rates, which vary run to
run): REV against this checkout, in process and through the service, and the two modes against
each other (the spread job against the in-process PBRL-2). Prints the records compared and every
difference; exit code 0 only if there is none.
"""

from __future__ import annotations

import argparse
import json
import os
import sqlite3
import subprocess
import sys
import tempfile
from pathlib import Path

# The helper modules, found as tests/conftest.py has pytest find them: `helpers`, `harness`.
sys.path[:0] = [str(Path(__file__).parent / folder) for folder in ("support", "integration")]
from harness import TINY, WAIT_S, service  # noqa: E402
from helpers import free_address  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TIMING_FIELDS = {"rollout_s", "learn_s", "steps_per_s"}
"""wall-clock fields of a metrics record (and any field named *_s or *_per_s): not compared"""
ENV = "simple_push_comm10"
TIMESTEPS = {"selfplay": 1000, "pbrl": 1000, "attack": 2000}
RUNS = {  # name -> (kind, flags); the attack's victim is the self-play aggressor
    "selfplay": ("selfplay", ["--seed", "3"]),
    "pbrl": ("pbrl", ["--seed", "4", "--opponents", "2", "--side", "aggressor"]),
    "attack": ("attack", ["--seed", "5", "--side", "defender"]),
}
SERVICE_ONLY = {  # name -> (kind, flags, the in-process run it must equal)
    "spread": ("pbrl", ["--seed", "4", "--opponents", "2", "--side", "aggressor", "--placement", "spread"], "pbrl"),
}
KEYS = ("policy_id", "iteration")


def command(tree: Path, name: str) -> list[str]:
    """The argv that runs the command `name` (pbrl, coordinator, worker) of `tree`'s code: where its
    entry point lives depends on the revision (the `pbrl` commands were `coordinator.cli`'s)."""
    module, function = {
        "pbrl": "pbrl.cli:pbrl_main" if (tree / "pbrl" / "cli.py").is_file() else "coordinator.cli:pbrl_main",
        "coordinator": "coordinator.cli:coordinator_main",
        "worker": "worker.cli:main",
    }[name].split(":")
    return [sys.executable, "-c", f"import sys; from {module} import {function}; sys.exit({function}())"]


def comparable(record: dict) -> dict:
    return {k: v for k, v in record.items()
            if k not in TIMING_FIELDS and not k.endswith("_s") and not k.endswith("_per_s")}


def in_process(tree: Path, out: Path) -> dict[str, list[dict]]:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    records = {}
    for name, (kind, flags) in RUNS.items():
        extra = (["--victim", str(out / "selfplay" / "checkpoints" / f"adversary_0-{TIMESTEPS['selfplay']:012d}.safetensors")]
                 if kind == "attack" else [])
        subprocess.run([*command(tree, "pbrl"), "train", kind, "--env", ENV, "--timesteps", str(TIMESTEPS[name]),
                        *flags, *extra, *TINY, "--out", str(out / name), "--no-progress"], env=env, check=True,
                       capture_output=True, cwd=tree)
        lines = (out / name / "metrics.jsonl").read_text().splitlines()
        records[name] = [comparable(json.loads(line)) for line in lines if line]
    return records


def through_service(tree: Path, out: Path) -> dict[str, list[dict]]:
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(tree)}
    host = free_address()

    def pbrl(*args: str) -> str:
        done = subprocess.run([*command(tree, "pbrl"), *args, "--host", host, "--insecure"], env=env, cwd=tree,
                              capture_output=True, text=True, timeout=WAIT_S + 30)
        assert done.returncode == 0, f"pbrl {' '.join(args)}: {done.stdout}{done.stderr}"
        return done.stdout

    jobs = {}
    with service(out) as svc:
        svc.start("coordinator", [*command(tree, "coordinator"), "serve", "--db", str(out / "pbrl.db"), "--store",
                                  str(out / "store"), "--bind", host, "--insecure"], env=env)
        svc.start("worker", [*command(tree, "worker"), "join", "--host", host, "--procs", "3", "--cache",
                             str(out / "cache"), "--insecure"], env=env)
        for name, (kind, flags, *same_as) in {**RUNS, **SERVICE_ONLY}.items():
            extra = ["--victim", f"{jobs['selfplay']}:adversary_0"] if kind == "attack" else []
            timesteps = TIMESTEPS[same_as[0] if same_as else name]
            submitted = pbrl("submit", kind, "--env", ENV, "--timesteps", str(timesteps), *flags, *extra, *TINY)
            jobs[name] = int(submitted.strip().splitlines()[-1])
        for job_id in jobs.values():
            pbrl("wait", str(job_id), "--timeout", str(WAIT_S))
    records = {}
    with sqlite3.connect(out / "pbrl.db") as con:
        con.row_factory = sqlite3.Row
        for name, job_id in jobs.items():
            rows = con.execute("SELECT * FROM metrics WHERE job_id = ? ORDER BY policy_id, iteration", (job_id,))
            records[name] = []
            for row in rows:
                record = {k: row[k] for k in row.keys() if k not in ("job_id", "recorded_at", "task_id", "lease_epoch")}
                record["policy_id"] = record["policy_id"].split(":", 1)[1]
                records[name].append(comparable(record))
    return records


def differences(a: dict[str, list[dict]], b: dict[str, list[dict]], what: str,
                pairs: dict[str, str] | None = None) -> list[str]:
    """Every field that differs between the runs of `a` and `b` of the same name (`pairs`: b's run
    -> a's, where they differ)."""
    found = []
    for name, other in (pairs or {name: name for name in a.keys() & b.keys()}).items():
        left = {tuple(r[k] for k in KEYS): r for r in a[other]}
        right = {tuple(r[k] for k in KEYS): r for r in b[name]}
        if left.keys() != right.keys():
            found.append(f"{what}, {name}: records {sorted(left.keys() ^ right.keys())} in one only")
        for key in sorted(left.keys() & right.keys()):
            # The service stores what the library's record has; compare the fields both have.
            for field in sorted(left[key].keys() & right[key].keys()):
                if left[key][field] != right[key][field]:
                    found.append(f"{what}, {name} {key}: {field} {left[key][field]!r} != {right[key][field]!r}")
    return found


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", required=True, help="the git revision to compare with, e.g. HEAD~3")
    parser.add_argument("--head", help="compare this revision rather than the working tree")
    parser.add_argument("--keep", help="keep the runs in this directory")
    args = parser.parse_args()
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="pbrl-compare-"))
    work.mkdir(parents=True, exist_ok=True)
    trees = {"base": work / "base-tree", "this": work / "head-tree" if args.head else ROOT}
    for label, revision in (("base", args.base), ("this", args.head)):
        if revision and not trees[label].exists():
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(trees[label]), revision],
                           check=True, capture_output=True)
    try:
        results = {}
        for label, tree in trees.items():
            print(f"{label} ({tree}): in process ...", flush=True)
            local = in_process(tree, work / label / "local")
            print(f"{label}: through the service ...", flush=True)
            results[label] = (local, through_service(tree, work / label / "service"))
    finally:
        for tree in trees.values():
            if tree != ROOT:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], capture_output=True)
    modes = {**{name: name for name in RUNS}, **{name: run[2] for name, run in SERVICE_ONLY.items()}}
    found = (differences(results["base"][0], results["this"][0], "in process, base vs this")
             + differences(results["base"][1], results["this"][1], "service, base vs this")
             + differences(results["this"][0], results["this"][1], "this, in process vs service", modes))
    compared = {mode: sum(len(records) for records in results["this"][index].values())
                for index, mode in enumerate(("in process", "service"))}
    fields = len(results["this"][0]["selfplay"][0])
    print(f"{compared['in process']} metrics records in process and {compared['service']} through the service per "
          f"tree ({fields} fields each, timings left out), runs {', '.join(modes)}: "
          f"{'no difference' if not found else f'{len(found)} differences'}")
    for line in found[:50]:
        print("  " + line)
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
