"""`pbrl`: the user's command line.

`pbrl train|envs|quickstart` run the library in this process; `pbrl submit|jobs|show|cancel|wait|query`
talk to a coordinator (`--host`, default $PBRL_HOST) through `contract.client`; `pbrl report`
reads the database itself (`pbrl.report`). Nothing here needs torch: `train` and `render`
(which fetches checkpoints through the client) import the library lazily, and `submit` only
assembles a spec from --file and the flags and sends it; the coordinator checks it
(`contract.jobs.validate_spec`, against the env registry and the PPO presets) and refuses a
bad one naming each field, which is printed (exit 2). So `coordinator serve` and every client
command but `train` and `render` run where torch is not installed.

Every connection is CURVE (`coordinator serve --keys DIR`; clients `--server-key` and
`--client-key`, from `coordinator keys`) unless both ends say `--insecure`, which is plaintext on
loopback only: the coordinator refuses to serve it elsewhere, and the clients to send it.

Exit codes (`EXIT_*`): 0 success; 1 a refusal or a runtime error (a job that failed, for `pbrl
wait`; a refused key; a message the key's permission does not allow: `forbidden`, shown with the
permission that does); 2 bad usage (argparse's convention; also an invalid job spec or SQL, missing
keys, a job that does not exist); 3 the coordinator could not be asked (no answer, or it stayed
busy): asking again later may work; 4 `pbrl wait --timeout` ran out while the job was still running.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time


from contract import jobs
from contract.client import (
    CLIENT_KEY_ENV,
    DEFAULT_HOST,
    HOST_ENV,
    INSECURE_ENV,
    REQUEST_TIMEOUT_S,
    SERVER_KEY_ENV,
    USER,
    CoordinatorClient,
    CoordinatorUnavailable,
    HandshakeRefused,
    NoReply,
    coordinator_address,
)
from contract.protocol import (
    Cancel, Cancelled, CheckpointData, CheckpointRequest, CurveKeys, Error, ErrorCode, Query, QueryResult, Submit,
    Submitted, is_loopback_endpoint,
)
from contract.refs import FORMS as REF_FORMS
from contract.refs import parse_ref
from coordinator.cli import format_table
from coordinator.models import TERMINAL_JOB_STATES
from pbrl.progress import JobBars, job_details, job_rows


def build_pbrl_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pbrl",
        description="Train self-play and PBRL victims, attack them with adversarial policies, measure exploitability.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    train = commands.add_parser(
        "train",
        help="run one procedure in this process (no coordinator): the local debugging mode",
        description="Run self-play, PBRL or an attack in this one process, writing checkpoints and metrics.jsonl to --out.",
    )
    train.add_argument("kind", choices=jobs.TRAINING_KINDS, help="the procedure to run")
    train.add_argument("--env", required=True, help="environment name (see `pbrl envs`)")
    train.add_argument("--timesteps", type=int, required=True, help="env steps for the trained policy (PBRL: the protagonist's)")
    train.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    train.add_argument("--preset", default=jobs.DEFAULT_PRESET,
                       help=f"PPO settings: {' or '.join(jobs.PRESETS)} (default: {jobs.DEFAULT_PRESET})")
    train.add_argument("--opponents", type=int, default=None, help="pbrl: population size n")
    train.add_argument("--side", default=None, help="pbrl/attack: the trained side, an agent name or aggressor/defender")
    train.add_argument("--victim", default=None, help="attack: path of the victim's checkpoint (.safetensors)")
    train.add_argument("--out", required=True, help="directory for checkpoints and metrics.jsonl")
    train.add_argument("--device", choices=["cpu", "cuda"], default="cpu", help="where rollouts and learning run")
    train.add_argument("--checkpoint-every", type=int, default=None, help="timesteps between checkpoints (default: 10 per run)")
    train.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="overrides",
                       help="override a PPO setting of the preset, e.g. --set learning_rate=3e-4 (repeatable)")
    train.add_argument("--env-option", action="append", default=[], metavar="OPTION=VALUE", dest="env_options",
                       help="an environment option, e.g. --env-option reward_mode=cumulative (repeatable)")
    train.add_argument("--no-progress", action="store_true", help="no progress bar")
    train.set_defaults(func=_train)

    envs_cmd = commands.add_parser("envs", help="list the registered environments")
    envs_cmd.set_defaults(func=_list_envs)

    quickstart = commands.add_parser(
        "quickstart", help="the paper's experiment in miniature, through a local coordinator and worker",
        description="Start a coordinator and a worker on this machine, train self-play and PBRL-2 victims on "
                    "simple_push_comm50 (2 seeds each), attack each with 2 adversary seeds, print the "
                    "exploitability table and write the report. Re-running resumes.")
    quickstart.add_argument("--out", default="runs/quickstart",
                            help="database, store, logs and report (default: runs/quickstart)")
    quickstart.add_argument("--procs", type=int, default=None,
                            help="tasks run at once (default: one per core, at most 2)")
    quickstart.add_argument("--no-progress", action="store_true", help="no progress bars")
    quickstart.set_defaults(func=_quickstart)

    _add_client_commands(commands)
    return parser


def parse_assignments(items: list[str], flag: str) -> dict:
    """`["learning_rate=3e-4", "hidden_sizes=[64, 64]"]` -> {"learning_rate": 3e-4, ...}; values are
    JSON (numbers, booleans, lists), anything else is taken as a string."""
    overrides = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"{flag} takes NAME=VALUE, got {item!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        overrides[key.strip()] = value
    return overrides


def _train(args: argparse.Namespace) -> int:
    # Lazy: the coordinator and the other subcommands must not need torch.
    from worker.procedures import TrainingError
    from worker.training import InvalidSpec, train_local

    try:
        overrides = parse_assignments(args.overrides, "--set")
        env_options = parse_assignments(args.env_options, "--env-option")
    except ValueError as error:
        print(f"pbrl train: {error}", file=sys.stderr)
        return 2
    try:
        summary = train_local(
            kind=args.kind,
            env_name=args.env,
            timesteps=args.timesteps,
            seed=args.seed,
            preset=args.preset,
            opponents=args.opponents,
            side=args.side,
            victim=args.victim,
            out_dir=args.out,
            device=args.device,
            checkpoint_every=args.checkpoint_every,
            progress=not args.no_progress,
            overrides=overrides,
            env_options=env_options,
        )
    except InvalidSpec as error:
        print(f"pbrl train: {invalid_spec(error.errors)}", file=sys.stderr)
        return 2
    except TrainingError as error:
        print(f"pbrl train: {error}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    return 0


def _quickstart(args: argparse.Namespace) -> int:
    from pbrl.quickstart import QuickstartError, run_quickstart

    try:
        run_quickstart(args.out, progress=not args.no_progress, procs=args.procs)
    except QuickstartError as error:
        print(f"pbrl quickstart: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"\npbrl quickstart: stopped; run it again to resume from {args.out}", file=sys.stderr)
        return 130
    return 0


def _list_envs(args: argparse.Namespace) -> int:
    import envs

    for name in envs.names():
        print(f"{name:24s} {envs.spec(name).description}")
    return 0


# --- pbrl: the coordinator's clients ------------------------------------------------------------
# These talk to `coordinator serve` through `contract.client`; listing and waiting are Query
# requests on the documented views, so the CLI needs no message of its own for them.



def _add_client_commands(commands) -> None:
    host = argparse.ArgumentParser(add_help=False)
    host.add_argument("--host", default=None,
                      help=f"the coordinator: HOST, HOST:PORT or tcp://HOST:PORT (default: ${HOST_ENV}, "
                           f"else {DEFAULT_HOST})")
    host.add_argument("--timeout-request", type=float, default=REQUEST_TIMEOUT_S, dest="request_timeout",
                      metavar="S", help=f"seconds to wait for each reply (default: {REQUEST_TIMEOUT_S:g})")
    host.add_argument("--server-key", default=os.environ.get(SERVER_KEY_ENV), metavar="FILE",
                      help=f"the coordinator's public key, its server.key [env: {SERVER_KEY_ENV}]")
    host.add_argument("--client-key", default=os.environ.get(CLIENT_KEY_ENV), metavar="FILE",
                      help=f"this client's secret key, a NAME.key_secret from `coordinator keys add-client NAME` "
                           f"[env: {CLIENT_KEY_ENV}]")
    host.add_argument("--insecure", action="store_true",
                      default=os.environ.get(INSECURE_ENV, "").lower() in ("1", "true", "yes"),
                      help=f"plaintext, no keys: only to a coordinator on loopback [env: {INSECURE_ENV}]")

    submit = commands.add_parser(
        "submit", parents=[host], help="submit a job to a coordinator",
        description="Submit a job. Fields come from --file (TOML, see experiments/) and the flags, the flags "
                    "winning. The new job's id is printed alone on the last line.")
    submit.add_argument("kind", choices=jobs.KINDS)
    submit.add_argument("--file", help="a TOML job file (its `kind`, if any, must match)")
    submit.add_argument("--env", help="environment name (see `pbrl envs`); attack: default, the victim's")
    submit.add_argument("--timesteps", type=int, help="env steps of the trained policy (PBRL: the protagonist's)")
    submit.add_argument("--seed", type=int, help="run seed (default: 0)")
    submit.add_argument("--preset", help=f"PPO settings: {' or '.join(jobs.PRESETS)} (default: {jobs.DEFAULT_PRESET})")
    submit.add_argument("--name", help="a label for people")
    submit.add_argument("--opponents", type=int, help="pbrl: population size n")
    submit.add_argument("--side", help="pbrl: the protagonist's seat; attack: the adversary's seat")
    submit.add_argument("--victim", help="attack: JOB:SLOT (e.g. 12:protagonist) or a checkpoint sha256")
    submit.add_argument("--a", nargs="+", action="extend", metavar="REF",
                        help="evaluate: checkpoint A, JOB:SLOT or sha256; crossplay: the A's, one or more")
    submit.add_argument("--b", nargs="+", action="extend", metavar="REF",
                        help="evaluate: checkpoint B; crossplay: the B's, each played by every A")
    submit.add_argument("--episodes", type=int,
                        help=f"evaluate, crossplay: episodes to play (per pair; default: {jobs.DEFAULT_EPISODES})")
    submit.add_argument("--checkpoint-every", type=int, dest="checkpoint_every",
                        help="timesteps between checkpoints (default: the worker's)")
    submit.add_argument("--rollout-helpers", type=int, dest="rollout_helpers",
                        help="training: rollout helpers to place on other workers, each playing a share of "
                             "every rollout (default: 0)")
    submit.add_argument("--placement", choices=jobs.PLACEMENTS,
                        help="pbrl, two-policy selfplay: 'one' task runs every policy in one worker process; "
                             "'spread' gives each policy a learner task of its own, on any worker, the coordinator "
                             f"driving the phases (needs a free process per policy; default: {jobs.DEFAULT_PLACEMENT})")
    submit.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="overrides",
                        help="override a PPO setting of the preset (repeatable)")
    submit.add_argument("--env-option", action="append", default=[], metavar="OPTION=VALUE", dest="env_options",
                        help="an environment option (repeatable)")
    submit.set_defaults(func=_submit)

    jobs_cmd = commands.add_parser("jobs", parents=[host], help="list jobs and their progress")
    jobs_cmd.add_argument("job_ids", nargs="*", type=int, metavar="JOB", help="only these jobs (default: all)")
    jobs_cmd.add_argument("--watch", action="store_true", help="progress bars (timesteps, steps/s, ETA) per job, polled every --interval seconds, until "
                               "the jobs end; then the listing")
    jobs_cmd.add_argument("--interval", type=float, default=2.0, help="seconds between redraws (default: 2)")
    jobs_cmd.add_argument("--format", choices=["table", "json"], default="table")
    jobs_cmd.set_defaults(func=_jobs)

    show = commands.add_parser("show", parents=[host], help="show one job: spec, policies, tasks, results")
    show.add_argument("job_id", type=int, metavar="JOB")
    show.add_argument("--format", choices=["text", "json"], default="text")
    show.set_defaults(func=_show)

    cancel = commands.add_parser("cancel", parents=[host], help="cancel a job (an experiment: with its children)")
    cancel.add_argument("job_id", type=int, metavar="JOB")
    cancel.set_defaults(func=_cancel)

    wait = commands.add_parser(
        "wait", parents=[host], help="wait for a job to end; exit 0 only if it succeeded",
        description="Wait for a job to end, through coordinator restarts. Exit 0: it succeeded; 1: it failed or "
                    "was cancelled; 2: no such job; 3: the coordinator could not be asked until --timeout ran "
                    "out; 4: --timeout ran out while the job ran.")
    wait.add_argument("job_id", type=int, metavar="JOB")
    wait.add_argument("--timeout", type=float, default=None, help="give up after S seconds (exit 4, or 3)")
    wait.add_argument("--interval", type=float, default=1.0, help="seconds between polls (default: 1)")
    wait.set_defaults(func=_wait)

    query = commands.add_parser("query", parents=[host], help="run read-only SQL on the results",
                                description="Run one SELECT on the coordinator's database (views: learning_curves, "
                                            "exploitability, job_progress, crossplay; schema: "
                                            "coordinator/models.py).")
    query.add_argument("sql")
    query.add_argument("--format", choices=["table", "csv", "json"], default="table")
    query.set_defaults(func=_query)

    render = commands.add_parser(
        "render", parents=[host], help="play checkpoint A against B and write the episodes as a video",
        description="Play A (on the seat it was trained on) against B (the other seat), sampling as in "
                    "training, and write every step as a .gif or .mp4. A REF is a checkpoint file, "
                    "JOB:SLOT (the policy's latest checkpoint) or a checkpoint's SHA-256; the last two are "
                    "fetched from the coordinator (--host, with any client key, or --insecure on loopback).")
    render.add_argument("--env", required=True, help="environment name (see `pbrl envs`)")
    render.add_argument("--a", required=True, metavar="REF", help="checkpoint A: a file, JOB:SLOT or sha256")
    render.add_argument("--b", required=True, metavar="REF", help="checkpoint B: a file, JOB:SLOT or sha256")
    render.add_argument("--episodes", type=int, default=1, help="episodes to play (default: 1)")
    render.add_argument("--seed", type=int, default=0, help="random seed of the actions and the env (default: 0)")
    render.add_argument("--max-steps", type=int, default=None, dest="max_steps",
                        help="cut each episode after this many steps (default: play it to its end)")
    render.add_argument("--fps", type=float, default=10.0, help="frames per second of the video (default: 10)")
    render.add_argument("--env-option", action="append", default=[], metavar="OPTION=VALUE", dest="env_options",
                        help="an environment option, e.g. --env-option horizon=200 (repeatable)")
    render.add_argument("--out", required=True, metavar="FILE", help="the video to write: FILE.gif or FILE.mp4")
    render.set_defaults(func=_render)

    # Not clients: the report and the dashboard read the database themselves, so they also work with
    # no coordinator running.
    database = argparse.ArgumentParser(add_help=False)
    database.add_argument("--db", default="pbrl.db",
                          help="SQLAlchemy database URL or SQLite file path (default: pbrl.db)")
    report = commands.add_parser(
        "report", parents=[database], help="draw the paper's figures and a summary page from the database",
        description="Draw the adversaries' training curves, timesteps-to-exploit and the victims' training "
                    "curves (PNG) and a summary page (summary.md) from the database alone. Prints the paths "
                    "written. Exit 1 when there is nothing to report, 2 for an unknown experiment.")
    report.add_argument("--experiment", metavar="NAME",
                        help="report this experiment only, by name or job id (default: every attack)")
    report.add_argument("--out", metavar="DIR", help='output directory (default: reports/NAME, or reports/all)')
    report.add_argument("--store", metavar="DIR",
                        help="the coordinator's checkpoint store (its `coordinator serve --store`): also play and "
                             "embed one episode per victim group, the victim against its strongest adversary "
                             "(needs torch)")
    report.set_defaults(func=_report)

    dashboard = commands.add_parser(
        "dashboard", parents=[database], help="a read-only web dashboard over the database: jobs, curves, experiments, workers",
        description="Serve live pages of the jobs, each job's learning curves, checkpoints and leases, each "
                    "experiment's exploitability and figures, and the workers, read from the database alone "
                    "(nothing is written; no coordinator needs to run). Loopback only unless --token is given; "
                    "from another machine, tunnel: ssh -L 8765:127.0.0.1:8765 HOST.")
    dashboard.add_argument("--bind", metavar="HOST:PORT",
                           help="address to serve (default: 127.0.0.1:8765); another than loopback needs --token")
    dashboard.add_argument("--token",
                           help="required of every request (header 'Authorization: Bearer T', or ?token=T once "
                                "in a browser) [env: PBRL_DASHBOARD_TOKEN]")
    dashboard.add_argument("--store", metavar="DIR",
                           help="the coordinator's checkpoint store (its `coordinator serve --store`): also show "
                                "each experiment's episode per victim group, as `pbrl report --store` draws it "
                                "(needs torch)")
    dashboard.set_defaults(func=_dashboard)


def _report(args: argparse.Namespace) -> int:
    # Lazy: numpy, and matplotlib and scipy once drawing, are this command's alone.
    from pbrl import report

    out_dir = args.out or f"reports/{args.experiment or 'all'}"
    try:
        engine = report.open_database(args.db)
    except report.ReportError as error:
        print(f"pbrl report: {error}", file=sys.stderr)
        return 1
    try:
        summary = report.write_report(engine, out_dir, args.experiment, store=args.store,
                                      on_note=lambda note: print(f"pbrl report: {note}", file=sys.stderr))
    except report.ReportError as error:
        print(f"pbrl report: {error}", file=sys.stderr)
        return 2 if isinstance(error, report.UnknownExperiment) else 1
    finally:
        engine.dispose()
    for name in report.REPORT_FILES:
        print(summary.parent / name)
    for episode in sorted(summary.parent.glob(f"{report.EPISODE_PREFIX}*.gif")) if args.store else ():
        print(episode)
    return 0


def _dashboard(args: argparse.Namespace) -> int:
    # Lazy: the web server and the report's numerics are this command's alone.
    from pbrl import dashboard, report

    token = args.token or os.environ.get(dashboard.TOKEN_ENV) or None
    try:
        host, port = dashboard.parse_bind(args.bind) if args.bind else (dashboard.DEFAULT_HOST, dashboard.DEFAULT_PORT)
        dashboard.check_token(host, token)
        sock = dashboard.bind(host, port)
    except dashboard.DashboardError as error:
        print(f"pbrl dashboard: {error}", file=sys.stderr)
        return 2
    try:
        reader = dashboard.Reader(report.open_database(args.db), store=args.store)
    except report.ReportError as error:
        sock.close()
        print(f"pbrl dashboard: {error}", file=sys.stderr)
        return 1
    app = dashboard.create_app(reader, token=token,
                               allowed_hosts=dashboard.loopback_hosts(host) if dashboard.is_loopback(host) else None)
    print(f"pbrl dashboard: serving {dashboard.url_of(sock)} (read-only, from {args.db}"
          + ("; open it once with ?token=TOKEN" if token else "") + "); Ctrl-C stops", flush=True)
    try:
        dashboard.serve(app, sock)
    finally:
        reader.close()
    return 0


class _Failure(Exception):
    """Ends a client command with a message and an exit code (1 runtime error, 2 bad usage)."""

    def __init__(self, message: str, code: int = 1):
        super().__init__(message)
        self.code = code


def terminal_safe(text: str) -> str:
    """`text` with its control characters escaped (a newline kept): what a worker reported (an
    error, say) cannot move the cursor, recolour or clear the terminal of whoever reads it."""
    return "".join(c if c.isprintable() or c == "\n" else repr(c)[1:-1] for c in text)


def terminal_safe_print(text: str) -> None:
    print(terminal_safe(text))


EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_UNREACHABLE, EXIT_TIMEOUT = range(5)
"""the exit codes of the `pbrl` commands (module docstring)"""


def _client_command(func):
    """Run a client command with a connection, turning failures into messages and exit codes."""

    def run(args: argparse.Namespace) -> int:
        try:
            address = coordinator_address(args.host)
            with CoordinatorClient(address, _client_keys(args, address), advice=USER) as client:
                return func(args, lambda msg: client.request(msg, args.request_timeout))
        except ValueError as error:  # a bad --host
            print(f"pbrl {args.command}: {error}", file=sys.stderr)
            return EXIT_USAGE
        except HandshakeRefused as error:  # a key the coordinator refuses: asking again will not help
            print(f"pbrl {args.command}: {error}", file=sys.stderr)
            return EXIT_FAILED
        except CoordinatorUnavailable as error:
            print(f"pbrl {args.command}: {error}", file=sys.stderr)
            return EXIT_UNREACHABLE
        except _Failure as failure:
            print(f"pbrl {args.command}: {failure}", file=sys.stderr)
            return failure.code

    return run


def _client_keys(args: argparse.Namespace, address: str) -> CurveKeys | None:
    """The CURVE keys that the flags (or their environment variables) name; None for --insecure."""
    if args.insecure:
        if not is_loopback_endpoint(address):
            raise _Failure(f"--insecure is plaintext, which a coordinator serves on loopback only, not at {address}: "
                           "give --server-key and --client-key", 2)
        return None
    if not (args.server_key and args.client_key):
        raise _Failure(f"give --server-key and --client-key (or ${SERVER_KEY_ENV} and ${CLIENT_KEY_ENV}) for CURVE, "
                       "or --insecure for a coordinator on loopback", 2)
    try:
        return CurveKeys.load(args.server_key, args.client_key)
    except (OSError, ValueError) as error:
        raise _Failure(f"cannot read the keys: {error}") from None


def _answer(reply, answer: type):
    """`reply` if it is an `answer`; an `Error` ends the command (bad_query, invalid_spec and
    not_found are the user's: exit 2), and so does a reply of another type."""
    if isinstance(reply, answer):
        return reply
    if isinstance(reply, Error):
        usage = reply.code in (ErrorCode.BAD_QUERY, ErrorCode.INVALID_SPEC, ErrorCode.NOT_FOUND)
        raise _Failure(f"{reply.code}: {reply.message}", 2 if usage else 1)
    raise _Failure(f"the coordinator answered with a {type(reply).__name__}, not a {answer.__name__}")


QUERY_BUSY_RETRIES = 20
"""how often a command asks again when the coordinator answers a Query with Error busy (too many
queries at once), waiting a little longer each time (about 15 s in all)"""


def _query_result(request, sql: str) -> QueryResult:
    for attempt in range(QUERY_BUSY_RETRIES):
        reply = request(Query(sql))
        if not (isinstance(reply, Error) and reply.code == ErrorCode.BUSY):
            break
        time.sleep(min(0.05 * 2**attempt, 1.0))
    else:
        raise _Failure(f"the coordinator stayed busy ({reply.message}); ask again later", EXIT_UNREACHABLE)
    return _answer(reply, QueryResult)


def _rows(request, sql: str) -> list[dict]:
    """The rows of a query as dicts; bad_query is a bug of ours or a user's SQL: exit 2."""
    result = _query_result(request, sql)
    return [dict(zip(result.columns, row)) for row in result.rows]


# --- submit ---


def _load_toml(path: str) -> dict:
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # Python 3.10: the same parser as the `tomli` package
        import tomli as tomllib
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except OSError as error:
        raise _Failure(f"cannot read {path}: {error.strerror}", 2) from None
    except tomllib.TOMLDecodeError as error:
        raise _Failure(f"{path} is not valid TOML: {error}", 2) from None


def _submit_spec(args: argparse.Namespace) -> dict:
    """The job spec from --file and the flags, the flags winning; the coordinator checks it."""
    spec = _load_toml(args.file) if args.file else {}
    if spec.setdefault("kind", args.kind) != args.kind:
        raise _Failure(f"kind: {args.file} describes a {spec['kind']!r} job, not {args.kind!r}", 2)
    for field in ("env", "timesteps", "seed", "preset", "name", "opponents", "side", "victim", "a", "b",
                  "episodes", "checkpoint_every", "rollout_helpers", "placement"):
        if getattr(args, field) is not None:
            spec[field] = getattr(args, field)
    for field in ("a", "b"):  # one REF given is sent as one (evaluate takes one, crossplay one or a list)
        if getattr(args, field) is not None and len(spec[field]) == 1:
            spec[field] = spec[field][0]
    try:
        for field, flag in (("overrides", "--set"), ("env_options", "--env-option")):
            given = parse_assignments(getattr(args, field), flag)
            if given:
                spec[field] = {**spec.get(field, {}), **{k: list(v) if isinstance(v, tuple) else v
                                                         for k, v in given.items()}}
    except ValueError as error:
        raise _Failure(str(error), 2) from None
    return spec


def invalid_spec(errors: list[str]) -> _Failure:
    """The failure of a refused job spec, every error on its own line: `pbrl submit` and `pbrl train` alike."""
    return _Failure("invalid job spec:\n  " + "\n  ".join(errors), 2)


@_client_command
def _submit(args: argparse.Namespace, request) -> int:
    spec = _submit_spec(args)
    reply = request(Submit(spec))
    if isinstance(reply, Error):
        if reply.code == ErrorCode.INVALID_SPEC:
            raise invalid_spec(reply.errors or [reply.message])
    reply = _answer(reply, Submitted)
    job_id, children = reply.job_id, reply.children
    if children:
        print(f"experiment {job_id}: {len(children)} jobs ({children[0]}..{children[-1]})")
    print(job_id)
    return 0


# --- jobs, show, wait ---

def _job_rows(request, job_ids: list[int]) -> list[dict]:
    return job_rows(lambda sql: _rows(request, sql), job_ids)


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    seconds = int(seconds)
    return f"{seconds // 3600}h{seconds // 60 % 60:02d}m" if seconds >= 3600 else f"{seconds // 60}m{seconds % 60:02d}s"


def _jobs_table(rows: list[dict]) -> str:
    spread = any(row["learners"] for row in rows)  # the SPREAD column only where a spread job is listed
    table = [["ID", "KIND", "NAME", "STATE", "TIMESTEPS", "STEPS/S", "ETA"] + ["SPREAD"] * spread]
    for row in rows:
        total = row["timesteps_total"]
        progress = f"{row['timesteps_done']:,}/{total:,} ({row['timesteps_done'] / total:.0%})" if total else "-"
        if row.get("pairs_total"):  # a crossplay: its pairs played, in that column
            progress = f"{row['pairs_done']:,}/{row['pairs_total']:,} pairs"
        table.append([str(row["job_id"]), row["kind"], row["name"] or "", row["state"], progress,
                      f"{row['steps_per_s']:,.0f}" if row["steps_per_s"] else "-", _duration(row["eta_s"])]
                     + [_spread_cell(row)] * spread)
    return format_table(table)


def _spread_cell(row: dict) -> str:
    """A spread job's learners and phase, short ("81 learners, it 12 ph 1, 1 stale"); "-" for others."""
    if not row["learners"]:
        return "-"
    phase, cell = row["phase"], f"{row['learners']} learners"
    if phase is not None:  # a running job's
        cell += ", starting" if phase["iteration"] is None else f", it {phase['iteration']}"
        cell += f" ph {phase['phase']}" if phase["phase"] else ""
        cell += f", {len(phase['stale'])} stale" if phase["stale"] else ""
    return cell


@_client_command
def _jobs(args: argparse.Namespace, request) -> int:
    if args.watch:
        _watch_jobs(args, request, bars=args.format == "table")
    rows = _job_rows(request, args.job_ids)
    if args.format == "json":
        print(json.dumps(rows, indent=2))
    else:
        print(_jobs_table(rows) if rows else "no jobs")
    return 0


def _watch_jobs(args: argparse.Namespace, request, bars: bool) -> None:
    """Until every listed job has ended, with a progress bar per job if `bars` (the listing follows)."""
    bars = JobBars(file=sys.stdout, disable=not bars)
    try:
        while True:
            rows = _job_rows(request, args.job_ids)
            bars.update(rows)
            if all(row["state"] in TERMINAL_JOB_STATES for row in rows):
                return
            time.sleep(args.interval)
    finally:
        bars.close()


@_client_command
def _show(args: argparse.Namespace, request) -> int:
    job_id = int(args.job_id)
    out = terminal_safe_print  # errors, names and workers come from other clients
    details = job_details(lambda sql: _rows(request, sql), job_id)
    if details is None:
        raise _Failure(f"job {job_id} does not exist", 2)
    if args.format == "json":
        out(json.dumps(details, indent=2))
        return 0
    job = details["job"]
    out(f"job {job_id}: {job['kind']} {job['name'] or ''}".rstrip())
    out(f"  state        {job['state']}" + (f" ({job['error']})" if job["error"] else ""))
    if job["timesteps_total"]:
        out(f"  timesteps    {job['timesteps_done']:,} / {job['timesteps_total']:,}")
    for key in ("depends_on", "children"):
        if details[key]:
            out(f"  {key:<12} {', '.join(map(str, details[key]))}")
    out(f"  spec         {json.dumps({k: v for k, v in job['spec'].items() if k not in ('game', 'refs')})}")
    for policy in details["policies"]:
        out(f"  policy {policy['id']}: {policy['side']}, seed {policy['seed']}, {policy['timesteps']:,} timesteps, "
              f"checkpoint {policy['latest_checkpoint'] or '-'}")
    tasks = details["tasks"]
    if details["learners"]:  # a spread job: a task per policy, in the learners table (those with an error below)
        out(f"  phase        {details['phase']['text']}")
        out("  learners")
        out(_learners_table(details))
        tasks = [task for task in tasks if task["last_error"]]
    if job["kind"] == "crossplay":  # a task per pair, up to thousands: their count, and those with an error
        states = {state: sum(task["state"] == state for task in tasks) for state in dict.fromkeys(
            task["state"] for task in tasks)}
        out(f"  pairs        {states.get('succeeded', 0):,} / {len(tasks):,} played ("
              + ", ".join(f"{count:,} {state}" for state, count in states.items()) + ")")
        tasks = [task for task in tasks if task["last_error"]]
    for task in tasks:
        out(f"  task {task['id']} ({task['kind']}): {task['state']}, attempt {task['attempts']}/"
              f"{task['max_attempts']}" + (f", {task['lease_owner']}" if task["lease_owner"] else "")
              + (f"; last error: {task['last_error']}" if task["last_error"] else ""))
    for lease in details["leases"]:
        recorded = (f"iterations {lease['first_iteration']}-{lease['last_iteration']} to {lease['timesteps']:,} "
                    f"timesteps" if lease["first_iteration"] else "no metrics")
        out(f"  lease        task {lease['task_id']} epoch {lease['lease_epoch']}: {recorded}, "
              f"{lease['checkpoints']} checkpoints" + (", resumed" if lease["resumed"] else "")
              + (f", {lease['worker']}" if lease["worker"] else ""))
    for row in details["exploitability"]:
        out(f"  exploitability: threshold {row['threshold']:g}, timesteps to exploit "
              f"{row['timesteps_to_exploit'] if row['timesteps_to_exploit'] is not None else 'never'}")
    for row in details["evaluations"]:
        out(f"  evaluation   A {row['a_ref']} {_mean_return(row, 'a')} vs B {row['b_ref']} {_mean_return(row, 'b')}, "
              f"{row['episodes']:,} episodes")
    return 0


def _learners_table(details: dict) -> str:
    """A spread job's learners, a row each, marking those that the others wait for."""
    phase = details["phase"]
    table = [["SLOT", "TASK", "STATE", "EPOCH", "WORKER", "VERSION", "TIMESTEPS", "NOTE"]]
    for learner in details["learners"]:
        worker = learner["worker"] or "-"
        if learner["worker"] and learner["state"] != "leased":
            worker = f"{worker} (last)"
        mark = ("stale" if learner["slot"] in phase["stale"] else "others wait for it"
                if learner["slot"] in phase["holding"] else "")
        table.append([learner["slot"], str(learner["task_id"]), learner["state"], str(learner["lease_epoch"]), worker,
                      "-" if learner["version"] is None else str(learner["version"]), f"{learner['timesteps']:,}",
                      mark])
    return "\n".join(f"    {line}" for line in format_table(table).splitlines())


def _mean_return(row: dict, side: str) -> str:
    """An evaluations row's mean return of A or B, with its 95% interval where one was recorded."""
    low, high = row[f"{side}_return_ci_low"], row[f"{side}_return_ci_high"]
    return f"{row[f'{side}_return_mean']:.4g}" + ("" if low is None else f" [{low:.4g}, {high:.4g}]")


@_client_command
def _wait(args: argparse.Namespace, request) -> int:
    deadline = None if args.timeout is None else time.monotonic() + args.timeout
    unreachable = False
    while True:
        try:
            found = _rows(request, f"SELECT state, error FROM jobs WHERE id = {int(args.job_id)}")
        except NoReply as error:
            # A coordinator restart is part of normal operation: keep waiting through it.
            if not unreachable:
                print(f"pbrl wait: {error}; retrying", file=sys.stderr)
            unreachable, found = True, None
        if found == []:
            raise _Failure(f"job {args.job_id} does not exist", EXIT_USAGE)
        if found:
            unreachable = False
            state, error = found[0]["state"], found[0]["error"]
            if state in TERMINAL_JOB_STATES:
                terminal_safe_print(f"job {args.job_id} {state}" + (f": {error}" if error else ""))
                return EXIT_OK if state == "succeeded" else EXIT_FAILED
        if deadline is not None and time.monotonic() >= deadline:
            if unreachable:
                raise _Failure(f"no answer from the coordinator about job {args.job_id} before the "
                               f"{args.timeout:g} s timeout", EXIT_UNREACHABLE)
            raise _Failure(f"job {args.job_id} has not ended after {args.timeout:g} s (it is {found[0]['state']})",
                           EXIT_TIMEOUT)
        time.sleep(args.interval)


@_client_command
def _cancel(args: argparse.Namespace, request) -> int:
    reply = request(Cancel(args.job_id))
    if isinstance(reply, Error):
        raise _Failure(f"{reply.message}", 2 if reply.code == ErrorCode.NOT_FOUND else 1)
    reply = _answer(reply, Cancelled)
    if reply.cancelled:
        print(f"job {args.job_id} cancelled")
        return 0
    print(f"job {args.job_id} had already ended ({reply.state}); nothing to cancel")
    return 1


@_client_command
def _query(args: argparse.Namespace, request) -> int:
    reply = _query_result(request, args.sql)
    columns, rows = reply.columns, reply.rows
    if args.format == "json":
        print(json.dumps([dict(zip(columns, row)) for row in rows], indent=2))
    elif args.format == "csv":
        writer = csv.writer(sys.stdout, lineterminator="\n")
        writer.writerow(columns)
        writer.writerows(rows)
    else:
        print(format_table([columns] + [["NULL" if v is None else str(v) for v in row] for row in rows]))
    if reply.truncated:
        print(f"pbrl query: {reply.note}", file=sys.stderr)
    return 0


# --- render ---


def _render(args: argparse.Namespace) -> int:
    try:
        # Lazy: torch, to run the policies, is this command's alone among the client commands.
        from worker.render import check_video_path, play, write_video
    except ImportError as error:
        print(f"pbrl render: running the policies needs torch, which cannot be imported here ({error}); "
              "install pbrl with torch (`make quickstart` does)", file=sys.stderr)
        return 1
    try:
        check_video_path(args.out)
        env_options = parse_assignments(args.env_options, "--env-option")
        blobs = _checkpoint_blobs(args, {"a": args.a, "b": args.b})
        video = play(args.env, blobs["a"], blobs["b"], episodes=args.episodes, seed=args.seed,
                     env_options=env_options, max_steps=args.max_steps)
        path = write_video(video.frames, args.out, fps=args.fps)
    except _Failure as failure:
        print(f"pbrl render: {failure}", file=sys.stderr)
        return failure.code
    except CoordinatorUnavailable as error:
        print(f"pbrl render: {error}", file=sys.stderr)
        return 1
    except ValueError as error:  # a bad request: --host, a checkpoint, the env, the episodes, the file name
        print(f"pbrl render: {error}", file=sys.stderr)
        return 2
    height, width = video.frames[0].shape[:2]
    print(f"{path}: {len(video.episodes)} episodes, {len(video.frames)} frames of {width}x{height} at {args.fps:g} fps")
    for episode in video.episodes:
        print(f"  {episode.steps} steps{' (cut)' if episode.cut else ''}: return A ({video.a_side}) "
              f"{episode.returns['a']:g}, B ({video.b_side}) {episode.returns['b']:g}")
    return 0


def _checkpoint_blobs(args: argparse.Namespace, refs: dict[str, str]) -> dict[str, bytes]:
    """The checkpoint each REF names: a file read here; JOB:SLOT or a hash fetched from the coordinator."""
    from contract.store import sha256_hex

    blobs, remote = {}, {}
    for flag, ref in refs.items():
        if os.path.isfile(ref):
            with open(ref, "rb") as f:
                blobs[flag] = f.read()
            continue
        try:  # a parsed reference is safe inside the quotes of the query below
            remote[flag] = str(parse_ref(ref))
        except ValueError:
            raise _Failure(f"--{flag} {ref!r} is neither a checkpoint file nor a policy reference {REF_FORMS}", 2) \
                from None
    if not remote:
        return blobs
    address = coordinator_address(args.host)
    with CoordinatorClient(address, _client_keys(args, address), advice=USER) as client:
        def request(message):
            return client.request(message, args.request_timeout)

        for flag, ref in remote.items():
            sha256 = ref
            if ":" in ref:  # a policy: its latest checkpoint
                found = _rows(request, f"SELECT latest_checkpoint FROM policies WHERE id = '{ref}'")
                if not found:
                    raise _Failure(f"--{flag}: there is no policy {ref} (see `pbrl show JOB`)", 2)
                sha256 = found[0]["latest_checkpoint"]
                if sha256 is None:
                    raise _Failure(f"--{flag}: policy {ref} has no checkpoint yet", 1)
            data = _answer(request(CheckpointRequest(sha256)), CheckpointData)
            if sha256_hex(data.blob) != sha256:
                raise _Failure(f"--{flag}: checkpoint {sha256} arrived damaged (its bytes hash otherwise); "
                               "run the command again")
            blobs[flag] = bytes(data.blob)
    return blobs


def pbrl_main(argv: list[str] | None = None) -> int:
    args = build_pbrl_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(pbrl_main())
