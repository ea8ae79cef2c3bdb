"""deploy/zenoh/: the committed configs are the generator's output and say what DESIGN requires."""

from __future__ import annotations

import json
import subprocess
import sys

import json5
import pytest
import zenoh

from tests.deploy.support import DEPLOY, ROOT, load_generator

GEN = load_generator()
ZDIR = DEPLOY / "zenoh"
COMMITTED = sorted(p.relative_to(ZDIR).as_posix() for p in ZDIR.rglob("*.json5"))


def load(rel: str) -> dict:
    return json5.loads((ZDIR / rel).read_text())


def test_committed_configs_are_up_to_date():
    expected = GEN.configs(GEN.Site())
    assert sorted(expected) == COMMITTED, "regenerate: python deploy/zenoh/generate.py"
    for rel, text in expected.items():
        assert (ZDIR / rel).read_text() == text, f"{rel} is stale: python deploy/zenoh/generate.py"


@pytest.mark.parametrize("rel", COMMITTED)
def test_zenoh_accepts_every_config(rel):
    zenoh.Config.from_file(str(ZDIR / rel))  # zenoh rejects unknown or mistyped fields


def test_local_default_is_loopback_peers():
    from common.bus import local_config

    conf = load("local.json5")
    assert conf == local_config() and conf["mode"] == "peer"
    assert all("127.0.0.1" in e for e in conf["listen"]["endpoints"] + conf["connect"]["endpoints"])


@pytest.mark.parametrize("machine", GEN.MACHINES)
def test_router_is_tls_only_with_mutual_auth_and_default_deny(machine):
    conf = load(f"{machine}/router.json5")
    assert conf["mode"] == "router"
    link = conf["transport"]["link"]
    assert link["protocols"] == ["tls"]
    assert link["tls"]["enable_mtls"] is True and link["tls"]["verify_name_on_connect"] is True
    assert link["tls"]["listen_certificate"].endswith(f"/router-{machine}.pem")
    assert conf["transport"]["shared_memory"]["enabled"] is False
    assert conf["scouting"]["multicast"]["enabled"] is False
    acl = conf["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    # subjects are certificate common names only (never zids, which a remote chooses itself)
    for s in acl["subjects"]:
        assert set(s) <= {"id", "cert_common_names"}
    # put is allowed on ingress only by the per-identity rules
    for r in acl["rules"]:
        if "put" in r["messages"] and "ingress" in r["flows"]:
            assert r["id"].startswith("put-") and "**" not in r["key_exprs"]
    if machine != GEN.HUB:
        assert conf["connect"]["endpoints"] == [f"tls/handover-{GEN.HUB}:{GEN.DEFAULT_PORT}"]


def _put_rules(machine: str) -> dict[str, list[str]]:
    """subject id -> key expressions it may put on ingress, at this machine's router."""
    acl = load(f"{machine}/router.json5")["access_control"]
    rules = {r["id"]: r for r in acl["rules"]}
    out: dict[str, list[str]] = {}
    for pol in acl["policies"]:
        for rid in pol["rules"]:
            r = rules[rid]
            if "put" in r["messages"] and "ingress" in r["flows"]:
                for s in pol["subjects"]:
                    out.setdefault(s, []).extend(r["key_exprs"])
    return out


@pytest.mark.parametrize("suffix, owners", [
    ("planner/command", {"planner"}),
    ("robot/command", {"control"}),
    ("robot/gripper", {"control"}),
    ("control/status", {"control", "robot-driver"}),
    ("robot/state", {"robot-driver", "sim"}),
    ("clock", {"sim"}),
    ("control/estop", {"operator"}),
])
def test_actuating_and_time_keys_have_exactly_their_owners(suffix, owners):
    key = f"handover/*/{suffix}"
    for machine in GEN.MACHINES:
        for subject, keys in _put_rules(machine).items():
            if subject.startswith("router-"):
                continue
            assert (key in keys) == (subject in owners), (machine, subject, suffix)


@pytest.mark.parametrize("rel", [r for r in COMMITTED if not r.endswith("router.json5") and "/" in r])
def test_service_configs_are_tls_clients_of_the_local_router(rel):
    machine, name = rel.split("/")
    identity = name.removesuffix(".json5")
    conf = load(rel)
    assert conf["mode"] == "client"
    assert conf["connect"]["endpoints"] == [f"tls/localhost:{GEN.DEFAULT_PORT}"]
    tls = conf["transport"]["link"]["tls"]
    assert tls["connect_certificate"].endswith(f"/{identity}.pem") and tls["enable_mtls"] is True
    assert conf["transport"]["shared_memory"]["enabled"] is False


@pytest.mark.parametrize("machine", GEN.MACHINES)
def test_handover_router_check_accepts_the_router_configs(machine):
    r = subprocess.run([sys.executable, "-m", "common.router", "--check", "--config",
                        str(ZDIR / machine / "router.json5")], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["acl"]["enabled"] is True and summary["mtls"] is True


def test_handover_router_refuses_a_client_config():
    r = subprocess.run([sys.executable, "-m", "common.router", "--config",
                        str(ZDIR / "planning" / "planner.json5")], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and "not a router config" in r.stderr
