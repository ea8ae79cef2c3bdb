"""`handover router`: the Zenoh router of one machine, as zenoh-python in router mode.

Where this sits: in the three-machine deployment (deploy/README, DESIGN "Layout") each machine runs
one router; its services are clients of it, and the routers link to each other over TLS with
mutual authentication and enforce the access control of `deploy/zenoh/<machine>/router.json5`.
zenohd (the Rust router) installs from neither PyPI nor Debian; a Zenoh session opened in router
mode is the same router, and the same JSON5 files serve zenohd where it exists (eclipse/zenoh image).
On one machine nothing needs a router: the services are peers on loopback (deploy/zenoh/local.json5).

    handover router --config deploy/zenoh/planning/router.json5
    handover router --check --config deploy/zenoh/camera/router.json5   # validate and exit
    handover router                      # development router on tcp/127.0.0.1:7447, no ACL

It prints one ``ready`` line when the router is up, then one line whenever its set of connected
routers, peers or clients changes, and exits 0 on SIGINT/SIGTERM (systemd's KillSignal=SIGINT).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path

import zenoh

from common.errors import ConfigError

DEV_LISTEN = "tcp/127.0.0.1:7447"


def load_config(path: Path | None, listen: list[str], connect: list[str]) -> zenoh.Config:
    """The router's config: the JSON5 file (or the development default), forced to router mode.

    Raises ConfigError when the file is missing, not valid for Zenoh, or not a router config.
    """
    if path is None:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"router"')
        conf.insert_json5("listen/endpoints", json.dumps(listen or [DEV_LISTEN]))
        conf.insert_json5("scouting/multicast/enabled", "false")
    else:
        if not path.is_file():
            raise ConfigError(f"router config {path} does not exist; pass a deploy/zenoh/<machine>/router.json5")
        try:
            conf = zenoh.Config.from_file(str(path))
        except Exception as e:  # zenoh raises its own ZError for every kind of bad file
            raise ConfigError(f"router config {path} is not a valid Zenoh config: {e}") from e
        mode = json.loads(conf.get_json("mode") or "null")
        if mode not in (None, "router"):
            raise ConfigError(
                f"{path} is a {mode!r} config, not a router config; services take it with --zenoh-config"
            )
        conf.insert_json5("mode", '"router"')
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    return conf


def summary(conf: zenoh.Config) -> dict:
    """What a person checking a config wants to see: endpoints, TLS identity, ACL size."""
    get = lambda k: json.loads(conf.get_json(k) or "null")  # noqa: E731
    acl = get("access_control") or {}
    tls = get("transport/link/tls") or {}
    return {
        "listen": get("listen/endpoints"),
        "connect": get("connect/endpoints"),
        "protocols": get("transport/link/protocols"),
        "certificate": tls.get("listen_certificate"),
        "mtls": tls.get("enable_mtls"),
        "shared_memory": get("transport/shared_memory/enabled"),
        "acl": {
            "enabled": acl.get("enabled"),
            "default": acl.get("default_permission"),
            "rules": len(acl.get("rules") or []),
            "subjects": [s.get("id") for s in acl.get("subjects") or []],
        },
    }


def _neighbours(session: zenoh.Session) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {"routers": [], "peers": [], "clients": []}
    for t in session.info.transports():
        kind = str(t.whatami).lower()
        key = "routers" if "router" in kind else "peers" if "peer" in kind else "clients"
        out[key].append(str(t.zid))
    return {k: sorted(v) for k, v in out.items()}


def serve(conf: zenoh.Config, stop: threading.Event, poll_s: float = 0.5) -> None:
    """Run the router until `stop` is set; print its neighbours whenever they change."""
    with zenoh.open(conf) as session:
        print(f"handover router: ready zid={session.zid()} listen={summary(conf)['listen']}", flush=True)
        last: dict | None = None
        while not stop.wait(poll_s):
            try:
                now = _neighbours(session)
            except Exception:  # transports() is informative only; never let it stop routing
                continue
            if now != last:
                print(f"handover router: {json.dumps(now)}", flush=True)
                last = now


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="handover router",
        description="Run this machine's Zenoh router (router mode of zenoh-python) with a JSON5 config.",
        epilog="The configs of the three-machine deployment are deploy/zenoh/<machine>/router.json5 "
        "(generated by deploy/zenoh/generate.py; certificates by deploy/make_certs.sh).",
    )
    p.add_argument("--config", type=Path, help="JSON5 router config (default: development router "
                   f"on {DEV_LISTEN}, no TLS, no access control)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="listen on ENDPOINT instead of the config's (repeatable), e.g. tls/0.0.0.0:7447")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="dial ENDPOINT instead of the config's routers (repeatable)")
    p.add_argument("--check", action="store_true", help="validate the config, print a summary and exit")
    p.add_argument("--log-level", default="warn", help="Zenoh log level when RUST_LOG is unset (default warn)")
    a = p.parse_args(argv)
    try:
        conf = load_config(a.config, a.listen, a.connect)
    except ConfigError as e:
        print(f"handover router: {e}", file=sys.stderr)
        return 2
    if a.check:
        print(json.dumps(summary(conf), indent=2))
        return 0
    zenoh.init_log_from_env_or(a.log_level)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        serve(conf, stop)
    except zenoh.ZError as e:
        # Typical causes: port in use, certificate files missing or unreadable.
        print(f"handover router: cannot start: {e}", file=sys.stderr)
        return 1
    print("handover router: stopped", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
