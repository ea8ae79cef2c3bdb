"""Three machines in one host: network namespaces linked by veth pairs, for tests/distributed.

Where this sits: tests of the deployment (deploy/, DESIGN "Layout") that need real links between
machines: each machine of the deployment (camera, planning, realtime) is a network namespace with
its own loopback and port space, wired in the deployment's star (camera - planning - realtime) by
veth pairs with 10.x addresses that exist only inside these namespaces. Every machine runs its
router from the deployment's generated config; names such as handover-planning resolve through
/etc/netns/<ns>/hosts, which `ip netns exec` mounts over /etc/hosts for the processes it starts,
so the configs and certificates are the deployment's own (only the certificate directory is the
test's). Zenoh shared memory is off in those configs: it would otherwise cross namespaces
through the shared /dev/shm and hide the network.

`Cluster.spawn(machine, args)` starts any command on a machine, so a test can run routers,
services, probes or a whole pipeline; `link(a, b, up=False)` cuts a link the way a cable pull
does. Everything is torn down on exit: processes first, then namespaces and their hosts files.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

from tests.deploy.support import Proc, load_generator

GEN = load_generator()
SUBNET = "10.231"  # 10.231.<link>.<1 hub | 2 leaf>/24, inside the test namespaces only


def netns_unavailable() -> str | None:
    """Why namespace tests cannot run here, or None when they can."""
    if os.geteuid() != 0:
        return "needs root to create network namespaces (run the tests as root, e.g. in a container)"
    if shutil.which("ip") is None:
        return "needs iproute2's `ip` command (apt install iproute2)"
    probe = f"hvprobe{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if r.returncode != 0:
        return f"`ip netns add` fails here: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def _ip(*args: str) -> None:
    r = subprocess.run(["ip", *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip()}")


def remove_stale() -> list[str]:
    """Delete namespaces (and hosts files) left by an earlier test run that was killed outright."""
    r = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True)
    removed = []
    for line in r.stdout.splitlines():
        name = line.split()[0] if line.split() else ""
        match = re.fullmatch(r"hv(\d+)(ca|pl|re)", name)
        if match and not Path(f"/proc/{match.group(1)}").exists():
            subprocess.run(["ip", "netns", "del", name], capture_output=True)
            shutil.rmtree(Path("/etc/netns") / name, ignore_errors=True)
            removed.append(name)
    return removed


class Cluster:
    """The three machines. Use as a context manager; `start_routers()` brings the bus up."""

    def __init__(self, workdir: Path, certs: Path):
        self.workdir = workdir
        self.certs = certs
        tag = f"{os.getpid() % 100000}"
        self.ns = {m: f"hv{tag}{m[:2]}" for m in GEN.MACHINES}
        self.leaves = [m for m in GEN.MACHINES if m != GEN.HUB]
        # link i joins the hub and leaf i: veth names are at most 15 characters
        self.links = {leaf: (f"hv{tag}h{i}", f"hv{tag}l{i}", f"{SUBNET}.{i + 1}") for i, leaf in enumerate(self.leaves)}
        self.procs: list[Proc] = []
        self.routers: dict[str, Proc] = {}
        self.zenoh_dir = workdir / "zenoh"
        self._made: list[str] = []

    # -- lifecycle -------------------------------------------------------------------------------
    def __enter__(self) -> "Cluster":
        try:
            self.up()
        except BaseException:
            self.down()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.down()

    def up(self) -> None:
        remove_stale()
        for m, ns in self.ns.items():
            _ip("netns", "add", ns)
            self._made.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        hub = self.ns[GEN.HUB]
        hosts = {m: ["127.0.0.1 localhost", "::1 localhost"] for m in GEN.MACHINES}
        for leaf, (hub_if, leaf_if, net) in self.links.items():
            _ip("link", "add", hub_if, "netns", hub, "type", "veth", "peer", "name", leaf_if, "netns", self.ns[leaf])
            _ip("-n", hub, "addr", "add", f"{net}.1/24", "dev", hub_if)
            _ip("-n", self.ns[leaf], "addr", "add", f"{net}.2/24", "dev", leaf_if)
            _ip("-n", hub, "link", "set", hub_if, "up")
            _ip("-n", self.ns[leaf], "link", "set", leaf_if, "up")
            hosts[leaf].append(f"{net}.1 handover-{GEN.HUB} router-{GEN.HUB}")
            hosts[GEN.HUB].append(f"{net}.2 handover-{leaf} router-{leaf}")
        for m, lines in hosts.items():
            d = Path("/etc/netns") / self.ns[m]
            d.mkdir(parents=True, exist_ok=True)
            (d / "hosts").write_text("\n".join(lines) + "\n")
        # the deployment's configs, with the test's certificate directory
        GEN.write(GEN.Site(certs=str(self.certs)), self.zenoh_dir)

    def down(self) -> None:
        for p in reversed(self.procs):
            try:
                p.stop(timeout=3)
            except Exception:
                pass
        for ns in self._made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
            shutil.rmtree(Path("/etc/netns") / ns, ignore_errors=True)
        self._made.clear()

    # -- processes -------------------------------------------------------------------------------
    def config(self, machine: str, identity: str) -> Path:
        """The deployment's config of `identity` on `machine` (router: identity 'router')."""
        path = self.zenoh_dir / machine / f"{identity}.json5"
        if not path.exists():  # an identity not placed there (a roaming or rogue client)
            path.write_text(__import__("json").dumps(GEN.client_config(GEN.Site(certs=str(self.certs)), machine, identity)))
        return path

    def spawn(self, machine: str, args: list[str], name: str, env: dict | None = None) -> Proc:
        """Start `args` on `machine`; its output goes to <workdir>/<name>.log."""
        p = Proc(["ip", "netns", "exec", self.ns[machine], *args], self.workdir / f"{name}.log", env)
        self.procs.append(p)
        return p

    def python(self, machine: str, args: list[str], name: str, env: dict | None = None) -> Proc:
        return self.spawn(machine, [sys.executable, *args], name, env)

    def start_routers(self, timeout: float = 20.0) -> None:
        for m in (GEN.HUB, *self.leaves):
            p = self.python(m, ["-m", "common.router", "--config", str(self.config(m, "router"))], f"router-{m}")
            self.routers[m] = p
            if not p.wait_log("handover router: ready", timeout):
                raise RuntimeError(f"router on {m} did not start:\n{p.log()}")
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if all('"routers": ["' in self.routers[m].log() for m in self.leaves) and \
                    self.routers[GEN.HUB].log().count('", "') >= 1:
                return
            time.sleep(0.1)
        raise RuntimeError("routers did not link:\n" + "\n".join(p.log() for p in self.routers.values()))

    # -- faults ----------------------------------------------------------------------------------
    def link(self, a: str, b: str, up: bool) -> None:
        """Bring the link between machines a and b down or up (both ends, like a pulled cable)."""
        leaf = b if a == GEN.HUB else a
        if {a, b} != {GEN.HUB, leaf} or leaf not in self.links:
            raise ValueError(f"no link between {a} and {b}: the links are {GEN.HUB}-{'/'.join(self.leaves)}")
        hub_if, leaf_if, _ = self.links[leaf]
        state = "up" if up else "down"
        _ip("-n", self.ns[GEN.HUB], "link", "set", hub_if, state)
        _ip("-n", self.ns[leaf], "link", "set", leaf_if, state)
