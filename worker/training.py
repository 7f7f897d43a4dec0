"""The one training loop around a procedure, for `pbrl train` and for the service alike.

`train(procedure, sink)` resumes from the sink's newest complete set of checkpoints, runs
iterations until the reported policy reached its timesteps, hands the sink every iteration's
metrics records, and checkpoints every policy at each interval and at the end. Where those go is
the sink's business:

- `FileSink` (`pbrl train`, `train_local`): `metrics.jsonl`, `checkpoints/<policy>-<timesteps>.safetensors`
  and `run.json` in a directory; resuming drops the records newer than the checkpoint resumed from.
- `worker.task.LeaseSink` (the service): `MetricsReport`s and `CheckpointUpload`s under the task's
  lease; the coordinator drops the superseded records itself when it leases the task again.

Neither computes an attack's timesteps-to-exploit while it runs: a resumed run sees only the
iterations after its resume point. It is computed from the whole stored curve, by
`contract.crossings` (`train_local` on `metrics.jsonl`, the coordinator on its rows).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Callable, Protocol

from contract import jobs
from contract.crossings import crossings
from contract.jobs import default_checkpoint_every
from contract.store import sha256_hex
from policies.checkpoint import CheckpointError, read_metadata
from worker.procedures import Procedure, TrainedPolicy, TrainingError, make_procedure, make_run


class Sink(Protocol):
    """Where a training run's checkpoints and metrics go, and where it resumes from."""

    def resume(self, procedure: Procedure) -> dict[str, bytes] | None:
        """The blobs (policy_id -> checkpoint) of the newest complete set of `procedure`'s policies
        to continue from; None: start afresh."""

    def start(self, procedure: Procedure) -> None:
        """Called once before the first iteration, after any resume."""

    def record(self, records: list[dict]) -> None:
        """The metrics records of one iteration."""

    def save(self, procedure: Procedure) -> None:
        """A checkpoint of every policy, at the timesteps they have now."""

    def checkpoints(self) -> dict[str, dict]:
        """policy_id -> how this sink names the latest checkpoint of that policy (for the result)."""


def train(procedure: Procedure, sink: Sink, checkpoint_every: int | None = None, progress: bool = False) -> dict:
    """Run `procedure` to its end through `sink`; returns the run's result: timesteps, where it
    resumed, each policy's side, timesteps and latest checkpoint, and an attack's threshold."""
    run = procedure.run
    blobs = sink.resume(procedure)
    resumed_at = None
    if blobs is not None:
        procedure.restore(blobs)
        resumed_at = procedure.reported.timesteps
    sink.start(procedure)
    every = checkpoint_every or default_checkpoint_every(run.timesteps, run.config.batch_size)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=run.timesteps, initial=procedure.reported.timesteps, unit="step", unit_scale=True,
                   desc=f"{run.kind} {run.env_name}", dynamic_ncols=True)
    try:
        while not procedure.done():
            records = procedure.iterate()
            sink.record(records)
            if procedure.reported.timesteps % every == 0 or procedure.done():
                sink.save(procedure)
            if bar:
                head = records[0]  # its steps_per_s is the iteration's wall rate (`Procedure.iterate`)
                bar.update(head["timesteps"] - bar.n)
                bar.set_postfix(ret=f"{head['episode_return_mean']:.3g}" if head["episode_return_mean"] is not None
                                else "-", sps=f"{head['steps_per_s'] or 0:,.0f}")
    finally:
        if bar:
            bar.close()
    latest = sink.checkpoints()
    result = {
        "timesteps": procedure.reported.timesteps,
        "resumed_at": resumed_at,
        "policies": {p.policy_id: {"side": p.side, "timesteps": p.timesteps, **latest[p.policy_id]}
                     for p in procedure.policies},
    }
    if procedure.threshold is not None:
        result["threshold"] = procedure.threshold
    return result


# --- the local mode: `pbrl train` ---------------------------------------------------------------


class FileSink:
    """A run's files in one directory: `metrics.jsonl` (a JSON record per line), checkpoints as
    `checkpoints/<policy_id>-<timesteps>.safetensors`, and `run.json` (the resolved settings)."""

    def __init__(self, out_dir: str | os.PathLike, on_record: Callable[[dict], None] | None = None):
        self.out = Path(out_dir)
        self.checkpoint_dir = self.out / "checkpoints"
        self.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        self.metrics_path = self.out / "metrics.jsonl"
        self._on_record = on_record
        self._latest: dict[str, Path] = {}

    def resume(self, procedure: Procedure) -> dict[str, bytes] | None:
        ids = {p.policy_id for p in procedure.policies}
        by_timesteps: dict[int, dict[str, Path]] = {}
        for path in self.checkpoint_dir.glob("*.safetensors"):
            policy_id, _, steps = path.stem.rpartition("-")
            if policy_id in ids and steps.isdigit():
                by_timesteps.setdefault(int(steps), {})[policy_id] = path
        complete = [steps for steps, found in by_timesteps.items() if set(found) == ids]
        if not complete:
            return None
        self._latest = dict(by_timesteps[max(complete)])
        return {policy_id: path.read_bytes() for policy_id, path in self._latest.items()}

    def start(self, procedure: Procedure) -> None:
        run = procedure.run
        self._truncate_metrics({p.policy_id: p.iteration for p in procedure.policies})
        (self.out / "run.json").write_text(json.dumps({**dataclasses.asdict(run), "config": run.config.to_dict()},
                                                      indent=2))

    def record(self, records: list[dict]) -> None:
        with self.metrics_path.open("a") as metrics:
            for record in records:
                metrics.write(json.dumps(record) + "\n")
        if self._on_record:
            for record in records:
                self._on_record(record)

    def save(self, procedure: Procedure) -> None:
        # Written to a temporary name and renamed, so that a crash never leaves a torn checkpoint.
        for policy in procedure.policies:
            path = self._path(policy)
            tmp = path.with_suffix(".tmp")
            tmp.write_bytes(procedure.checkpoint(policy))
            tmp.replace(path)
            self._latest[policy.policy_id] = path

    def checkpoints(self) -> dict[str, dict]:
        return {policy_id: {"checkpoint": str(path)} for policy_id, path in self._latest.items()}

    def curve(self, policy_id: str) -> list[tuple[int, float | None]]:
        """(timesteps, mean return) of every stored record of `policy_id`, in training order."""
        return [(r["timesteps"], r["episode_return_mean"]) for r in self._records() if r["policy_id"] == policy_id]

    def _path(self, policy: TrainedPolicy) -> Path:
        return self.checkpoint_dir / f"{policy.policy_id}-{policy.timesteps:012d}.safetensors"

    def _records(self) -> list[dict]:
        if not self.metrics_path.exists():
            return []
        return [json.loads(line) for line in self.metrics_path.read_text().splitlines() if line]

    def _truncate_metrics(self, iterations: dict[str, int]) -> None:
        """Drop metric records newer than the checkpoint a run resumes from, so none is counted twice."""
        if not self.metrics_path.exists():
            return
        kept = [r for r in self._records() if r["iteration"] <= iterations.get(r["policy_id"], 0)]
        self.metrics_path.write_text("".join(json.dumps(r) + "\n" for r in kept))


