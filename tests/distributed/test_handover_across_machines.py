"""A simulated handover across three machines (network namespaces), each with its deploy config.

The deployment's routers (TLS, mutual authentication, access control) link the namespaces;
perception and grasping run on the camera machine, the planner on the planning machine, control
and the sim on the realtime machine (tests/distributed/pipeline.py). It runs by default (about
40 s); the fault tests beside it, which need the same working handover, are still opt-in
(HANDOVER_NETNS_PIPELINE=1: 5 of 6 pass, see README).
"""

from __future__ import annotations

import os

import pytest

pytestmark = [pytest.mark.netns, pytest.mark.slow]

SCENARIO = "systematic_banana_45"  # the CI scenario of tests/integration
EPISODE_TIMEOUT_S = float(os.environ.get("HANDOVER_NETNS_TIMEOUT", "600"))


def test_handover_succeeds_across_three_machines(pipeline):
    pl = pipeline(f"nx{os.getpid()}")
    pl.start_all()
    pl.start_sim(SCENARIO, 0)
    end = pl.wait_end(EPISODE_TIMEOUT_S)
    assert end is not None, "no episode end:\n" + pl.logs()
    assert end["success"], f"handover failed: {end}\n" + pl.logs()
    cmds = pl.lines("cmd")
    assert cmds and all(x["ok"] for x in cmds), "a joint command broke a Franka limit"
    # clouds and grasps crossed from the camera machine to the planner
    planner = [x for x in pl.lines("metrics") if x["service"] == "planner"]
    assert planner and planner[-1]["received"].get("perception/clouds", 0) > 0
    assert planner[-1]["received"].get("grasping/grasps", 0) > 0
