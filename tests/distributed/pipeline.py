"""The handover pipeline spread over the three namespaces of a `Cluster` (tests/distributed).

Placement is the deployment's (deploy/zenoh/generate.py PLACEMENT): perception and grasping on
the camera machine, the planner on the planning machine, control and the sim (camera, person and
robot driver) on the realtime machine. Each service runs with its own identity's client config;
every one takes time from the sim (--sim-time). An observer (`tests.distributed.watch`, with
the recorder identity) on the realtime machine writes what happened to a JSON-lines file.
"""

from __future__ import annotations

import json
import os
import re
import time

import pytest

from tests.distributed.netns import Cluster

SERVICES = {"perception": "camera", "grasping": "camera", "planner": "planning", "control": "realtime"}
ENV = {"MUJOCO_GL": "egl", "LP_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
# Seven processes of three machines share this host's cores: the sim runs slower than real time
# (its deadlines are in sim time) so that a small or busy CI machine still keeps up with it.
RTF = os.environ.get("HANDOVER_NETNS_RTF", "0.25")

# Each pipeline test is a whole simulated episode with seven processes and three routers on one
# host (minutes on a small CPU, and as sensitive to CPU starvation as the single-machine demo):
# opt-in, so the default test run stays within its budget.
pipeline_opt_in = pytest.mark.skipif(
    os.environ.get("HANDOVER_NETNS_PIPELINE") != "1",
    reason="whole-pipeline tests across namespaces are opt-in: set HANDOVER_NETNS_PIPELINE=1")


class Pipeline:
    def __init__(self, cluster: Cluster, cell: str, watch_on: str = "realtime"):
        self.c = cluster
        self.cell = cell
        self.own: list = []  # every process this pipeline started, restarted ones included
        self.procs = {}
        self.starts = {}
        self.sim = None
        # a folder per pipeline: tests sharing a cluster never read each other's files
        self.dir = cluster.workdir / cell
        self.dir.mkdir(parents=True, exist_ok=False)
        self.watch_file = self.dir / "watch.jsonl"
        # on the realtime machine by default: robot state and commands are seen where they happen,
        # also while a link to the other machines is down
        self.watcher = cluster.python(watch_on, ["-m", "tests.distributed.watch", "--zenoh-config",
                                                 str(cluster.config(watch_on, "recorder")), "--cell", cell,
                                                   "--out", str(self.watch_file)], f"{cell}/watch", ENV)
        self.own.append(self.watcher)
        if not wait(lambda: self.lines("ready"), 30):
            raise RuntimeError(f"watcher did not start:\n{self.watcher.log()}")

    # -- processes -------------------------------------------------------------------------------
    def start(self, name: str):
        machine = SERVICES[name]
        n = self.starts[name] = self.starts.get(name, 0) + 1
        p = self.c.python(machine, ["-m", f"services.{name}.service", "--zenoh-config",
                                    str(self.c.config(machine, name)), "--cell", self.cell, "--sim-time"],
                          f"{self.cell}/{name}-{n}", ENV)
        self.procs[name] = p
        self.own.append(p)
        return p

    def start_all(self, timeout: float = 180.0) -> None:
        for name in SERVICES:
            self.start(name)
        if not self.wait_live(set(SERVICES), timeout):
            raise RuntimeError("services not healthy across the machines:\n" + self.logs())

    def start_sim(self, scenario: str, seed: int = 0, *extra: str):
        self.sim = self.c.python("realtime", ["-m", "services.sim.service", "--zenoh-config",
                                              str(self.c.config("realtime", "sim")), "--cell", self.cell,
                                              "--scenario", scenario, "--seed", str(seed), "--episodes", "1",
                                              "--rtf", RTF, "--set", 'wait_for=["perception","grasping","planner","control"]',
                                              *extra], f"{self.cell}/sim", ENV)
        self.own.append(self.sim)
        return self.sim

    def close(self) -> None:
        """Stop what this pipeline started (the cluster and its routers stay up)."""
        for p in reversed(self.own):
            p.stop(timeout=5)

    def wait_live(self, names: set[str], timeout: float) -> bool:
        return bool(wait(lambda: any(names <= set(x["names"]) for x in self.lines("live")), timeout))

    # -- observations ----------------------------------------------------------------------------
    def lines(self, kind: str | None = None) -> list[dict]:
        if not self.watch_file.exists():
            return []
        out = []
        for raw in self.watch_file.read_text().splitlines():
            try:
                x = json.loads(raw)
            except json.JSONDecodeError:
                continue  # the line being written
            if kind is None or x["k"] == kind:
                out.append(x)
        return out

    def episode_end(self) -> dict | None:
        """The episode's end event as the observer received it, else as the sim logged it.

        The log is the fallback because sim/episode is published like every key (congestion
        control DROP, default priority), so on a saturated link camera frames can crowd it out.
        """
        ends = [x for x in self.lines("episode") if x["event"] == "end"]
        if ends:
            return {**ends[-1], "source": "bus"}
        if self.sim is None:
            return None
        found = re.findall(r"episode \d+ ended: success=(True|False) flags=\[([^\]]*)\] "
                           r"time_to_handover=(\S+) attempts=(\d+)", self.sim.log())
        if not found:
            return None
        ok, flags, t, attempts = found[-1]
        return {"event": "end", "success": ok == "True", "flags": re.findall(r"'(\w+)'", flags),
                "time_s": None if t == "None" else float(t), "attempts": int(attempts), "source": "sim log"}

    def wait_state(self, state: str, timeout: float) -> dict | None:
        return wait(lambda: next((x for x in self.lines("status") if x["state"] == state), None), timeout,
                    give_up=lambda: self.episode_end() is not None or (self.sim and not self.sim.alive()))

    def wait_end(self, timeout: float) -> dict | None:
        return wait(self.episode_end, timeout, give_up=lambda: self.sim is not None and not self.sim.alive())

    def logs(self, tail: int = 2500) -> str:
        parts = []
        for p in [*self.c.routers.values(), *self.own]:
            parts.append(f"--- {p.log_path.name}\n{p.log()[-tail:]}")
        return "\n".join(parts)


def wait(predicate, timeout: float, interval: float = 0.2, give_up=None):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = predicate()
        if v:
            return v
        if give_up is not None and give_up():
            time.sleep(1.0)  # what the process said last may still be in flight
            return predicate() or None
        time.sleep(interval)
    return None
