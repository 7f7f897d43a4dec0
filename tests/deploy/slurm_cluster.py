"""A real one-node Slurm cluster for the tests of deploy/slurm: Debian's `slurm-wlm` and `munge`.

`SlurmCluster.start` writes a `slurm.conf` in a directory of its own and starts a private `munged`
(its own key and socket), `slurmctld` and `slurmd` on free loopback ports, as root; `stop` cancels
every job, stops the three daemons and checks that no process of the cluster is left. Nothing
outside the directory is touched: the system's munge and Slurm configuration stay as they were.
Every command run against the cluster gets `env()`, which points it at this `slurm.conf`.

Why it cannot start (not root, a program missing, a daemon that exits) is `SlurmUnavailable`,
whose message the tests skip with.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

from helpers import free_port

DAEMONS = ("munged", "slurmctld", "slurmd")
PROGRAMS = (*DAEMONS, "mungekey", "sbatch", "squeue", "scancel", "scontrol", "sinfo", "srun")
NODE = "localhost"
"""the node's name: `scontrol show hostnames` gives it to the recipes, which reach the coordinator by it"""
READY_S = 60
"""how long the node may take to come up idle"""
KILL_WAIT_S = 3
"""slurm.conf KillWait: seconds between the TERM and the KILL of a cancelled job's processes"""


class SlurmUnavailable(RuntimeError):
    """The cluster cannot run on this machine; the message says why."""


SLURM_CONF = """\
ClusterName=pbrltest
SlurmctldHost={node}
SlurmctldPort={ctld_port}
SlurmdPort={slurmd_port}
AuthType=auth/munge
AuthInfo=socket={dir}/munge/munge.socket
CredType=cred/munge
SlurmUser=root
SlurmdUser=root
StateSaveLocation={dir}/state
SlurmdSpoolDir={dir}/spool
SlurmctldPidFile={dir}/slurmctld.pid
SlurmdPidFile={dir}/slurmd.pid
SlurmctldLogFile={dir}/slurmctld.log
SlurmdLogFile={dir}/slurmd.log
# No cgroups on a CI machine: processes tracked by their parents, CPUs bound by affinity (so that
# --cpus-per-task confines a job as it does on a real cluster).
ProctrackType=proctrack/linuxproc
TaskPlugin=task/affinity
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerType=sched/builtin
ReturnToService=2
MpiDefault=none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
KillWait={kill_wait}
NodeName={node} NodeAddr=127.0.0.1 CPUs={cpus} State=UNKNOWN
PartitionName=debug Nodes={node} Default=YES MaxTime=INFINITE State=UP
"""


