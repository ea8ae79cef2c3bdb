"""Faults across the three machines (issue 10 item 6), with the whole pipeline running.

- SIGKILL of each service mid-approach: the arm is at rest within 0.5 s (sim time) with no limit
  violated (a dead control leaves it to the robot driver's own 50 ms hold), and once the
  service is restarted the handover completes.
- The planning-realtime link down for 2 s mid-approach: the arm stops, then the handover recovers.
- 10,000 malformed messages on every key, each sent with an identity allowed to put it (the
  access control drops everyone else's): no crash, no motion, every one counted.

Each test prints its figure as one JSON line (pytest -s shows it) for the README.
"""

from __future__ import annotations

import json
import os
import time

import pytest

from common.keys import TOPICS
from tests.distributed.pipeline import SERVICES, Pipeline, pipeline_opt_in, wait

pytestmark = [
    pytest.mark.netns,
    pytest.mark.slow,
    pipeline_opt_in,
]

SCENARIO = "systematic_banana_45"  # the CI scenario of tests/integration
TIMEOUT_S = float(os.environ.get("HANDOVER_NETNS_TIMEOUT", "600"))
REST = 0.01  # rad/s: every joint slower than this is at rest


def _stamp_at(pl: Pipeline, wall: float) -> int:
    """Sim time (ns) of the first robot state received after a wall-clock instant."""
    s = wait(lambda: next((x["s"] for x in pl.lines("state") if x["t"] >= wall), None), 60)
    assert s is not None, "no robot state after the fault:\n" + pl.logs()
    return s


def _at_rest_after(pl: Pipeline, s0: int, s1: int) -> float:
    """Seconds from s0 until the arm is at rest for good (until s1), in sim time."""
    window = [x for x in pl.lines("state") if s0 <= x["s"] <= s1]
    assert window, "no robot state between the fault and the recovery"
    moving = [x["s"] for x in window if x["dq"] >= REST]
    return (max(moving) - s0) * 1e-9 if moving else 0.0


def _first_rest_after(pl: Pipeline, s0: int) -> float | None:
    """Seconds from s0 until the arm first comes to rest (it may move again later)."""
    rest = [x["s"] for x in pl.lines("state") if x["s"] >= s0 and x["dq"] < REST]
    return (min(rest) - s0) * 1e-9 if rest else None


def _no_limit_violated(pl: Pipeline) -> None:
    assert all(x["ok"] for x in pl.lines("cmd")), "a joint command broke a Franka limit"
    assert all(x["ok"] for x in pl.lines("state")), "the arm left its position or velocity limits"


def _speed_before(pl: Pipeline, s0: int, window_ns: int = 100_000_000) -> float:
    """Fastest joint speed in the last 100 ms (sim) before the fault: was the arm moving at all?"""
    return max((x["dq"] for x in pl.lines("state") if s0 - window_ns <= x["s"] <= s0), default=0.0)


def _wait_moving(pl: Pipeline, since: float, speed: float = 0.05, timeout: float = 60.0) -> None:
    """Mid-approach means the arm moves: wait (bounded) for a joint faster than `speed`."""
    wait(lambda: any(x["dq"] > speed and x["t"] >= since for x in pl.lines("state")), timeout,
         give_up=lambda: pl.episode_end() is not None)


def _wait_sim_past(pl: Pipeline, s: int) -> None:
    assert wait(lambda: any(x["s"] >= s for x in pl.lines("state")), 120), "sim time stopped:\n" + pl.logs()


@pytest.mark.parametrize("victim", list(SERVICES))
def test_sigkill_mid_approach_arm_rests_then_handover_completes(cluster, pipeline, victim):
    pl = pipeline(f"nk{os.getpid()}{victim[:3]}")
    pl.start_all()
    pl.start_sim(SCENARIO, 0)
    approach = pl.wait_state("approach", TIMEOUT_S)
    assert approach, "never approached:\n" + pl.logs()
    _wait_moving(pl, approach["t"])
    t_kill = time.time()
    pl.procs[victim].proc.kill()
    pl.procs[victim].proc.wait()
    s0 = _stamp_at(pl, t_kill)
    _wait_sim_past(pl, s0 + 1_500_000_000)  # 1.5 s of sim time with the service dead
    s1 = max(x["s"] for x in pl.lines("state"))
    rest_s = _at_rest_after(pl, s0, s1)
    pl.start(victim)
    end = pl.wait_end(TIMEOUT_S)
    print(json.dumps({"figure": f"SIGKILL {victim} mid-approach", "speed_at_kill": round(_speed_before(pl, s0), 4),
                      "first_at_rest_after_s": _first_rest_after(pl, s0), "at_rest_for_good_after_s": round(rest_s, 3),
                      "handover_after_restart": bool(end and end["success"]),
                      "time_to_handover_s": end and end["time_s"]}))
    _no_limit_violated(pl)
    assert rest_s <= 0.5, f"arm still moving {rest_s:.3f} s after {victim} died"
    assert end is not None and end["success"], f"no handover after restarting {victim}: {end}\n" + pl.logs()


