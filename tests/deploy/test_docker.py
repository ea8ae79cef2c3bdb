"""deploy/docker + deploy/docker-compose.yml, checked statically (no Docker engine runs here)."""

from __future__ import annotations

import re
import shlex

import pytest

from tests.deploy import yaml_subset
from tests.deploy.static import MACHINES, console_scripts, etc_file, etc_paths, extras
from tests.deploy.support import DEPLOY, ROOT

COMPOSE = DEPLOY / "docker-compose.yml"
ROLES = {"camera": {"perception", "grasping"}, "planning": {"planner", "recorder"}, "realtime": {"control"}}


def compose() -> dict:
    return yaml_subset.loads(COMPOSE.read_text())


def test_compose_parses_the_same_as_pyyaml_where_installed():
    yaml = pytest.importorskip("yaml", reason="PyYAML is not installed; the subset reader alone is used")
    assert yaml.safe_load(COMPOSE.read_text()) == compose()


def test_every_machine_has_a_profile_with_its_router_and_services():
    services = compose()["services"]
    for name, svc in services.items():
        assert len(svc["profiles"]) == 1 and svc["profiles"][0] in MACHINES, name
    for machine in MACHINES:
        names = {n for n, s in services.items() if s["profiles"] == [machine]}
        assert names == {f"router-{machine}"} | ROLES[machine]


def _dockerfile_stages(path):
    text = path.read_text()
    return text, re.findall(r"^FROM\s+(\S+)(?:\s+AS\s+(\S+))?", text, flags=re.M | re.I)


def test_builds_point_at_dockerfiles_and_targets_that_exist():
    services = compose()["services"]
    built = {}
    for name, svc in services.items():
        b = svc.get("build")
        if b is None:
            continue
        assert (COMPOSE.parent / b["context"]).resolve() == ROOT
        df = ROOT / b["dockerfile"]
        assert df.is_file(), f"{name}: {df} missing"
        assert (df.parent / f"{df.name}.dockerignore").is_file(), f"{name}: no {df.name}.dockerignore"
        _, stages = _dockerfile_stages(df)
        if "target" in b:
            assert b["target"] in {s for _, s in stages}, f"{name}: no stage {b['target']} in {df.name}"
        for arg, value in (b.get("args") or {}).items():
            if arg == "EXTRAS":
                assert set(value.split(",")) <= extras(), f"{name}: unknown extras {value}"
        built[svc["image"]] = name
    for name, svc in services.items():
        assert svc["image"] in built, f"{name} uses {svc['image']}, which no service builds"


@pytest.mark.parametrize("df", sorted((DEPLOY / "docker").glob("*Dockerfile")), ids=lambda p: p.name)
def test_dockerfiles_copy_what_exists_and_pin_their_bases(df):
    text, stages = _dockerfile_stages(df)
    names = {s for _, s in stages if s}
    for base, _ in stages:
        assert base in names or (":" in base and not base.endswith(":latest")), f"unpinned base {base}"
    for src in re.findall(r"^COPY\s+(?!--from)(.+?)\s+\S+$", text, flags=re.M):
        for s in src.split():
            assert (ROOT / s).exists(), f"{df.name}: COPY {s} does not exist"
    for spec in re.findall(r'pip install "?\.\[([^\]"]+)\]', text):
        if "$" not in spec:
            assert set(spec.split(",")) <= extras(), f"{df.name}: unknown extras {spec}"
    for default in re.findall(r"^ARG EXTRAS=(\S+)", text, flags=re.M):
        assert set(default.split(",")) <= extras()
    for prog in re.findall(r'^CMD \["([\w-]+)"', text, flags=re.M):
        assert prog in console_scripts() or prog.startswith("--")
    if "torch==" in text:
        pin = re.search(r'"torch==([\d.]+)"', (ROOT / "pyproject.toml").read_text()).group(1)
        assert f"torch=={pin}" in text, "camera image installs another torch than pyproject pins"


def _program(command: list[str]) -> tuple[str, list[str]]:
    """The program a compose command runs (through chrt or sh -c) and its arguments."""
    if command[:2] == ["sh", "-c"]:
        command = shlex.split(command[2].replace("$$", "$"))
        if command[0] == "exec":
            command = command[1:]
    if command and command[0] == "chrt":
        command = command[1:]
        while command and (command[0].startswith("-") or command[0].isdigit()):
            command = command[1:]  # chrt's policy flag and priority
    return command[0], command[1:]


@pytest.mark.parametrize("name", list(compose()["services"]))
def test_service_commands_are_console_scripts_with_configs_that_exist(name):
    svc = compose()["services"][name]
    machine = svc["profiles"][0]
    assert svc["stop_signal"] == "SIGINT" and svc["restart"] == "on-failure"
    assert "/etc/handover:/etc/handover:ro" in svc["volumes"]
    command = svc["command"]
    if name.startswith("router-"):
        # the router image's entrypoint is `handover router`; compose passes its arguments
        assert command[0] == "--config"
        prog, args = "handover", ["router", *command]
    else:
        prog, args = _program(command)
    assert prog in console_scripts(), f"{name}: {prog} is not a console script of pyproject.toml"
    for p in etc_paths(" ".join(args)):
        assert etc_file(p, machine).is_file(), f"{name}: {p} has no source in deploy/ for {machine}"


def test_camera_services_get_the_gpu_and_control_gets_realtime_rights():
    services = compose()["services"]
    for name in ROLES["camera"]:
        (dev,) = services[name]["deploy"]["resources"]["reservations"]["devices"]
        assert dev["driver"] == "nvidia" and "gpu" in dev["capabilities"]
    control = services["control"]
    assert control["command"][:3] == ["chrt", "--fifo", "80"]
    assert "SYS_NICE" in control["cap_add"] and control["ulimits"]["rtprio"] >= 80
    assert control["cpuset"]
