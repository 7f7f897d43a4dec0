"""What runs inside one task process of a worker: its connection to the coordinator, and the tasks.

The main process (`worker.agent`) starts one process per task (multiprocessing, spawn) with
`run_task`. The process opens its own connection to the coordinator and runs the task there with
the library code of `pbrl train` (`worker.training.train`) or `worker.evaluation.evaluate`:

- train: optionally fetch the victim (attack) and the checkpoints to resume from, then after
  every iteration send `MetricsReport`, at every checkpoint interval (and at the end) send a
  `CheckpointUpload` per policy, and finally `TaskDone` with the result.
- evaluate: fetch checkpoints A and B, play them, send `TaskDone` with the returns.

A train task whose spec asks for `rollout_helpers` binds its rollout socket on `data_host` with
CURVE (`worker.rollout_service`) and sends a `RolloutOffer` naming it after every iteration; the
coordinator places the helpers on other workers, whose agents run `run_rollout_helper`.

Everything is sent under the task's lease (task_id, lease_epoch), through `worker.lease.Lease`
(on the one coordinator client, `contract.client`). An `Error(stale_lease)` reply means another
worker owns the task now: the process stops at once, sending nothing more. A failure is reported
with `TaskFailed`: not retryable for a bad spec or checkpoint (`TrainingError`, `ValueError`),
retryable otherwise.

Imports from `coordinator` only `client`, `protocol` and `store` (for `BlobCache`). The training
code (and with it torch) is imported inside the functions that run tasks: the main process imports
this module for `run_task` and must stay small, since it never trains.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import signal
import traceback
from pathlib import Path

from contract import metrics
from contract.client import WORKER, CoordinatorClient
from contract.protocol import (MAX_ERROR_CHARS, CheckpointMetadata, CurveKeys, EvaluateTask, EvaluationResult,
                               PolicyResult, RolloutAssigned, TaskAssigned, TrainResult, TrainTask)
from contract.store import BlobCache
from worker import failpoints
from worker.lease import Lease, Orphaned, StaleLease, TaskError, fetch_blob
from worker.processes import LOG_FORMAT

log = logging.getLogger(__name__)



# --- the tasks -------------------------------------------------------------------------------------


class LeaseSink:
    """`worker.training.Sink` of a service task: metrics and checkpoints go to the coordinator under
    the task's lease, and a resumed task continues from the checkpoints its spec names. The
    coordinator superseded the metrics after that point when it leased the task again."""

    def __init__(self, lease: Lease, cache: BlobCache, resume: dict[str, str] | None, offer=None):
        self.lease, self.cache = lease, cache
        self._resume = resume or {}
        self._offer = offer
        self._latest: dict[str, str] = {}  # policy id -> SHA-256 of its newest checkpoint

    def resume(self, procedure) -> dict[str, bytes] | None:
        if not self._resume:
            return None
        blobs = {policy_id: fetch_blob(self.lease, self.cache, sha256) for policy_id, sha256 in self._resume.items()}
        self._latest.update(self._resume)
        return blobs

    def start(self, procedure) -> None:
        if self._resume:
            log.info("task %d: resumed %s at %d timesteps", self.lease.task_id, procedure.run.kind,
                     procedure.reported.timesteps)

    def record(self, records: list[dict]) -> None:
        self.lease.report_metrics([metrics.record_of(record) for record in records])
        if self._offer:  # again, for a coordinator restarted since (it keeps offers in memory only)
            self._offer()
        self.lease.check_parent()

    def save(self, procedure) -> None:
        for policy in procedure.policies:
            self._latest[policy.policy_id] = self.lease.upload_checkpoint(procedure.checkpoint(policy),
                                                                          self._metadata(procedure, policy))
            failpoints.reached("upload")

    def _metadata(self, procedure, policy) -> CheckpointMetadata:
        """What the coordinator records of a checkpoint."""
        return CheckpointMetadata(policy_id=policy.policy_id, role=policy.role, side=policy.side,
                                  timesteps=policy.timesteps, iteration=policy.iteration)

    def checkpoints(self) -> dict[str, dict]:
        return {policy_id: {"sha256": sha256} for policy_id, sha256 in self._latest.items()}


class LearnerSink(LeaseSink):
    """`LeaseSink` of a spread job's learner (`worker.procedures.Learner`). Every version of its policy
    may be waited for by the other learners (`coordinator.phases`): its initial weights are uploaded
    before the first iteration, and every iteration's after its metrics (so that a version never
    exists without its record). Each says whether the job's checkpoint cadence keeps it ("keep":
    every `every` timesteps, and the last) and the iteration's mean return (what the protagonist's
    opponent return is the mean of); the coordinator prunes the versions nobody needs any more."""

    def __init__(self, lease: Lease, cache: BlobCache, resume: dict[str, str] | None, every: int, offer=None):
        super().__init__(lease, cache, resume, offer)
        self._every = every
        self._returns: dict[str, float | None] = {}

    def start(self, procedure) -> None:
        super().start(procedure)
        if not self._resume:
            self.save(procedure)  # version 0, which the first phase plays

    def record(self, records: list[dict]) -> None:
        super().record(records)
        self._returns.update((r["policy_id"], r["episode_return_mean"]) for r in records)

    def _metadata(self, procedure, policy) -> CheckpointMetadata:
        done = policy.timesteps >= procedure.run.timesteps
        return dataclasses.replace(super()._metadata(procedure, policy),
                                   keep=policy.timesteps > 0 and (policy.timesteps % self._every == 0 or done),
                                   episode_return_mean=self._returns.get(policy.policy_id))


def run_train_task(lease: Lease, job_id: int, spec: TrainTask, cache: BlobCache, device: str,
                   rollout_procs: int = 0, data_host: str = "127.0.0.1") -> TrainResult:
    """Run a self-play, PBRL or attack procedure (or a spread job's learner of one policy) to its
    end, reporting as it goes; returns the result. The loop is `pbrl train`'s
    (`worker.training.train`), with a `LeaseSink`.

    This process is the learner of the procedure's policies (updates, optimizer state,
    checkpoints); with `rollout_procs` > 0 its rollouts are played by that many rollout processes
    of its own (`worker.rollout_service`), with 0 here. With the spec's `rollout_helpers` H > 0,
    every rollout is cut into max(1, rollout_procs) + H shares, played by its own processes and by
    whichever helpers on other workers connect to it at `data_host`.
    """
    from contract.jobs import default_checkpoint_every
    from worker.procedures import make_learner, make_procedure, make_run
    from worker.training import train

    victim_path = None
    if spec.procedure == "attack":
        if spec.victim_sha256 is None:
            raise TaskError("an attack's train task names no victim checkpoint (victim_sha256)", retryable=False)
        fetch_blob(lease, cache, spec.victim_sha256)
        # `Run` reads the victim from a file: the verified blob in the cache is one.
        victim_path = str(cache.path(spec.victim_sha256))
    # JSON has no tuples; PPOConfig's sizes are tuples.
    overrides = {k: tuple(v) if isinstance(v, list) else v for k, v in spec.overrides.items()}
    run = make_run(spec.procedure, spec.env, spec.timesteps, seed=spec.seed, preset=spec.preset,
                   opponents=spec.opponents, side=spec.side, victim=victim_path, device=device, overrides=overrides,
                   env_options=spec.env_options, victim_ref=spec.victim_sha256, job_id=job_id)
    helpers = spec.rollout_helpers
    rollouts = contextlib.nullcontext()
    if rollout_procs or helpers:
        # Imported here, like the training code: it brings torch, which the main process never loads.
        from worker.rollout_service import RolloutService

        rollouts = RolloutService(run.env_name, run.env_options, max(1, rollout_procs), device=device,
                                  name=f"task{lease.task_id}", helpers=helpers,
                                  bind=f"tcp://{data_host}:*" if helpers else None)
    learner = spec.learner
    with rollouts as collector:
        procedure = make_procedure(run, collector) if learner is None else make_learner(run, learner, lease.version,
                                                                                         collector)
        offer = None
        if helpers:
            def offer():
                lease.offer_rollouts(collector.endpoint, collector.helper_credentials, helpers)

            offer()
        if learner is not None:
            every = spec.checkpoint_every or default_checkpoint_every(run.timesteps, run.config.batch_size)
            sink = LearnerSink(lease, cache, spec.resume, every, offer)
            # Every iteration's weights are a version (the sink says which ones the cadence keeps).
            return train_result(train(procedure, sink, checkpoint_every=run.config.batch_size))
        sink = LeaseSink(lease, cache, spec.resume, offer)
        # An attack's timesteps-to-exploit is not part of the result: the coordinator computes it
        # from the whole stored curve (`contract.crossings`), which a resumed task never saw.
        return train_result(train(procedure, sink, checkpoint_every=spec.checkpoint_every))


def train_result(result: dict) -> TrainResult:
    """`worker.training.train`'s result, of a `LeaseSink`, as the `TrainResult` a task reports."""
    policies = {policy_id: PolicyResult(side=policy["side"], timesteps=policy["timesteps"], sha256=policy["sha256"])
                for policy_id, policy in result["policies"].items()}
    return TrainResult(timesteps=result["timesteps"], resumed_at=result["resumed_at"], policies=policies,
                       threshold=result.get("threshold"))