def test_planning_realtime_link_down_2s_mid_approach_stops_then_recovers(cluster, pipeline):
    pl = pipeline(f"nl{os.getpid()}")
    pl.start_all()
    pl.start_sim(SCENARIO, 0)
    approach = pl.wait_state("approach", TIMEOUT_S)
    assert approach, "never approached:\n" + pl.logs()
    _wait_moving(pl, approach["t"])
    t_down = time.time()
    cluster.link("planning", "realtime", up=False)
    time.sleep(2.0)
    s0 = _stamp_at(pl, t_down)
    s1 = max(x["s"] for x in pl.lines("state"))
    cluster.link("planning", "realtime", up=True)
    rest_s = _at_rest_after(pl, s0, s1)
    stopped = [x for x in pl.lines("control") if x["s"] >= s0 and x["state"] in ("stopping", "stopped")]
    end = pl.wait_end(TIMEOUT_S)
    print(json.dumps({"figure": "planning-realtime link down 2 s mid-approach",
                      "speed_at_cut": round(_speed_before(pl, s0), 4), "first_at_rest_after_s": _first_rest_after(pl, s0),
                      "at_rest_for_good_after_s": round(rest_s, 3), "sim_s_observed_down": round((s1 - s0) * 1e-9, 3),
                      "handover_after_recovery": bool(end and end["success"])}))
    _no_limit_violated(pl)
    assert stopped, "control never reported stopping while the planner was cut off"
    assert end is not None and end["success"], f"no handover after the link came back: {end}\n" + pl.logs()


# key -> (machine, identity) allowed to put it; the flood of each key comes from its owner
OWNER = {
    "clock": ("realtime", "sim"), "camera/rgbd": ("realtime", "sim"), "camera/body": ("realtime", "sim"),
    "robot/state": ("realtime", "sim"), "sim/episode": ("realtime", "sim"), "sim/truth": ("realtime", "sim"),
    "perception/clouds": ("camera", "perception"), "grasping/grasps": ("camera", "grasping"),
    "planner/command": ("planning", "planner"), "planner/status": ("planning", "planner"),
    "robot/command": ("realtime", "control"), "robot/gripper": ("realtime", "control"),
    "control/status": ("realtime", "control"), "control/estop": ("planning", "operator"),
}
FLOOD = 10_000


def test_malformed_flood_on_every_key_no_crash_no_motion_all_counted(cluster, pipeline):
    assert set(OWNER) == set(TOPICS)
    pl = pipeline(f"nf{os.getpid()}")
    pl.start_all()
    pl.start_sim(SCENARIO, 0)
    # flood while the arm waits at home, before anything is presented to it
    assert pl.wait_state("wait_home", TIMEOUT_S), "never reached wait_home:\n" + pl.logs()
    t0 = time.time()
    by_identity: dict[tuple[str, str], list[str]] = {}
    for key, who in OWNER.items():
        by_identity.setdefault(who, []).append(key)
    floods = []
    for (machine, identity), keys in by_identity.items():
        args = ["-m", "tests.distributed.flood", "--zenoh-config", str(cluster.config(machine, identity)),
                "--cell", pl.cell, "--count", str(FLOOD)]
        for k in keys:
            args += ["--key", k]
        floods.append(cluster.python(machine, args, f"{pl.cell}/flood-{identity}"))
    for f in floods:
        assert f.proc.wait(300) == 0, f.log()
    time.sleep(3.0)  # a metrics period and more
    t1 = time.time()
    dead = [n for n, p in pl.procs.items() if not p.alive()]
    assert dead == [], f"crashed under the flood: {dead}\n" + pl.logs()
    assert pl.wait_live(set(SERVICES), 10)
    motion = max((x["dq"] for x in pl.lines("state") if t0 <= x["t"] <= t1), default=0.0)

    def counted_now() -> dict[str, dict[str, int]]:
        errors: dict[str, dict[str, int]] = {}
        for x in pl.lines("metrics"):
            errors[x["service"]] = x["decode_errors"]
        return {svc: {k: n for k, n in errs.items() if k in TOPICS} for svc, errs in errors.items()}

    # a busy service (control's 250 Hz loop) works through its backlog of garbage after the
    # senders are done: wait, bounded, for the 1 Hz metrics to show the whole flood counted
    wait(lambda: all(n >= FLOOD for errs in counted_now().values() for n in errs.values()), 20)
    counted = counted_now()
    print(json.dumps({"figure": "10,000 malformed messages on every key", "max_joint_speed_during": motion,
                      "decode_errors": counted}))
    assert motion < REST or not [x for x in pl.lines("episode") if x["event"] == "presented" and x["t"] <= t1], \
        f"the arm moved ({motion:.3f} rad/s) under the flood"
    for svc, errs in counted.items():
        for key, n in errs.items():
            assert n >= FLOOD, f"{svc} counted {n} decode errors on {key}, fewer than the {FLOOD} sent"
