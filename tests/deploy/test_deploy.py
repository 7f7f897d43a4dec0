"""The recipes of deploy/, checked as far as a machine without Docker, Kubernetes or Slurm can.

- deploy/local/pbrl-local.sh runs for real: a coordinator and two workers (real processes,
  ZeroMQ over loopback with CURVE keys, a SQLite file) run tiny self-play jobs, and a Ctrl-C to
  the script's process group, as a terminal sends it, is a warm stop: the job still running
  finishes, and no process of the script outlives it.
- deploy/slurm/pbrl-cluster.sbatch runs with one-node stand-ins for `srun` and `scontrol` too (it
  submits a job, waits for it, and stops everything it started), so that it is checked on machines
  without Slurm; tests/deploy/test_slurm.py submits both Slurm recipes to a real Slurm cluster.
- Manifests and compose files are parsed and their wiring checked: the paths the commands name
  lie on the volumes mounted there, the worker reaches the coordinator's service and port, the
  keys are where the flags say. Every command they run is checked against the real CLI: its
  program is one of our console scripts, its subcommand exists and `--help` lists its flags.
- Shell scripts pass `bash -n` and shellcheck (Debian package `shellcheck`); systemd units parse,
  and pass `systemd-analyze verify` where it exists; the Dockerfile is read, not built.
"""

from __future__ import annotations

import base64
import configparser
import functools
import os
import re
import shlex
import shutil
import signal
import socket
import sqlite3
import subprocess
import threading
from pathlib import Path

import pytest
import yaml
from deploy_helpers import BIN, DEPLOY, JOB_S, REPO, START_S, TINY_SELFPLAY, clean_env, pbrl, submit
from helpers import free_port

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

