"""Helpers shared by tests/deploy and tests/distributed: certificates, generated configs, routers.

Tests never use the committed configs' certificate paths (/etc/handover/certs): they make a CA and
identities with deploy/make_certs.sh in a temporary directory and run deploy/zenoh/generate.py
with that directory (and, on loopback, distinct ports), so what runs is the deployment's own
access control and TLS setup, not a copy of it.
"""

from __future__ import annotations

import importlib.util
import json
import socket
import subprocess
import sys
from pathlib import Path

from tests.support import Proc  # noqa: F401  (re-exported)

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
MAKE_CERTS = DEPLOY / "make_certs.sh"


def load_generator():
    """deploy/zenoh/generate.py as a module (deploy/ is not a Python package)."""
    spec = importlib.util.spec_from_file_location("handover_deploy_generate", DEPLOY / "zenoh" / "generate.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses need the module registered
    spec.loader.exec_module(mod)
    return mod


def make_certs(out: Path, *args: str) -> Path:
    subprocess.run(["bash", str(MAKE_CERTS), str(out), *args], check=True, capture_output=True, text=True)
    return out


def free_ports(n: int) -> list[int]:
    socks = []
    for _ in range(n):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        socks.append(s)
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def loopback_site(gen, certs: Path):
    """The three machines' routers side by side on 127.0.0.1, each on its own free port."""
    ports = free_ports(len(gen.MACHINES))
    return gen.Site(certs=str(certs), hosts={m: "localhost" for m in gen.MACHINES},
                    ports=dict(zip(gen.MACHINES, ports)), listen_address="127.0.0.1")


def client_config_file(gen, site, machine: str, identity: str, out: Path) -> Path:
    """A client config of `identity` on `machine` (also for identities the deployment does not
    place there, e.g. a rogue process holding a stolen key)."""
    path = out / f"client-{machine}-{identity}.json5"
    path.write_text(json.dumps(gen.client_config(site, machine, identity)))
    return path


def start_router(config: Path, log_path: Path, prefix: list[str] | None = None) -> Proc:
    """`handover router --config CONFIG` as a process; returns once it printed its ready line."""
    p = Proc([*(prefix or []), sys.executable, "-m", "common.router", "--config", str(config)], log_path)
    if not p.wait_log("handover router: ready"):
        p.stop()
        raise RuntimeError(f"router {config} did not start:\n{p.log()}")
    return p