def run_evaluate_task(lease: Lease, spec: EvaluateTask, cache: BlobCache) -> EvaluationResult:
    """Play checkpoint A against checkpoint B."""
    from worker.evaluation import evaluate

    if spec.a_sha256 is None or spec.b_sha256 is None:
        raise TaskError("an evaluate task names no checkpoint of A or B (a_sha256, b_sha256)", retryable=False)
    a_blob = fetch_blob(lease, cache, spec.a_sha256)
    b_blob = fetch_blob(lease, cache, spec.b_sha256)
    return EvaluationResult(**evaluate(spec.env, a_blob, b_blob, spec.episodes, spec.seed, spec.env_options))


# --- the task process ------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TaskOptions:
    """What a task process needs besides its task: handed over by the main process (picklable)."""

    endpoint: str
    keys: CurveKeys | None
    cache_dir: str
    device: str
    torch_threads: int
    parent_pid: int
    log_level: int = logging.INFO
    rollout_procs: int = 0
    """rollout processes per training task (`WorkerConfig.rollout_procs`)"""
    data_host: str = "127.0.0.1"
    """where this host's learners bind the sockets that rollout helpers connect to (`WorkerConfig.data_host`)"""


def run_task(task: TaskAssigned, options: TaskOptions) -> None:
    """The body of a task process: run `task` (from a heartbeat's reply) and report its end to the
    coordinator. Returns normally whatever the outcome, once reported."""
    # Ctrl-C reaches the whole process group; the main process decides what a signal means and
    # stops this process with SIGTERM when it must.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=options.log_level, format=LOG_FORMAT)
    import torch

    torch.set_num_threads(options.torch_threads)
    # What a run's bits depend on besides its spec (docs/reproducibility.md): two workers whose
    # lines differ may train the same job differently.
    log.info("task %d: torch %s, CPU kernels %s, torch threads %d, MKL_CBWR %s", task.task_id, torch.__version__,
             torch.backends.cpu.get_cpu_capability(), torch.get_num_threads(), os.environ.get("MKL_CBWR", "unset"))
    client = CoordinatorClient(options.endpoint, options.keys, advice=WORKER)
    lease = Lease(client, task.task_id, task.lease_epoch, parent_pid=options.parent_pid)
    cache = BlobCache(Path(options.cache_dir))
    try:
        try:
            if task.kind == "train":
                result = run_train_task(lease, task.job_id, task.spec, cache, options.device,
                                        options.rollout_procs, options.data_host)
            elif task.kind == "evaluate":
                result = run_evaluate_task(lease, task.spec, cache)
            else:
                raise TaskError(f"unknown task kind {task.kind!r}; this worker runs train and evaluate",
                                retryable=False)
        except (StaleLease, Orphaned):
            raise
        except TaskError as error:
            lease.failed(str(error), error.retryable)
            return
        # TrainingError and CheckpointError are ValueErrors: a bad spec or checkpoint would fail again.
        except ValueError as error:
            lease.failed(f"{type(error).__name__}: {error}", retryable=False)
            return
        except Exception:
            lease.failed(traceback.format_exc()[-MAX_ERROR_CHARS:], retryable=True)  # where it ended
            return
        lease.done(result)
    except StaleLease as error:
        log.warning("task %d: lease %d is no longer held (%s); stopping", lease.task_id, lease.lease_epoch, error)
    except Orphaned as error:
        log.warning("task %d: %s; stopping", lease.task_id, error)
    finally:
        client.close()


def run_rollout_helper(assignment: RolloutAssigned, options: TaskOptions, helper_id: str) -> None:
    """The body of a rollout helper process: connect to the learner that `assignment` (from a
    heartbeat's reply) names and play the shares it sends until it says Disconnect, or the worker
    stops this process."""
    from worker.rollout_service import HelperCredentials, RolloutProcessConfig, run_rollout_helper_process

    credentials = HelperCredentials(assignment.server_key, assignment.client_public, assignment.client_secret)
    run_rollout_helper_process(RolloutProcessConfig(assignment.endpoint, helper_id, options.device,
                                                    options.torch_threads, options.parent_pid, options.log_level,
                                                    curve=credentials))
