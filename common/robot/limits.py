"""Joint and Cartesian limits of the Franka arms: the numbers every safety check is made against.

Control (ruckig limits, its final clamp before a command leaves the process), the planner (IK
bounds, path checks), the sim's driver and the tests of the safety invariants (DESIGN.md) all
read them from here. The Panda (FER) values are libfranka's published limits (REFERENCES.md);
`FR3` holds Franka Research 3 values for when the real cell runs one (libfranka >= 0.10). Joint
ranges in panda.xml repeat PANDA.q_min/q_max; tests/robot/test_limits.py keeps the two equal.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "JointLimits",
    "PANDA",
    "FR3",
    "Q_MIN",
    "Q_MAX",
    "V_MAX",
    "A_MAX",
    "J_MAX",
    "TAU_MAX",
    "Q_HOME",
    "GRIPPER_WIDTH_MAX",
    "CARTESIAN_V_MAX",
    "CARTESIAN_A_MAX",
    "CARTESIAN_J_MAX",
    "ROTATION_V_MAX",
    "ROTATION_A_MAX",
    "ROTATION_J_MAX",
]


def _frozen(values: list[float]) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    array.setflags(write=False)  # shared module-level arrays: nobody may edit them in place
    return array


@dataclass(frozen=True, eq=False)  # eq=False: arrays make field-wise == ambiguous
class JointLimits:
    """Limits of one 7-joint Franka arm; arrays are read-only (7,), units rad, s, Nm, m."""

    name: str
    q_min: np.ndarray
    q_max: np.ndarray
    v_max: np.ndarray
    a_max: np.ndarray
    j_max: np.ndarray
    tau_max: np.ndarray
    q_home: np.ndarray
    cartesian_v_max: float  # m/s, translation of the end effector
    cartesian_a_max: float  # m/s^2
    cartesian_j_max: float  # m/s^3
    rotation_v_max: float  # rad/s
    rotation_a_max: float  # rad/s^2
    rotation_j_max: float  # rad/s^3
    gripper_width_max: float = 0.08  # m, Franka Hand opening
    source: str = field(default="", compare=False)

    @property
    def q_mid(self) -> np.ndarray:
        return 0.5 * (self.q_min + self.q_max)

    def within(self, q: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """True where every joint of q (..., 7) lies in [q_min + margin, q_max - margin]."""
        q = np.asarray(q, dtype=np.float64)
        return np.all((q >= self.q_min + margin) & (q <= self.q_max - margin), axis=-1)

    def clip(self, q: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """q (..., 7) clamped into the position limits shrunk by margin."""
        return np.clip(np.asarray(q, dtype=np.float64), self.q_min + margin, self.q_max - margin)


_HOME = [0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4]

PANDA = JointLimits(
    name="panda",
    q_min=_frozen([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]),
    q_max=_frozen([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]),
    v_max=_frozen([2.1750, 2.1750, 2.1750, 2.1750, 2.6100, 2.6100, 2.6100]),
    a_max=_frozen([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0]),
    j_max=_frozen([7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0]),
    tau_max=_frozen([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]),
    q_home=_frozen(_HOME),
    cartesian_v_max=1.7,
    cartesian_a_max=13.0,
    cartesian_j_max=6500.0,
    rotation_v_max=2.5,
    rotation_a_max=25.0,
    rotation_j_max=12500.0,
    source="libfranka 0.9 'Limits for Panda' (Franka Control Interface documentation)",
)

# Franka Research 3, after Franka's FCI documentation "Limits for Franka Research 3". The position
# and velocity figures were checked against several public sources that copy that table; the
# acceleration, jerk and Cartesian figures were NOT re-checked at the source when this was
# written. The FR3 also lowers the velocity limit near the position limits (libfranka's
# Robot::getUpperJointVelocityLimits), which a controller for it must apply on top of these.
# Check every figure against the documentation of the FR3 system version in use before relying
# on it on hardware; the system is developed against the Panda.
FR3 = JointLimits(
    name="fr3",
    q_min=_frozen([-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159]),
    q_max=_frozen([2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159]),
    v_max=_frozen([2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26]),
    a_max=_frozen([10.0] * 7),
    j_max=_frozen([5000.0] * 7),
    tau_max=_frozen([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]),
    q_home=_frozen(_HOME),
    cartesian_v_max=3.0,
    cartesian_a_max=9.0,
    cartesian_j_max=4500.0,
    rotation_v_max=2.5,
    rotation_a_max=17.0,
    rotation_j_max=8500.0,
    source="Franka FCI documentation, 'Limits for Franka Research 3' (values as published there)",
)

# Module-level names for the Panda, the robot this project drives.
Q_MIN = PANDA.q_min
Q_MAX = PANDA.q_max
V_MAX = PANDA.v_max
A_MAX = PANDA.a_max
J_MAX = PANDA.j_max
TAU_MAX = PANDA.tau_max
Q_HOME = PANDA.q_home
GRIPPER_WIDTH_MAX = PANDA.gripper_width_max
CARTESIAN_V_MAX = PANDA.cartesian_v_max
CARTESIAN_A_MAX = PANDA.cartesian_a_max
CARTESIAN_J_MAX = PANDA.cartesian_j_max
ROTATION_V_MAX = PANDA.rotation_v_max
ROTATION_A_MAX = PANDA.rotation_a_max
ROTATION_J_MAX = PANDA.rotation_j_max