class SlurmCluster:
    def __init__(self) -> None:
        missing = [program for program in PROGRAMS if shutil.which(program) is None]
        if missing:
            raise SlurmUnavailable(f"{', '.join(missing)} not installed (Debian: apt-get install slurm-wlm munge)")
        if os.geteuid() != 0:
            raise SlurmUnavailable("a Slurm cluster of its own needs root (slurmd runs jobs as their users)")
        # Not under pytest's 0700 tmp directories: munged refuses a socket directory that others
        # cannot enter.
        self.dir = Path(tempfile.mkdtemp(prefix="pbrl-slurm-"))
        self.dir.chmod(0o755)
        self.cpus = os.cpu_count() or 1
        self._started: list[str] = []

    def env(self, **extra: str) -> dict[str, str]:
        return {**os.environ, "SLURM_CONF": str(self.dir / "slurm.conf"), **extra}

    def run(self, *argv: str, timeout_s: float = 30, **kwargs) -> subprocess.CompletedProcess:
        kwargs.setdefault("env", self.env())
        return subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s, **kwargs)

    def start(self) -> None:
        for sub in ("state", "spool", "munge"):
            (self.dir / sub).mkdir()
        munge = self.dir / "munge"
        munge.chmod(0o755)
        key = munge / "munge.key"
        self._must("mungekey", "--create", "--keyfile", str(key))
        key.chmod(0o400)
        (self.dir / "slurm.conf").write_text(SLURM_CONF.format(
            node=NODE, ctld_port=free_port(), slurmd_port=free_port(), dir=self.dir, cpus=self.cpus,
            kill_wait=KILL_WAIT_S))
        self._daemon("munged", "munged", f"--socket={munge}/munge.socket", f"--key-file={key}",
                     f"--log-file={munge}/munged.log", f"--pid-file={munge}/munged.pid",
                     f"--seed-file={munge}/munged.seed")
        self._daemon("slurmctld", "slurmctld", "-f", str(self.dir / "slurm.conf"))
        self._daemon("slurmd", "slurmd", "-f", str(self.dir / "slurm.conf"), "-N", NODE)
        deadline = time.monotonic() + READY_S
        while True:
            state = self.run("sinfo", "--noheader", "--format=%T").stdout.strip()
            if state == "idle":
                return
            if time.monotonic() > deadline:
                raise SlurmUnavailable(f"the node did not come up idle within {READY_S} s (sinfo: {state!r}); "
                                       f"see {self.dir}/slurmctld.log and slurmd.log:\n{self.logs()}")
            time.sleep(0.5)

    def _must(self, *argv: str) -> None:
        done = self.run(*argv)
        if done.returncode != 0:
            raise SlurmUnavailable(f"{' '.join(argv)} failed: {done.stderr.strip()}")

    def _daemon(self, name: str, *argv: str) -> None:
        done = self.run(*argv)  # each daemonizes itself and writes its pid file
        if done.returncode != 0:
            raise SlurmUnavailable(f"{name} did not start: {(done.stderr or done.stdout).strip()}\n{self.logs()}")
        self._started.append(name)

    def _pid_file(self, name: str) -> Path:
        return self.dir / "munge" / "munged.pid" if name == "munged" else self.dir / f"{name}.pid"

    def logs(self) -> str:
        parts = []
        for log in (self.dir / "slurmctld.log", self.dir / "slurmd.log", self.dir / "munge" / "munged.log"):
            if log.exists():
                parts.append(f"--- {log.name}\n" + "".join(log.read_text(errors="replace").splitlines(True)[-20:]))
        return "\n".join(parts)

    def jobs(self) -> list[str]:
        """The job ids in the queue (running or pending)."""
        return self.run("squeue", "--noheader", "--format=%i").stdout.split()

    def wait_for_empty_queue(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while self.jobs():
            if time.monotonic() > deadline:
                return False
            time.sleep(0.5)
        return True

    def processes(self) -> list[str]:
        """The command lines of processes that belong to this cluster: its daemons (whose command
        lines name its directory) and the job steps slurmd started for it."""
        found = []
        for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
            try:
                argv = cmdline.read_bytes().split(b"\0")
            except OSError:
                continue
            line = b" ".join(argv).decode(errors="replace")
            if str(self.dir) in line or line.startswith("slurmstepd"):
                found.append(line)
        return found

    def stop(self) -> list[str]:
        """Cancel every job, stop the daemons (slurmd, slurmctld, munged) and remove the directory;
        what is still running afterwards (nothing, unless something escaped)."""
        if "slurmctld" in self._started:
            self.run("scancel", "--full", "--user=root")
            self.wait_for_empty_queue(KILL_WAIT_S + 30)
        for name in reversed(self._started):
            pid_file = self._pid_file(name)
            if not pid_file.exists():
                continue
            pid = int(pid_file.read_text().split()[0])
            try:
                os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                continue
            deadline = time.monotonic() + 20
            while Path(f"/proc/{pid}").exists() and time.monotonic() < deadline:
                time.sleep(0.2)
            if Path(f"/proc/{pid}").exists():
                os.kill(pid, signal.SIGKILL)
        left = self.processes()
        shutil.rmtree(self.dir, ignore_errors=True)
        return left
