"""Readers shared by the static deploy tests: pyproject scripts, unit files, paths in deploy/."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

from tests.deploy.support import DEPLOY, ROOT

MACHINES = ("camera", "planning", "realtime")


def console_scripts() -> set[str]:
    return set(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"])


def extras() -> set[str]:
    return set(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"])


def handover_subcommands() -> set[str]:
    from common.cli import COMMANDS

    return set(COMMANDS)


def read_unit(path: Path) -> dict[str, list[tuple[str, str]]]:
    """systemd unit -> section -> [(key, value)] in order (keys may repeat, as in systemd)."""
    sections: dict[str, list[tuple[str, str]]] = {}
    current = None
    for line in path.read_text().splitlines():
        s = line.strip()
        if not s or s.startswith(("#", ";")):
            continue
        if s.startswith("[") and s.endswith("]"):
            current = sections.setdefault(s[1:-1], [])
            continue
        key, sep, value = s.partition("=")
        assert sep and current is not None, f"{path.name}: not a key=value line: {s!r}"
        current.append((key.strip(), value.strip()))
    return sections


def values(unit: dict, section: str, key: str) -> list[str]:
    return [v for k, v in unit.get(section, []) if k == key]


def etc_file(path: str, machine: str) -> Path | None:
    """Where a path under /etc/handover/ comes from in deploy/ for `machine`, or None."""
    if path.startswith("/etc/handover/zenoh/"):
        return DEPLOY / "zenoh" / machine / path.removeprefix("/etc/handover/zenoh/")
    if re.fullmatch(r"/etc/handover/[\w-]+\.toml", path):
        return DEPLOY / "etc" / path.removeprefix("/etc/handover/")
    return None


def etc_paths(text: str) -> list[str]:
    return re.findall(r"/etc/handover/[\w./-]+\.(?:json5|toml)", text)
