"""Fixtures shared by the planner tests: one checker per module (it holds warm IK seeds and the
sphere model), a fresh planner per test."""

import pytest

from services.planner.checks import CheckParams, RobotChecker
from services.planner.config import PlannerConfig
from services.planner.planner import Planner


@pytest.fixture(scope="module")
def shared_checker():
    return RobotChecker(CheckParams())


@pytest.fixture
def planner(shared_checker):
    shared_checker._seeds.clear()
    return Planner(PlannerConfig(), checker=shared_checker)
