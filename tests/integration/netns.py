"""Test hosts as Linux network namespaces: a coordinator host and N worker hosts, each worker
joined to the coordinator by its own veth pair, so that every process has its own address and
traffic crosses a real (virtual) network; the coordinator's namespace routes between the workers.
Nothing leaves the namespaces this module creates.

Needs root and iproute2 (`ip netns`). `available()` says whether they can be used here.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
import subprocess
import uuid

SUBNET = "10.250"  # addresses exist only inside the namespaces created here


@dataclasses.dataclass
class Host:
    namespace: str
    address: str
    """this host's address on its link to the coordinator host"""
    coordinator_address: str
    """the coordinator host's address on the same link"""

    def command(self, argv: list[str]) -> list[str]:
        """`argv` run inside this host's namespace."""
        return ["ip", "netns", "exec", self.namespace, *argv]

    def set_link(self, up: bool) -> None:
        """Plug or unplug this worker host's cable: its link to the coordinator host goes down (no
        packet in or out, the processes run on) or comes back up."""
        _ip("-n", self.namespace, "link", "set", "eth0", "up" if up else "down")


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


def available() -> tuple[bool, str]:
    """(usable, reason) for network namespaces on this machine."""
    if shutil.which("ip") is None:
        return False, "iproute2's `ip` is not installed"
    if os.geteuid() != 0:
        return False, "creating network namespaces needs root"
    probe = f"pbrl-probe-{uuid.uuid4().hex[:6]}"
    try:
        _ip("netns", "add", probe)
        _ip("netns", "del", probe)
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired) as error:
        return False, f"`ip netns add` failed: {getattr(error, 'stderr', b'').decode(errors='replace').strip()}"
    return True, "network namespaces available"


@contextlib.contextmanager
def hosts(num_workers: int):
    """Yield (coordinator_host, [worker_hosts]); every namespace and link is removed afterwards."""
    tag = uuid.uuid4().hex[:6]
    coordinator_ns = f"pbrl-{tag}-c"
    created = [coordinator_ns]
    try:
        _ip("netns", "add", coordinator_ns)
        _ip("-n", coordinator_ns, "link", "set", "lo", "up")
        workers = []
        for i in range(1, num_workers + 1):
            ns = f"pbrl-{tag}-w{i}"
            _ip("netns", "add", ns)
            created.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
            # Created inside the worker's namespace, one end then moved: the root namespace never holds it.
            _ip("-n", ns, "link", "add", "eth0", "type", "veth", "peer", "name", f"w{i}", "netns", coordinator_ns)
            worker_addr, coord_addr = f"{SUBNET}.{i}.2", f"{SUBNET}.{i}.1"
            _ip("-n", ns, "addr", "add", f"{worker_addr}/30", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            _ip("-n", coordinator_ns, "addr", "add", f"{coord_addr}/30", "dev", f"w{i}")
            _ip("-n", coordinator_ns, "link", "set", f"w{i}", "up")
            # The coordinator's host routes between the workers, as a cluster's switch would: a
            # worker's rollout helpers reach a learner on another worker.
            _ip("-n", ns, "route", "add", "default", "via", coord_addr)
            workers.append(Host(ns, worker_addr, coord_addr))
        subprocess.run(["ip", "netns", "exec", coordinator_ns, "sysctl", "-qw", "net.ipv4.ip_forward=1"],
                       check=True, capture_output=True, timeout=10)
        coordinator = Host(coordinator_ns, f"{SUBNET}.1.1", f"{SUBNET}.1.1")
        yield coordinator, workers
    finally:
        for ns in reversed(created):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)
