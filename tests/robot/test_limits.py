"""limits: Panda figures as published, FR3 alongside, read-only arrays, helpers."""

from __future__ import annotations

import numpy as np
import pytest

from common.robot import limits
from common.robot.limits import FR3, PANDA


def test_panda_values():
    np.testing.assert_allclose(limits.Q_MIN, [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
    np.testing.assert_allclose(limits.Q_MAX, [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
    np.testing.assert_allclose(limits.V_MAX, [2.175] * 4 + [2.61] * 3)
    np.testing.assert_allclose(limits.A_MAX, [15, 7.5, 10, 12.5, 15, 20, 20])
    np.testing.assert_allclose(limits.J_MAX, [7500, 3750, 5000, 6250, 7500, 10000, 10000])
    np.testing.assert_allclose(limits.TAU_MAX, [87] * 4 + [12] * 3)
    np.testing.assert_allclose(limits.Q_HOME, [0, -np.pi / 4, 0, -3 * np.pi / 4, 0, np.pi / 2, np.pi / 4])
    assert limits.GRIPPER_WIDTH_MAX == 0.08
    assert (limits.CARTESIAN_V_MAX, limits.CARTESIAN_A_MAX, limits.CARTESIAN_J_MAX) == (1.7, 13.0, 6500.0)
    assert limits.ROTATION_V_MAX == 2.5


def test_arrays_are_read_only_and_instances_frozen():
    with pytest.raises(ValueError):
        limits.Q_MIN[0] = 0.0
    with pytest.raises(AttributeError):
        PANDA.name = "x"  # type: ignore[misc]


@pytest.mark.parametrize("lim", [PANDA, FR3])
def test_consistency(lim):
    for arr in (lim.q_min, lim.q_max, lim.v_max, lim.a_max, lim.j_max, lim.tau_max, lim.q_home):
        assert arr.shape == (7,)
    assert np.all(lim.q_min < lim.q_max)
    assert lim.within(lim.q_home) and lim.within(lim.q_mid)
    assert lim.source


def test_within_and_clip():
    q = PANDA.q_max + 0.1
    assert not PANDA.within(q)
    np.testing.assert_allclose(PANDA.clip(q), PANDA.q_max)
    np.testing.assert_allclose(PANDA.clip(q, margin=0.01), PANDA.q_max - 0.01)
    batch = np.stack([PANDA.q_home, q])
    np.testing.assert_array_equal(PANDA.within(batch), [True, False])


def test_fr3_differs_from_panda():
    assert not np.allclose(FR3.q_min, PANDA.q_min)
    assert FR3.q_min[5] > 0.5  # FR3 joint 6 cannot reach below ~0.54 rad
