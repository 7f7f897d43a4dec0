"""Command lines: `coordinator serve|keys` and the `pbrl` client.

Exit codes: 0 success, 1 runtime error, 2 bad usage (argparse's convention).
"""

from __future__ import annotations

import argparse
import json
import sys

NOT_YET = "not yet available in this version of pbrl (the service is being built)"


# --- pbrl ---------------------------------------------------------------------------------------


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
    train.add_argument("kind", choices=["selfplay", "pbrl", "attack"], help="the procedure to run")
    train.add_argument("--env", required=True, help="environment name (see `pbrl envs`)")
    train.add_argument("--timesteps", type=int, required=True, help="env steps for the trained policy (PBRL: the protagonist's)")
    train.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    train.add_argument("--preset", choices=["paper", "fast"], default="paper", help="PPO settings (default: paper)")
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
        "quickstart", help="a miniature of the paper's experiment on this machine (a few minutes on 2 cores)",
        description="Train a self-play and a PBRL-2 victim on simple_push_comm50, attack both, print the "
                    "exploitability table. Re-running resumes.")
    quickstart.add_argument("--out", default="runs/quickstart", help="where the runs go (default: runs/quickstart)")
    quickstart.add_argument("--seed", type=int, default=0)
    quickstart.add_argument("--no-progress", action="store_true", help="no progress bars")
    quickstart.set_defaults(func=_quickstart)

    for name, text in [
        ("submit", "submit a job to a coordinator"),
        ("jobs", "list jobs and their progress"),
        ("show", "show one job"),
        ("cancel", "cancel a job"),
        ("wait", "wait for a job to end"),
        ("query", "run SQL on the results"),
        ("report", "draw the experiment's figures"),
    ]:
        sub = commands.add_parser(name, help=f"{text} ({NOT_YET.split(' (')[0]})")
        sub.add_argument("args", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
        sub.set_defaults(func=_not_yet)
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
        overrides[key.strip()] = tuple(value) if isinstance(value, list) else value
    return overrides


def _train(args: argparse.Namespace) -> int:
    # Lazy: the coordinator and the other subcommands must not need torch.
    from worker.training import TrainingError, train_local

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
    except TrainingError as error:
        print(f"pbrl train: {error}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    return 0


def _quickstart(args: argparse.Namespace) -> int:
    from worker.quickstart import run_quickstart

    run_quickstart(args.out, seed=args.seed, progress=not args.no_progress)
    return 0


def _list_envs(args: argparse.Namespace) -> int:
    import envs

    for name in envs.names():
        print(f"{name:24s} {envs.spec(name).description}")
    return 0


def _not_yet(args: argparse.Namespace) -> int:
    print(f"pbrl {args.command}: {NOT_YET}", file=sys.stderr)
    return 2


def pbrl_main(argv: list[str] | None = None) -> int:
    args = build_pbrl_parser().parse_args(argv)
    return args.func(args)


# --- coordinator --------------------------------------------------------------------------------


def build_coordinator_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="coordinator", description="The pbrl coordinator: job database, scheduler, checkpoint store.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    serve = commands.add_parser("serve", help="run the coordinator")
    serve.add_argument("--db", default="sqlite:///pbrl.db", help="SQLAlchemy database URL (default: sqlite:///pbrl.db)")
    serve.add_argument("--store", default="store", help="checkpoint store directory (default: ./store)")
    serve.add_argument("--bind", default="tcp://127.0.0.1:5555", help="ZeroMQ address to bind (default: tcp://127.0.0.1:5555)")
    keys = commands.add_parser("keys", help="manage CURVE keys")
    keys.add_argument("action", choices=["init", "add-client"])
    keys.add_argument("name", nargs="?")
    return parser


def coordinator_main(argv: list[str] | None = None) -> int:
    args = build_coordinator_parser().parse_args(argv)
    print(f"coordinator {args.command}: {NOT_YET}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(pbrl_main())
