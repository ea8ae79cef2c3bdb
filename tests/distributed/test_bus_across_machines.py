"""The deployment's bus across three network namespaces: crossing, access control, a cut link.

Each namespace is one machine running its router from the deployment's configs (tests/distributed/
netns.py). The probes are plain zenoh clients holding a service's identity, so these tests need
nothing of the pipeline; the handover and service-fault tests beside them do.
"""

from __future__ import annotations

import json

import pytest

pytestmark = pytest.mark.netns

PROBE = ["-m", "tests.distributed.probe"]


def _sub(cluster, machine, identity, key, seconds, name):
    out = cluster.workdir / f"{name}.json"
    p = cluster.python(machine, [*PROBE, "sub", "--config", str(cluster.config(machine, identity)),
                                 "--key", key, "--seconds", str(seconds), "--out", str(out)], name)
    assert p.wait_log("probe: ready"), p.log()
    return p, out


def _pub(cluster, machine, identity, keys, rate, seconds, name):
    args = [*PROBE, "pub", "--config", str(cluster.config(machine, identity)), "--rate", str(rate),
            "--seconds", str(seconds)]
    for k in keys:
        args += ["--key", k]
    return cluster.python(machine, args, name)


def test_messages_cross_from_the_camera_to_the_realtime_machine(cluster):
    sub, out = _sub(cluster, "realtime", "control", "handover/cellx/**", 4.0, "sub-realtime")
    pub = _pub(cluster, "camera", "perception",
               ["handover/cellx/perception/clouds", "handover/cellx/planner/command"], 20, 2.0, "pub-camera")
    assert pub.proc.wait(20) == 0, pub.log()
    assert sub.proc.wait(20) == 0, sub.log()
    got = json.loads(out.read_text())
    keys = {g[0] for g in got}
    assert "handover/cellx/perception/clouds" in keys, (sub.log(), [r.log() for r in cluster.routers.values()])
    # the perception identity's planner/command is dropped by the camera router's access control
    assert "handover/cellx/planner/command" not in keys
    assert len(got) >= 20


def test_planning_realtime_link_down_for_2s_stops_then_recovers(cluster):
    """Planner-side traffic to the realtime machine stops while the link is down, then resumes."""
    import time

    sub, out = _sub(cluster, "realtime", "control", "handover/celly/planner/command", 9.0, "sub-link")
    pub = _pub(cluster, "planning", "planner", ["handover/celly/planner/command"], 50, 7.0, "pub-link")
    assert pub.wait_log("probe: ready"), pub.log()
    time.sleep(2.0)
    t_down = time.time()
    cluster.link("planning", "realtime", up=False)
    time.sleep(2.0)
    cluster.link("planning", "realtime", up=True)
    t_up = time.time()
    assert pub.proc.wait(20) == 0, pub.log()
    assert sub.proc.wait(20) == 0, sub.log()
    got = json.loads(out.read_text())
    received = [g[3] for g in got]
    assert any(r < t_down for r in received), "nothing arrived before the cut"
    # nothing arrives while the cable is out
    assert not any(t_down + 0.05 < r < t_up - 0.05 for r in received), "messages crossed a downed link"
    # recovery: messages sent after the link came back arrive, promptly
    after = [g for g in got if g[2] > t_up + 0.5]
    assert len(after) > 20, f"no recovery after the link came back ({len(after)} messages)"
    seqs = {g[1] for g in got}
    lat = sorted((g[2], g[3] - g[2]) for g in got)  # (sent, latency)
    # from when on is every message fresh again (within the 200 ms command deadline)?
    stale_until = max((sent for sent, dt in lat if dt > 0.2), default=t_down)
    print(json.dumps({
        "figure": "planning-realtime link down 2 s (planner/command at 50 Hz)",
        "first_arrival_after_up_s": round(min(g[3] for g in got if g[3] > t_up) - t_up, 3),
        "fresh_again_after_up_s": round(max(0.0, stale_until - t_up), 3),
        "stale_deliveries_over_200ms": sum(1 for _, dt in lat if dt > 0.2),
        "lost": max(seqs) + 1 - len(seqs),
        "received": len(got),
    }))


def test_recorder_killed_mid_run_leaves_a_readable_file(cluster):
    """The recorder on the planning machine records the realtime machine's clock, then SIGKILL."""
    import time

    from common.recording import inspect

    mcap = cluster.workdir / "run.mcap"
    rec = cluster.python("planning", ["-m", "common.cli", "record", "--zenoh-config",
                                      str(cluster.config("planning", "recorder")), "--cell", "cellz",
                                      "-o", str(mcap)], "recorder")
    assert rec.wait_log("recording"), rec.log()
    pub = cluster.python("realtime", ["-m", "tests.distributed.clockpub", "--zenoh-config",
                                      str(cluster.config("realtime", "sim")), "--cell", "cellz",
                                      "--rate", "200", "--seconds", "8"], "clockpub")
    assert pub.wait_log("clockpub: ready"), pub.log()
    time.sleep(3.0)
    rec.proc.kill()
    rec.proc.wait()
    ins = inspect(mcap)
    clock = ins.channels.get("handover/cellz/clock")
    print(json.dumps({"figure": "recorder SIGKILL mid-run", "clock_messages_readable": clock.count if clock else 0,
                      "truncated": ins.truncated}))
    assert clock is not None and clock.count > 100, (ins, rec.log())
