"""Every key expression of the bus, built from the cell name (DESIGN.md, "Bus contract").

Services never write key strings by hand: ``Keys("cell0").rgbd`` is
``handover/cell0/camera/rgbd``. `TOPICS` maps each key suffix to its message type, which
`handover echo`, replay and the recorder use to decode any key.
"""

from __future__ import annotations

from dataclasses import dataclass

from common import messages as m

ROOT = "handover"

# key suffix under handover/<cell>/ -> message type
TOPICS: dict[str, type[m.Message]] = {
    "clock": m.Clock,
    "camera/rgbd": m.RgbdFrame,
    "camera/body": m.BodyFrame,
    "perception/clouds": m.HandObjectClouds,
    "grasping/grasps": m.GraspSet,
    "planner/command": m.MotionCommand,
    "planner/status": m.TaskStatus,
    "robot/state": m.RobotState,
    "robot/command": m.JointCommand,
    "robot/gripper": m.GripperCommand,
    "control/status": m.ControlStatus,
    "control/estop": m.Estop,
    "sim/episode": m.EpisodeEvent,
    "sim/truth": m.GroundTruth,
}
METRICS_PREFIX = "metrics/"
HEALTH_PREFIX = "health/"

# Keys that move a robot: replay refuses to publish them unless told to (DESIGN, Recording).
ACTUATING = ("planner/command", "robot/command", "robot/gripper", "control/estop")


# Quality of service per key suffix: (priority, congestion control, express), zenoh's names.
# Rare messages that must not be lost (episode events, status, estop) block briefly rather than
# drop; the control loop's streams get the highest priorities so camera frames sharing a link
# never crowd them out; bulk sensor data is low priority and may drop under congestion.
# Express (send at once, one tx batch per message) suits the rare and the latency-critical
# keys. robot/state is neither rare nor alone: at 250-1000 Hz an express state takes a whole
# batch of the 16 in a link's queue, and a tx task stalled for 16 ms on a busy machine drops
# the next ones (bench/bus.py lost 67 of 60,000 that way); non-express states share batches,
# hundreds to a batch, and none was lost, at the same median latency (bench/README.md, bus).
QOS: dict[str, tuple[str, str, bool]] = {
    "control/estop": ("REAL_TIME", "BLOCK", True),
    "robot/command": ("REAL_TIME", "DROP", True),
    "robot/gripper": ("REAL_TIME", "BLOCK", True),
    "robot/state": ("INTERACTIVE_HIGH", "DROP", False),
    "planner/command": ("INTERACTIVE_HIGH", "DROP", True),
    "clock": ("INTERACTIVE_HIGH", "DROP", True),
    "planner/status": ("INTERACTIVE_LOW", "BLOCK", True),
    "control/status": ("INTERACTIVE_LOW", "BLOCK", True),
    "sim/episode": ("INTERACTIVE_LOW", "BLOCK", True),
    "camera/rgbd": ("DATA_LOW", "DROP", False),
    "sim/truth": ("DATA_LOW", "DROP", False),
}
DEFAULT_QOS = ("DATA", "DROP", True)


@dataclass(frozen=True)
class Keys:
    cell: str = "cell0"

    def __post_init__(self) -> None:
        if not self.cell or any(c in self.cell for c in "/*$?#"):
            raise ValueError(f"cell name {self.cell!r} must be a single key chunk without wildcards")

    @property
    def root(self) -> str:
        return f"{ROOT}/{self.cell}"

    def key(self, suffix: str) -> str:
        return f"{self.root}/{suffix}"

    def suffix(self, key: str) -> str:
        """handover/cell0/camera/rgbd -> camera/rgbd"""
        prefix = self.root + "/"
        if not key.startswith(prefix):
            raise ValueError(f"key {key!r} is not under {prefix}")
        return key[len(prefix):]

    def all(self) -> str:
        return f"{self.root}/**"

    def metrics(self, service: str) -> str:
        return self.key(METRICS_PREFIX + service)

    def health(self, service: str) -> str:
        return self.key(HEALTH_PREFIX + service)

    clock = property(lambda self: self.key("clock"))
    rgbd = property(lambda self: self.key("camera/rgbd"))
    body = property(lambda self: self.key("camera/body"))
    clouds = property(lambda self: self.key("perception/clouds"))
    grasps = property(lambda self: self.key("grasping/grasps"))
    command = property(lambda self: self.key("planner/command"))
    task_status = property(lambda self: self.key("planner/status"))
    robot_state = property(lambda self: self.key("robot/state"))
    joint_command = property(lambda self: self.key("robot/command"))
    gripper_command = property(lambda self: self.key("robot/gripper"))
    control_status = property(lambda self: self.key("control/status"))
    estop = property(lambda self: self.key("control/estop"))
    episode = property(lambda self: self.key("sim/episode"))
    truth = property(lambda self: self.key("sim/truth"))


def message_type(suffix: str) -> type[m.Message] | None:
    """The message type carried on a key suffix (metrics/* included), or None."""
    if suffix.startswith(METRICS_PREFIX):
        return m.ServiceMetrics
    return TOPICS.get(suffix)
