"""Security of the three-machine deployment, with real routers on loopback (DESIGN safety 4).

Three `handover router` processes run the deployment's generated configs (mutual TLS, access
control by certificate common name) with certificates made by deploy/make_certs.sh; the test
process opens client sessions holding one identity each. A put that the ACL drops never reaches
a subscriber in another session, on any machine, while an allowed put sent after it does.
"""

from __future__ import annotations

import json
import threading
import time

import pytest
import zenoh

from tests.deploy.support import load_generator, loopback_site, make_certs, start_router
from tests.support import wait_for

GEN = load_generator()

# The access rules, written out independently of generate.py's OWNERS table.
ALL = set(GEN.PLACEMENT)
CAMERA_SOURCES = {"perception", "grasping", "sim"}  # the sim stands in for the camera
EXPECTED = {
    "planner/command": {"planner"},
    "planner/status": {"planner"},
    "robot/command": {"control"},
    "robot/gripper": {"control"},
    "control/status": {"control", "robot-driver"},
    "robot/state": {"robot-driver", "sim"},
    "camera/rgbd": CAMERA_SOURCES,
    "camera/body": CAMERA_SOURCES,
    "perception/clouds": {"perception", "grasping"},
    "grasping/grasps": {"perception", "grasping"},
    "clock": {"sim"},
    "sim/episode": {"sim"},
    "sim/truth": {"sim"},
    "control/estop": {"operator"},
    "metrics/anything": ALL,
    "not/a/contract/key": set(),
}


@pytest.fixture(scope="module")
def deployment(tmp_path_factory, deploy_certs):
    tmp = tmp_path_factory.mktemp("secure")
    certs = deploy_certs
    site = loopback_site(GEN, certs)
    GEN.write(site, tmp / "zenoh")
    routers = []
    try:
        for m in (GEN.HUB, *[m for m in GEN.MACHINES if m != GEN.HUB]):
            routers.append(start_router(tmp / "zenoh" / m / "router.json5", tmp / f"router-{m}.log"))
        # the leaves dial the hub: wait until both links are up
        assert wait_for(lambda: routers[0].log().count('"routers": [') and
                        all(r.log().count('"routers": ["') for r in routers), 15), [r.log() for r in routers]
        yield {"tmp": tmp, "certs": certs, "site": site}
    finally:
        for r in routers:
            r.stop()


def open_client(dep, machine: str, identity: str, certs=None, timeout_ms=3000, **overrides) -> zenoh.Session:
    site = dep["site"] if certs is None else GEN.Site(certs=str(certs), hosts=dep["site"].hosts,
                                                        ports=dep["site"].ports)
    conf = GEN.client_config(site, machine, identity)
    conf["connect"]["timeout_ms"] = timeout_ms
    for path, value in overrides.items():
        node = conf
        *parents, leaf = path.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))


class Collector:
    def __init__(self, session: zenoh.Session, key: str):
        self.got: list[tuple[str, str]] = []
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:
        with self._lock:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes().decode()))

    def items(self) -> list[tuple[str, str]]:
        with self._lock:
            return list(self.got)


def settle(collectors, expected_each: int, timeout: float = 8.0) -> None:
    wait_for(lambda: all(len(c.items()) >= expected_each for c in collectors), timeout)
    time.sleep(0.5)  # a dropped put would have arrived by now, had it been forwarded


def test_client_without_certificate_cannot_connect(deployment):
    for machine in deployment["site"].ports:
        open_client(deployment, machine, "planner").close()  # the router is there for a certificate
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            # trusts the CA (so it could verify the router) but presents no certificate
            open_client(deployment, machine, "planner", timeout_ms=500,
                        **{"transport/link/tls": {"root_ca_certificate": str(deployment["certs"] / "ca.pem")}})
    with pytest.raises(zenoh.ZError, match="Unable to connect"):  # plain TCP to the TLS port
        open_client(deployment, "realtime", "planner", timeout_ms=500,
                    **{"connect/endpoints": [f"tcp/127.0.0.1:{deployment['site'].ports['realtime']}"],
                       "transport/link/protocols": ["tcp"]})


def test_certificate_from_another_ca_cannot_connect(deployment, tmp_path):
    rogue = make_certs(tmp_path / "rogue")  # same common names, another CA
    # the rogue trusts the real CA, so only the router's check of its certificate stops it
    (rogue / "ca.pem").write_bytes((deployment["certs"] / "ca.pem").read_bytes())
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        open_client(deployment, "realtime", "planner", certs=rogue, timeout_ms=500)


def test_perception_identity_cannot_command_the_robot(deployment):
    cell = f"sec{time.monotonic_ns()}"
    k = lambda s: f"handover/{cell}/{s}"  # noqa: E731
    control = open_client(deployment, "realtime", "control")
    perception = open_client(deployment, "camera", "perception")
    # the same stolen key, plugged straight into the realtime router
    perception_at_rt = open_client(deployment, "realtime", "perception")
    planner = open_client(deployment, "planning", "planner")
    try:
        seen = Collector(control, k("**"))
        time.sleep(0.5)
        for i in range(20):
            for s in (perception, perception_at_rt):
                s.put(k("planner/command"), "perception")
                s.put(k("robot/command"), "perception")
                s.put(k("robot/gripper"), "perception")
        perception.put(k("perception/clouds"), "perception")  # allowed: proves the session works
        planner.put(k("planner/command"), "planner")
        settle([seen], 2)
        got = seen.items()
        assert (k("planner/command"), "planner") in got
        assert (k("perception/clouds"), "perception") in got
        assert [g for g in got if g[1] == "perception" and "/perception/" not in g[0]] == []
        assert len(got) == 2, got
    finally:
        for s in (control, perception, perception_at_rt, planner):
            s.close()


def test_router_key_alone_cannot_command(deployment):
    """A camera router's key lets its holder forward camera-machine keys, never commands."""
    cell = f"sec{time.monotonic_ns()}"
    k = lambda s: f"handover/{cell}/{s}"  # noqa: E731
    control = open_client(deployment, "realtime", "control")
    thief = open_client(deployment, "planning", "router-camera")
    try:
        seen = Collector(control, k("**"))
        time.sleep(0.5)
        for _ in range(10):
            thief.put(k("planner/command"), "thief")
            thief.put(k("robot/command"), "thief")
        thief.put(k("perception/clouds"), "thief")
        settle([seen], 1)
        assert seen.items() == [(k("perception/clouds"), "thief")]
    finally:
        control.close()
        thief.close()


def test_every_identity_puts_only_its_own_keys(deployment):
    cell = f"sec{time.monotonic_ns()}"
    k = lambda s: f"handover/{cell}/{s}"  # noqa: E731
    watchers = {m: open_client(deployment, m, "recorder") for m in GEN.MACHINES}
    writers = {i: open_client(deployment, m, i) for i, m in GEN.PLACEMENT.items() if i != "recorder"}
    try:
        seen = {m: Collector(s, k("**")) for m, s in watchers.items()}
        time.sleep(0.5)
        for identity, s in writers.items():
            for suffix in EXPECTED:
                s.put(k(suffix), identity)
        want = {(k(suffix), i) for suffix, owners in EXPECTED.items() for i in owners if i in writers}
        settle(seen.values(), len(want))
        for machine, c in seen.items():
            got = set(c.items())
            assert got - want == set(), f"{machine} received puts the ACL must drop: {sorted(got - want)}"
            assert want - got == set(), f"{machine} missed allowed puts: {sorted(want - got)}"
    finally:
        for s in (*watchers.values(), *writers.values()):
            s.close()
