"""Scenarios of the simulated cell: one TOML data file per case, under services/sim/scenarios/.

A scenario says which object the giver holds and how (grip, hand orientation), how the giver
behaves (rotate the object once the robot moves, pull back and offer again), whether the bin
with clutter stands beside the handover zone, and the episode timeout. Everything random (hand
size, skin, sleeve, exact poses, tremor, clutter layout, sensor noise) is drawn from the seed,
so a (scenario, seed) pair is one reproducible world.

    name = "systematic_banana_45"       # defaults to the file name
    description = "..."
    group = "systematic"                # systematic | household_a | household_b | clutter | bare_hand | user
    object = "banana"                   # a name in services.sim.objects.OBJECTS; "" = bare hand
    grip = "auto"                       # auto or a grip of services.sim.human (pinch_top, side, ...)
    hand_angle_deg = 45.0               # hand orientation while presenting (0 flat, 45, 90)
    rotate_deg = 0.0                    # extra rotation once the robot starts moving (0 -> 45 / 90)
    pullback = false                    # pull the object back once and offer it again
    clutter = 0                         # objects in the bin beside the handover zone (0 = no bin)
    timeout_s = 30.0                    # after the hand is presented
    [giver]                             # further GiverScript parameters (optional)

`handover-sim --list` prints them; `--scenario NAME` picks one and `--scenario PATH.toml` takes
a file from anywhere.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from common.errors import ConfigError

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
GROUPS = ("systematic", "household_a", "household_b", "clutter", "bare_hand", "user")


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str = ""
    group: str = "user"
    object: str | None = None
    grip: str = "auto"
    hand_angle_deg: float = 0.0
    rotate_deg: float = 0.0
    pullback: bool = False
    clutter: int = 0
    timeout_s: float = 30.0
    giver: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None

    @property
    def bare_hand(self) -> bool:
        return self.object is None

    def with_object(self, obj: str) -> "Scenario":
        """The same case with another object (`--object`)."""
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        values["object"] = obj
        return Scenario(**values)


def _from_dict(data: dict[str, Any], name: str, path: Path | None) -> Scenario:
    known = {f.name for f in fields(Scenario)} - {"path"}
    unknown = set(data) - known
    if unknown:
        raise ConfigError(f"scenario {name}: unknown keys {sorted(unknown)}; known keys are {sorted(known)}")
    data = dict(data)
    data.setdefault("name", name)
    obj = data.get("object")
    data["object"] = obj or None
    group = data.get("group", "user")
    if group not in GROUPS:
        raise ConfigError(f"scenario {name}: group {group!r} is not one of {GROUPS}")
    for key in ("hand_angle_deg", "rotate_deg", "timeout_s"):
        if key in data:
            data[key] = float(data[key])
    if data.get("timeout_s", 30.0) <= 0:
        raise ConfigError(f"scenario {name}: timeout_s must be positive")
    if int(data.get("clutter", 0)) < 0:
        raise ConfigError(f"scenario {name}: clutter must be >= 0")
    if not isinstance(data.get("giver", {}), dict):
        raise ConfigError(f"scenario {name}: [giver] must be a table")
    return Scenario(path=path, **data)


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A scenario by name (a file in SCENARIO_DIR) or by path to a TOML file."""
    p = Path(name_or_path)
    if p.suffix != ".toml":
        p = SCENARIO_DIR / f"{name_or_path}.toml"
    if not p.is_file():
        names = ", ".join(list_scenarios()[:8])
        raise ConfigError(
            f"no scenario {str(name_or_path)!r} (looked for {p}); run `handover-sim --list` "
            f"for the known ones (e.g. {names}, ...) or pass a path to a TOML file"
        )
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"scenario file {p} is not valid TOML: {exc}") from None
    return _from_dict(data, p.stem, p)


def list_scenarios() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))