LOCAL_SCRIPT = DEPLOY / "local" / "pbrl-local.sh"
LOCAL_READY = "pbrl-local: ready."
CLUSTER_SCRIPT = DEPLOY / "slurm" / "pbrl-cluster.sbatch"
SHELL_SCRIPTS = sorted([*DEPLOY.rglob("*.sh"), *DEPLOY.rglob("*.sbatch")])
UNITS = sorted(DEPLOY.glob("systemd/*.service"))
CONSOLE_SCRIPTS = set(tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"])



# --- processes ------------------------------------------------------------------------------------


def descendants(pid: int) -> set[int]:
    """The processes below `pid` now, from /proc."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rpartition(")")[2].split()
        except OSError:  # gone meanwhile
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.add(child)
            todo.append(child)
    return found


def still_running(pids: set[int]) -> set[int]:
    """Those of `pids` that exist and are not zombies."""
    running = set()
    for pid in pids:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]
        except OSError:
            continue
        if state != "Z":
            running.add(pid)
    return running


needs_proc = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux's /proc to follow processes")


class Script:
    """A deploy script run as a real process in a session of its own (so that a signal to its
    process group reaches it as a terminal's Ctrl-C would), its output collected as it comes, and
    every process it ever started remembered, to check that none outlives it."""

    def __init__(self, argv: list[str], env: dict[str, str], cwd: Path, ready_line: str | None = None):
        self.ready_line = ready_line
        self.proc = subprocess.Popen(argv, env=env, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, start_new_session=True)
        self.seen: set[int] = set()
        self._stdout: list[str] = []
        self._stderr: list[str] = []
        self._ready = threading.Event()
        self._readers = [threading.Thread(target=self._read, args=(self.proc.stdout, self._stdout), daemon=True),
                         threading.Thread(target=self._read, args=(self.proc.stderr, self._stderr), daemon=True)]
        for reader in self._readers:
            reader.start()

    def _read(self, stream, lines: list[str]) -> None:
        for line in stream:
            lines.append(line)
            if self.ready_line is not None and line.startswith(self.ready_line):
                self._ready.set()
        self._ready.set()  # the script ended: nobody should wait any longer

    @property
    def output(self) -> str:
        return "".join(self._stdout) + "".join(self._stderr)

    @property
    def stderr(self) -> str:
        return "".join(self._stderr)

    def remember_processes(self) -> None:
        self.seen |= descendants(self.proc.pid)

    def wait_ready(self) -> None:
        assert self._ready.wait(START_S) and self.proc.poll() is None, f"the script did not get ready:\n{self.output}"
        self.remember_processes()

    def wait(self, timeout_s: float) -> int:
        """Its exit status, watching what it starts meanwhile."""
        for _ in range(int(timeout_s / 0.5)):
            self.remember_processes()
            try:
                status = self.proc.wait(timeout=0.5)
                break
            except subprocess.TimeoutExpired:
                continue
        else:
            self.kill()
            raise AssertionError(f"the script did not end within {timeout_s} s:\n{self.output}")
        for reader in self._readers:
            reader.join(timeout=10)  # a leftover holding the pipe open is caught by the caller's check
        return status

    def kill(self) -> None:
        """Last resort of a failed test: nothing of the script may survive it."""
        self.remember_processes()
        for pid in still_running(self.seen | {self.proc.pid}):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        self.proc.wait()


@pytest.fixture
def scripts():
    started: list[Script] = []

    def run(argv: list[str], env: dict[str, str], cwd: Path, ready_line: str | None = None) -> Script:
        script = Script(argv, env, cwd, ready_line)
        started.append(script)
        return script

    yield run
    for script in started:
        if script.proc.poll() is None:
            script.kill()


def task_rows(db: Path, job_id: int) -> list[tuple[str, int]]:
    with sqlite3.connect(db) as con:
        return con.execute("SELECT state, attempts FROM tasks WHERE job_id = ?", (job_id,)).fetchall()


# --- deploy/local ---------------------------------------------------------------------------------


@needs_proc
def test_local_script_runs_jobs_and_a_ctrl_c_lets_the_running_one_finish(tmp_path, scripts):
    port = free_port()
    host = f"127.0.0.1:{port}"
    state = tmp_path / "state"
    script = scripts(["bash", str(LOCAL_SCRIPT), "--workers", "2", "--procs", "1", "--port", str(port),
                      "--dir", str(state)], clean_env(), tmp_path, LOCAL_READY)
    script.wait_ready()
    keys = ["--server-key", str(state / "keys" / "server.key"),
            "--client-key", str(state / "keys" / "clients" / "local.key_secret")]
    env = clean_env()

    # One job per worker, the second twenty times as long: it is still running when the first is done
    # (five times was not always enough with the suite's other tests beside it).
    short_job = submit(host, env, *keys)
    long_job = submit(host, env, *keys, "--timesteps", "8000")
    done = pbrl("wait", str(short_job), "--host", host, *keys, "--timeout", str(JOB_S), env=env)
    assert done.returncode == 0, done.stdout + done.stderr + script.output
    assert task_rows(state / "pbrl.db", long_job) == [("leased", 1)], script.output
    script.remember_processes()  # the long job's task process among them
    os.killpg(script.proc.pid, signal.SIGINT)

    assert script.wait(JOB_S) == 0, script.output
    # A warm stop: the running task completed under its first lease, rather than being handed back.
    assert task_rows(state / "pbrl.db", long_job) == [("succeeded", 1)], script.output
    with sqlite3.connect(state / "pbrl.db") as con:
        workers = {name for (name,) in con.execute("SELECT id FROM workers")}
    assert workers == {"local-1", "local-2"}
    assert not still_running(script.seen), script.output


@needs_proc
def test_local_script_in_plaintext_stops_on_sigterm_and_keeps_its_directory_to_itself(tmp_path, scripts):
    port = free_port()
    script = scripts(["bash", str(LOCAL_SCRIPT), "--insecure", "--port", str(port), "--dir", str(tmp_path / "state")],
                     clean_env(), tmp_path, LOCAL_READY)
    script.wait_ready()
    listing = pbrl("jobs", "--host", f"127.0.0.1:{port}", "--insecure", env=clean_env())
    assert listing.returncode == 0, listing.stderr
    assert not (tmp_path / "state" / "keys").exists()
    if shutil.which("flock"):
        second = subprocess.run(["bash", str(LOCAL_SCRIPT), "--insecure", "--port", str(free_port()),
                                 "--dir", str(tmp_path / "state")], env=clean_env(), capture_output=True, text=True,
                                timeout=30)
        assert second.returncode == 1 and "in use by another run" in second.stderr, second.stderr

    script.proc.send_signal(signal.SIGTERM)
    assert script.wait(START_S) == 0, script.output
    assert not still_running(script.seen), script.output


@needs_proc
def test_local_script_stops_the_workers_when_the_coordinator_cannot_start(tmp_path, scripts):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        script = scripts(["bash", str(LOCAL_SCRIPT), "--insecure", "--workers", "2", "--port", str(port),
                          "--dir", str(tmp_path / "state")], clean_env(), tmp_path)
        assert script.wait(START_S) == 1, script.output
    assert "coordinator exited" in script.stderr
    assert "coordinator.log" in script.stderr  # where to look
    assert not still_running(script.seen), script.output


@pytest.mark.parametrize("args, complaint", [
    (["--workers", "0"], "--workers must be an integer from 1"),
    (["--port", "http"], "--port must be an integer"),
    (["--procs"], "--procs needs a value"),
    (["--worker", "2"], "unknown argument '--worker'"),
])
def test_local_script_refuses_bad_usage(tmp_path, args, complaint):
    done = subprocess.run(["bash", str(LOCAL_SCRIPT), "--dir", str(tmp_path), *args], env=clean_env(),
                          capture_output=True, text=True, timeout=30)
    assert done.returncode == 2
    assert complaint in done.stderr
    assert not (tmp_path / "logs").exists()  # nothing started


# --- deploy/slurm ---------------------------------------------------------------------------------

# One-node stand-ins for the two Slurm commands the allocation script uses.
FAKE_SRUN = """#!/usr/bin/env bash
# srun on one node: drops the step's options but --output (%N: this host) and runs the task once.
set -euo pipefail
output=/dev/stderr
while [[ $1 == --* ]]; do
    case $1 in --output=*) output=${1#--output=}; output=${output//%N/$(hostname)} ;; esac
    shift
done
exec "$@" >>"$output" 2>&1
"""
FAKE_SCONTROL = """#!/usr/bin/env bash
# scontrol show hostnames LIST, for a comma-separated LIST
[[ "$1 $2" == "show hostnames" ]] && tr , '\\n' <<<"$3"
"""


@needs_proc
def test_cluster_sbatch_submits_a_job_waits_for_it_and_stops(tmp_path, scripts):
    fakes = tmp_path / "slurm-bin"
    fakes.mkdir()
    for name, text in (("srun", FAKE_SRUN), ("scontrol", FAKE_SCONTROL)):
        (fakes / name).write_text(text)
        (fakes / name).chmod(0o755)
    state = tmp_path / "state"
    env = clean_env(PBRL_DIR=str(state), PBRL_PORT=str(free_port()), PBRL_BIND="127.0.0.1", SLURM_JOB_ID="4242",
                    SLURM_SUBMIT_DIR=str(tmp_path), SLURM_JOB_NODELIST="127.0.0.1", SLURM_JOB_NUM_NODES="1",
                    SLURM_CPUS_ON_NODE="1", PBRL_CACHE=str(tmp_path / "cache"))
    env["PATH"] = f"{fakes}{os.pathsep}{env['PATH']}"

    script = scripts(["bash", str(CLUSTER_SCRIPT), "submit", *TINY_SELFPLAY], env, tmp_path)
    assert script.wait(START_S + JOB_S) == 0, script.output
    assert not still_running(script.seen), script.output
    with sqlite3.connect(state / "pbrl.db") as con:
        assert con.execute("SELECT id, state FROM jobs").fetchall() == [(1, "succeeded")]
    # What a requeued allocation (the same Slurm job id) waits for instead of submitting again.
    assert (state / "slurm-4242.job").read_text().strip() == "1"
    assert list((state / "logs").glob("worker-4242-*.log"))


# --- shell scripts --------------------------------------------------------------------------------


@pytest.mark.parametrize("script", SHELL_SCRIPTS, ids=lambda p: str(p.relative_to(DEPLOY)))
def test_shell_script_parses_and_is_executable(script):
    done = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert script.read_text().startswith("#!/usr/bin/env bash\n")
    assert "\nset -euo pipefail\n" in script.read_text()
    assert os.access(script, os.X_OK), f"chmod +x {script}"


@pytest.mark.skipif(shutil.which("shellcheck") is None, reason="shellcheck is not installed (Debian: apt-get install shellcheck)")
@pytest.mark.parametrize("script", SHELL_SCRIPTS, ids=lambda p: str(p.relative_to(DEPLOY)))
def test_shell_script_passes_shellcheck(script):
    done = subprocess.run(["shellcheck", "--severity=info", str(script)], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr


# --- commands in manifests and units ------------------------------------------------------------


@functools.cache
def help_text(program: str, subcommand: str) -> str:
    done = subprocess.run([str(BIN / program), subcommand, "--help"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, f"`{program} {subcommand}` does not exist: {done.stderr}"
    return done.stdout


def check_command(argv: list[str]) -> dict[str, str]:
    """That argv runs one of our console scripts' subcommands with flags it has; returns {flag: value}."""
    program = Path(argv[0]).name
    assert program in CONSOLE_SCRIPTS, f"{argv[0]} is not one of our console scripts {sorted(CONSOLE_SCRIPTS)}"
    usage = help_text(program, argv[1])
    flags = {}
    for i, arg in enumerate(argv[2:], start=2):
        if arg.startswith("--"):
            assert re.search(rf"(?<![\w-]){re.escape(arg)}(?![\w-])", usage), f"`{program} {argv[1]}` has no {arg}"
            flags[arg] = argv[i + 1] if i + 1 < len(argv) and not argv[i + 1].startswith("--") else ""
    return flags


def check_environment(program: str, subcommand: str, names) -> None:
    """That every PBRL_* variable named is one `program subcommand --help` says it reads."""
    usage = help_text(program, subcommand)
    for name in names:
        if name.startswith("PBRL_"):
            assert f"[env: {name}]" in usage, f"`{program} {subcommand}` reads no {name}"


def under(path: str, mounts: dict[str, str]) -> str:
    """The name of the mount (mount path -> volume) that holds `path`; fails if none does."""
    for mount_path, volume in mounts.items():
        if path == mount_path or path.startswith(mount_path.rstrip("/") + "/"):
            return volume
    raise AssertionError(f"{path} is on no mounted volume ({mounts})")


def sqlite_path(url: str) -> str:
    assert url.startswith("sqlite:///"), url
    return url[len("sqlite:///"):]


# --- deploy/k8s -----------------------------------------------------------------------------------


def k8s(name: str) -> dict[str, dict]:
    """The documents of deploy/k8s/NAME, by kind."""
    documents = list(yaml.safe_load_all((DEPLOY / "k8s" / name).read_text()))
    return {doc["kind"]: doc for doc in documents}


def expand(args: list[str], env: list[dict]) -> list[str]:
    """Kubernetes' $(VAR) references in args, resolved from the container's plain env values."""
    values = {e["name"]: e["value"] for e in env if "value" in e}
    return [re.sub(r"\$\((\w+)\)", lambda m: values[m.group(1)], arg) for arg in args]


def secret_items(pod_spec: dict, container: dict) -> tuple[str, set[str], dict[str, str]]:
    """(mount path, {projected file paths}, {file path: Secret key}) of the container's Secret volume."""
    volumes = {v["name"]: v for v in pod_spec["volumes"]}
    (mount,) = [m for m in container["volumeMounts"] if "secret" in volumes.get(m["name"], {})]
    items = volumes[mount["name"]]["secret"]["items"]
    assert volumes[mount["name"]]["secret"]["secretName"] == "pbrl-keys"
    return mount["mountPath"], {i["path"] for i in items}, {i["path"]: i["key"] for i in items}


def test_k8s_coordinator_keeps_database_and_store_on_its_claim_and_serves_curve():
    docs = k8s("coordinator.yaml")
    service, statefulset = docs["Service"], docs["StatefulSet"]
    spec = statefulset["spec"]
    assert spec["replicas"] == 1
    assert spec["serviceName"] == service["metadata"]["name"]
    pod = spec["template"]["spec"]
    (container,) = pod["containers"]
    flags = check_command(container["args"])
    claims = {c["metadata"]["name"] for c in spec["volumeClaimTemplates"]}
    mounts = {m["mountPath"]: m["name"] for m in container["volumeMounts"]}
    assert under(sqlite_path(flags["--db"]), mounts) in claims
    assert under(flags["--store"], mounts) in claims

    port = int(flags["--bind"].rpartition(":")[2])
    assert flags["--bind"].startswith("tcp://0.0.0.0:")
    (container_port,) = container["ports"]
    assert container_port["containerPort"] == port
    (service_port,) = service["spec"]["ports"]
    assert service_port["targetPort"] == container_port["name"]
    assert service["spec"]["selector"].items() <= spec["template"]["metadata"]["labels"].items()
    assert spec["selector"]["matchLabels"].items() <= spec["template"]["metadata"]["labels"].items()

    keys_dir, files, _ = secret_items(pod, container)
    assert flags["--keys"] == keys_dir
    assert {"server.key", "server.key_secret"} <= files
    assert any(re.fullmatch(r"authorized/[\w.-]+\.key", f) for f in files), files
    assert pod["securityContext"]["runAsNonRoot"] is True


def test_k8s_workers_join_the_coordinator_service_with_their_own_keys():
    coordinator = k8s("coordinator.yaml")
    service = coordinator["Service"]
    deployment = k8s("worker.yaml")["Deployment"]
    assert deployment["spec"]["replicas"] >= 1
    pod = deployment["spec"]["template"]["spec"]
    (container,) = pod["containers"]
    args = expand(container["args"], container["env"])
    assert args[:2] == ["worker", "join"]
    flags = check_command(args)
    check_environment("worker", "join", [e["name"] for e in container["env"]])
    (service_port,) = service["spec"]["ports"]
    assert flags["--host"] == f"{service['metadata']['name']}:{service_port['port']}"

    keys_dir, files, keys_of = secret_items(pod, container)
    for flag in ("--server-key", "--client-key"):
        assert flags[flag].startswith(keys_dir + "/")
        assert flags[flag][len(keys_dir) + 1:] in files, flag
    assert "server.key_secret" not in keys_of.values(), "a worker must not hold the coordinator's secret key"
    # The worker's public key is the one the coordinator authorizes.
    _, _, coordinator_keys = secret_items(coordinator["StatefulSet"]["spec"]["template"]["spec"],
                                          coordinator["StatefulSet"]["spec"]["template"]["spec"]["containers"][0])
    client_secret = keys_of[flags["--client-key"][len(keys_dir) + 1:]]
    assert client_secret.removesuffix("_secret") in {k for p, k in coordinator_keys.items() if p.startswith("authorized/")}


def test_k8s_pods_run_as_the_images_user():
    uid = re.search(r"useradd --uid (\d+)", (DEPLOY / "docker" / "Dockerfile").read_text()).group(1)
    for name, kind in (("coordinator.yaml", "StatefulSet"), ("worker.yaml", "Deployment")):
        assert k8s(name)[kind]["spec"]["template"]["spec"]["securityContext"]["runAsUser"] == int(uid)


@pytest.mark.skipif(shutil.which("kubectl") is None, reason="kubectl is not installed")
def test_k8s_kustomization_renders():
    done = subprocess.run(["kubectl", "kustomize", str(DEPLOY / "k8s")], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    kinds = sorted(doc["kind"] for doc in yaml.safe_load_all(done.stdout))
    assert kinds == ["Deployment", "Service", "StatefulSet"]


@pytest.mark.skipif(shutil.which("kubectl") is None, reason="kubectl is not installed")
def test_make_secret_makes_the_keys_the_manifests_mount(tmp_path):
    # Only `kubectl apply`, which needs a cluster, is stood in for: it keeps what it is given.
    fakes = tmp_path / "bin"
    fakes.mkdir()
    (fakes / "kubectl").write_text(f"""#!/usr/bin/env bash
if [[ $1 == apply ]]; then cat >"{tmp_path}/applied.yaml"; else exec {shutil.which('kubectl')} "$@"; fi
""")
    (fakes / "kubectl").chmod(0o755)
    env = clean_env()
    env["PATH"] = f"{fakes}{os.pathsep}{env['PATH']}"
    done = subprocess.run(["bash", str(DEPLOY / "k8s" / "make-secret.sh"), str(tmp_path / "keys")], env=env,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    secret = yaml.safe_load((tmp_path / "applied.yaml").read_text())
    assert (secret["kind"], secret["metadata"]["name"]) == ("Secret", "pbrl-keys")
    data = {key: base64.b64decode(value) for key, value in secret["data"].items()}
    mounted = set()
    for name, kind in (("coordinator.yaml", "StatefulSet"), ("worker.yaml", "Deployment")):
        pod = k8s(name)[kind]["spec"]["template"]["spec"]
        mounted |= set(secret_items(pod, pod["containers"][0])[2].values())
    assert set(data) == mounted
    keys = tmp_path / "keys"
    assert data["server.key"] == (keys / "server.key").read_bytes()
    assert data["worker.key"] == (keys / "authorized" / "worker.key").read_bytes()
    assert data["worker.key_secret"] == (keys / "clients" / "worker.key_secret").read_bytes()


# --- deploy/docker --------------------------------------------------------------------------------


def compose() -> dict:
    return yaml.safe_load((DEPLOY / "docker" / "compose.yaml").read_text())


def with_defaults(text: str) -> str:
    """Compose's ${VAR:-default} interpolation, with every variable unset."""
    return re.sub(r"\$\{\w+:-([^}]*)\}", r"\1", text)


def volume_mounts(service: dict) -> dict[str, str]:
    return {target.removesuffix(":ro"): source for source, _, target in (v.partition(":") for v in service["volumes"])}


def test_compose_coordinator_keeps_its_state_on_volumes_and_postgres_is_optional():
    services = compose()["services"]
    assert {"coordinator", "worker", "postgres"} <= set(services)
    assert services["postgres"]["profiles"] == ["postgres"]
    assert "profiles" not in services["coordinator"] and "profiles" not in services["worker"]
    coordinator = services["coordinator"]
    assert coordinator["depends_on"]["postgres"]["required"] is False
    flags = check_command([with_defaults(arg) for arg in coordinator["command"]])
    mounts = volume_mounts(coordinator)
    named_volumes = set(compose()["volumes"])
    assert under(sqlite_path(flags["--db"]), mounts) in named_volumes
    assert under(flags["--store"], mounts) in named_volumes
    assert under(flags["--keys"], mounts) in named_volumes
    assert flags["--bind"].startswith("tcp://0.0.0.0:")

    postgres_env = dict(line.split("=", 1) for line in (DEPLOY / "docker" / "postgres.env").read_text().splitlines()
                        if line and not line.startswith("#"))
    assert postgres_env["COMPOSE_PROFILES"] == "postgres"
    assert postgres_env["PBRL_DB"].startswith("postgresql+psycopg://")
    assert "@postgres:" in postgres_env["PBRL_DB"]
    assert re.search(r"\$\{PBRL_DB:-", " ".join(coordinator["command"]))


def test_compose_workers_join_the_coordinator_without_the_server_secret():
    services = compose()["services"]
    worker, coordinator = services["worker"], services["coordinator"]
    check_command(worker["command"])
    assert worker["command"][:2] == ["worker", "join"]
    env = worker["environment"]
    check_environment("worker", "join", env)
    bind_port = check_command([with_defaults(arg) for arg in coordinator["command"]])["--bind"].rpartition(":")[2]
    assert env["PBRL_HOST"] == f"coordinator:{bind_port}"
    mounts = volume_mounts(worker)
    assert under(env["PBRL_SERVER_KEY"], mounts) == under(env["PBRL_CLIENT_KEY"], mounts) == "worker-keys"
    assert "keys" not in mounts.values()
    # The one-shot `keys` service is what puts those two files there.
    keys_command = services["keys"]["command"][-1]
    for variable in ("PBRL_SERVER_KEY", "PBRL_CLIENT_KEY"):
        assert Path(env[variable]).name in keys_command
    assert "worker-keys" in volume_mounts(services["keys"]).values()


def docker_compose_available() -> bool:
    return shutil.which("docker") is not None and subprocess.run(
        ["docker", "compose", "version"], capture_output=True).returncode == 0


@pytest.mark.skipif(not docker_compose_available(), reason="the docker compose plugin is not installed")
@pytest.mark.parametrize("env_file", [None, "postgres.env"])
def test_compose_config_is_valid(env_file):
    argv = ["docker", "compose", "-f", str(DEPLOY / "docker" / "compose.yaml")]
    if env_file:
        argv += ["--env-file", str(DEPLOY / "docker" / env_file)]
    done = subprocess.run([*argv, "config", "--quiet"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr


def dockerfile_instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of deploy/docker/Dockerfile, continuation lines joined."""
    text = re.sub(r"\\\n", " ", (DEPLOY / "docker" / "Dockerfile").read_text())
    return [(line.split(None, 1)[0].upper(), line.split(None, 1)[1]) for line in text.splitlines()
            if line.strip() and not line.lstrip().startswith("#")]


def test_dockerfile_installs_cpu_torch_before_the_project_and_runs_unprivileged():
    instructions = dockerfile_instructions()
    args = dict(a.split("=", 1) for kind, a in instructions if kind == "ARG")
    makefile_torch = re.search(r"pip install -q (torch==[\d.]+)", (REPO / "Makefile").read_text()).group(1)
    assert f"torch=={args['TORCH_VERSION']}" == makefile_torch
    assert args["TORCH_INDEX_URL"] == "", "the default image installs the CPU build from the default index"
    runs = [a for kind, a in instructions if kind == "RUN"]
    torch_install = next(i for i, run in enumerate(runs) if '"torch==${TORCH_VERSION}"' in run)
    project_install = next(i for i, run in enumerate(runs) if re.search(r'pip install "?/src\b', run))
    assert torch_install < project_install
    user = [a for kind, a in instructions if kind == "USER"][-1]
    assert user not in ("root", "0") and not user.startswith(("root:", "0:"))
    assert [a for kind, a in instructions if kind == "ENTRYPOINT"][-1] == '["tini", "--"]'

    # The build context is the repository root: every source COPY names is let through.
    allowed = {line[1:].rstrip("/") for line in (DEPLOY / "docker" / "Dockerfile.dockerignore").read_text().splitlines()
               if line.startswith("!")}
    for kind, arguments in instructions:
        if kind == "COPY":
            for source in arguments.split()[:-1]:
                assert source in allowed, f"COPY {source} is excluded by Dockerfile.dockerignore"
                assert (REPO / source).exists(), source


# --- deploy/systemd -------------------------------------------------------------------------------


def unit(path: Path) -> configparser.ConfigParser:
    parser = configparser.ConfigParser(interpolation=None, strict=True)
    parser.optionxform = str  # systemd's keys are case-sensitive
    parser.read_string(path.read_text())
    return parser


def unit_environment(parsed: configparser.ConfigParser) -> dict[str, str]:
    return dict(item.split("=", 1) for item in shlex.split(parsed["Service"].get("Environment", "")))


@pytest.mark.parametrize("path", UNITS, ids=lambda p: p.name)
def test_systemd_unit_runs_one_of_our_commands(path):
    parsed = unit(path)
    assert set(parsed) >= {"Unit", "Service", "Install"}
    service = parsed["Service"]
    assert service["User"] not in ("root", "0")
    environment = unit_environment(parsed)
    argv = shlex.split(service["ExecStart"])
    referenced = re.findall(r"\$\{(\w+)\}", service["ExecStart"])
    assert set(referenced) <= set(environment), f"ExecStart uses variables no Environment= sets: {referenced}"
    flags = check_command([re.sub(r"\$\{(\w+)\}", lambda m: environment[m.group(1)], arg) for arg in argv])
    program, subcommand = Path(argv[0]).name, argv[1]
    check_environment(program, subcommand, [name for name in environment if name not in referenced])
    if program == "coordinator":
        state_dir = f"/var/lib/{service['StateDirectory']}"
        assert sqlite_path(flags["--db"]).startswith(state_dir + "/")
        assert flags["--store"].startswith(state_dir + "/")
        assert service["WorkingDirectory"] == state_dir
    else:
        assert environment["PBRL_CACHE"] == f"/var/cache/{service['CacheDirectory']}"
    assert service["KillMode"] == "mixed", "SIGTERM to the main process only: it decides how its children stop"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_units_verify(tmp_path):
    # `verify` insists that ExecStart's program exists: point it at this virtualenv's.
    for path in UNITS:
        (tmp_path / path.name).write_text(path.read_text().replace("/opt/pbrl/bin/", f"{BIN}/"))
    done = subprocess.run(["systemd-analyze", "verify", *(str(tmp_path / p.name) for p in UNITS)],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and not done.stderr.strip() and not done.stdout.strip(), done.stdout + done.stderr