def train_local(
    kind: str,
    env_name: str,
    timesteps: int,
    *,
    out_dir: str | os.PathLike = "runs/local",
    checkpoint_every: int | None = None,
    progress: bool = True,
    on_record: Callable[[dict], None] | None = None,
    **settings,
) -> dict:
    """Run one procedure to the end in this process, writing `metrics.jsonl`, checkpoints and
    `summary.json` to `out_dir`; resume from the checkpoints there if a previous run stopped.

    `settings` are `make_run`'s (seed, preset, opponents, side, victim, device, overrides, config,
    env_options). Returns the summary (for an attack: its threshold and timesteps-to-exploit, from
    the whole of `metrics.jsonl`).
    """
    if settings.get("config") is None:  # a PPOConfig given whole (tests, benchmarks) is the caller's to vouch for
        check_spec(kind, env_name, timesteps, checkpoint_every, settings)
    run = make_run(kind, env_name, timesteps, **settings)
    procedure = make_procedure(run)
    sink = FileSink(out_dir, on_record)
    summary = {"kind": kind, "env": env_name, "seed": run.seed,
               **train(procedure, sink, checkpoint_every=checkpoint_every, progress=progress)}
    if procedure.threshold is not None:
        found = crossings(sink.curve(procedure.reported.policy_id), procedure.threshold)
        summary["timesteps_to_exploit"], summary["timesteps_to_exploit_held"] = found.first, found.held
        summary["victim"] = str(run.victim_path)
    (sink.out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


SPEC_SETTINGS = ("seed", "preset", "opponents", "side", "overrides", "env_options")
"""`train_local`'s settings that are job-spec fields (`contract.jobs.FIELDS`)"""


def check_spec(kind: str, env_name: str, timesteps: int, checkpoint_every: int | None, settings: dict) -> None:
    """Validate a local run as the job spec it is, with the coordinator's validation
    (`contract.jobs.validate_spec`), so that `pbrl train` and `pbrl submit` refuse the same spec
    with the same errors. An attack's victim is a checkpoint file here: `LocalCheckpoints` resolves
    it. Raises InvalidSpec with every error."""
    spec = {"kind": kind, "env": env_name, "timesteps": timesteps,
            **{field: settings[field] for field in SPEC_SETTINGS if settings.get(field) is not None}}
    if checkpoint_every is not None:
        spec["checkpoint_every"] = checkpoint_every
    lookup = LocalCheckpoints()
    unreadable = None
    if settings.get("victim") is not None:
        try:
            spec["victim"] = lookup.add(settings["victim"])
        except (OSError, CheckpointError) as error:
            unreadable = f"victim: {error}"
    _, errors = jobs.validate_spec(spec, lookup)
    if unreadable is not None:  # instead of "victim: is required"
        errors = [unreadable] + [error for error in errors if not error.startswith("victim: ")]
    if errors:
        raise InvalidSpec(errors)


class InvalidSpec(TrainingError):
    """A local run's job spec was refused; `errors` are `contract.jobs.validate_spec`'s."""


class LocalCheckpoints:
    """`contract.jobs.Lookup` for `pbrl train`: no database, only checkpoint files, each known by
    the SHA-256 of its bytes and named by its path."""

    def __init__(self) -> None:
        self._files: dict[str, tuple[str, jobs.PolicyInfo]] = {}

    def add(self, path: str | os.PathLike) -> str:
        """The hash of the checkpoint file at `path`, which the lookup now knows (OSError if it cannot
        be read, CheckpointError if it is not a checkpoint)."""
        try:
            data = Path(path).read_bytes()
        except FileNotFoundError:
            raise FileNotFoundError(f"checkpoint file {os.fspath(path)} does not exist") from None
        metadata = read_metadata(data)
        sha256 = sha256_hex(data)
        self._files[sha256] = (os.fspath(path), jobs.PolicyInfo(job_id=0, side=metadata["agent"], env=metadata["env"]))
        return sha256

    def job(self, job_id: int) -> jobs.JobInfo | None:
        return None

    def policy(self, policy_id: str) -> jobs.PolicyInfo | None:
        return next((info for path, info in self._files.values() if path == policy_id), None)

    def checkpoint_policy(self, sha256: str) -> str | None:
        return self._files[sha256][0] if sha256 in self._files else None
