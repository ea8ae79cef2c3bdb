"""The daemon skeleton every service runs on: config, bus, clock, loop, health, metrics, signals.

A service subclasses `Service`, names its pydantic config model (a `ServiceConfig`), creates its
subscriptions and publishers in `setup()` and does one iteration of work in `step()`, which the
loop calls at ``config.rate_hz`` on the clock in use. `run_service` turns that into a CLI daemon:

    handover-perception --config perception.toml --set rate_hz=15 --sim-time

Config precedence: defaults < TOML file < ``--set key=value`` < dedicated flags. The process
declares a liveliness token ``health/<name>``, publishes ``metrics/<name>`` at 1 Hz and exits
cleanly within a second of SIGINT or SIGTERM. SIGUSR1 prints every thread's stack to stderr and
the daemon goes on (`faulthandler`): what to ask of a daemon that does not stop or answer.
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import logging
import os
import signal
import sys
import threading
import time
import tomllib
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from common import messages as m
from common.bus import Bus
from common.clock import Clock, Rate, SimClock, WallClock
from common.errors import ConfigError, HandoverError

log = logging.getLogger(__name__)


class ServiceConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    cell: str = Field(default="cell0", description="robot cell name: keys live under handover/<cell>/")
    zenoh_config: str | None = Field(default=None, description="zenoh JSON5 config; None = local peer default")
    rate_hz: float = Field(default=10.0, gt=0, description="rate of the service loop")
    sim_time: bool = Field(default=False, description="take time from handover/<cell>/clock")
    log_level: str = "INFO"


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text  # bare strings: --set device=cpu


def _set_dotted(data: dict, dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    for p in parts[:-1]:
        data = data.setdefault(p, {})
    data[parts[-1]] = value


def load_service_config(cls: type[BaseModel], path: str | Path | None, overrides: list[str]) -> BaseModel:
    """Defaults < TOML file < key=value overrides (values parsed as JSON when they parse)."""
    data: dict = {}
    if path is not None:
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ConfigError(f"config file {p} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {p} is not valid TOML: {exc}") from None
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set wants key=value, got {item!r}")
        key, value = item.split("=", 1)
        _set_dotted(data, key.strip(), _parse_value(value.strip()))
    try:
        return cls.model_validate(data)
    except ValidationError as exc:
        lines = [f"  {'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors()]
        raise ConfigError(f"invalid {cls.__name__} configuration:\n" + "\n".join(lines)) from None


class Metrics:
    """What a service reports on metrics/<name> each second."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.counters: dict[str, int] = {}
        self._latencies: list[float] = []
        self.future_stamp_max_ms = 0.0

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counters[name] = self.counters.get(name, 0) + n

    def latency_ms(self, value: float) -> None:
        with self._lock:
            self._latencies.append(float(value))
            if len(self._latencies) > 10_000:
                del self._latencies[:5_000]

    def future_stamp(self, ahead_ms: float) -> None:
        with self._lock:
            self.future_stamp_max_ms = max(self.future_stamp_max_ms, ahead_ms)

    def take_latencies(self) -> list[float]:
        with self._lock:
            out, self._latencies = self._latencies, []
            return out


class Service:
    """Base of every daemon. Subclasses set `name` and `Config` and implement `setup`/`step`."""

    name: ClassVar[str] = "service"
    Config: ClassVar[type[ServiceConfig]] = ServiceConfig

    def __init__(self, config: ServiceConfig, bus: Bus, clock: Clock):
        self.config = config
        self.bus = bus
        self.clock = clock
        self.metrics = Metrics()
        self.stop_event = threading.Event()
        self._steps = 0
        self._seq: dict[str, int] = {}

    # --- to override -----------------------------------------------------------------------
    def setup(self) -> None:
        """Declare subscriptions and publishers."""

    def step(self) -> None:
        """One iteration of the service's work, called at config.rate_hz."""

    def teardown(self) -> None:
        """Release resources; the bus closes after this."""

    # --- helpers ---------------------------------------------------------------------------
    def header(self, topic: str = "", frame_id: str = "base", source_stamp_ns: int | None = None) -> m.Header:
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        return self.clock.header(seq=seq, frame_id=frame_id, source_stamp_ns=source_stamp_ns)

    def age_s(self, msg: m.Message | None) -> float:
        """Seconds since msg's stamp on the clock in use (inf for None). Negative = from the future."""
        if msg is None:
            return float("inf")
        return (self.clock.now_ns() - msg.header.stamp_ns) * 1e-9

    def is_fresh(self, msg: m.Message | None, deadline_s: float, name: str = "") -> bool:
        """True when msg is younger than its deadline and not stamped > 5 ms in the future."""
        age = self.age_s(msg)
        if age < -0.005:
            self.metrics.future_stamp(-age * 1e3)
            self.metrics.count(f"future_{name or 'input'}")
            return False
        if age > deadline_s:
            if msg is not None:
                self.metrics.count(f"stale_{name or 'input'}")
            return False
        return True

    # --- loop ------------------------------------------------------------------------------
    def _metrics_message(self, loop_hz: float) -> m.ServiceMetrics:
        lat = self.metrics.take_latencies()
        subs = self.bus.subscriptions
        return m.ServiceMetrics(
            header=self.header("metrics"),
            service=self.name,
            loop_hz=loop_hz,
            latency_p50_ms=float(np.percentile(lat, 50)) if lat else None,
            latency_p99_ms=float(np.percentile(lat, 99)) if lat else None,
            received={s.suffix: s.received for s in subs},
            drops={s.suffix: s.drops for s in subs},
            decode_errors={s.suffix: s.decode_errors for s in subs},
            counters=dict(self.metrics.counters),
            future_stamp_max_ms=self.metrics.future_stamp_max_ms,
        )

    def _metrics_loop(self, pub) -> None:
        last_steps, last_t = 0, time.monotonic()
        while not self.stop_event.wait(1.0):
            now = time.monotonic()
            hz = (self._steps - last_steps) / max(now - last_t, 1e-6)
            last_steps, last_t = self._steps, now
            try:
                pub.put(self._metrics_message(hz))
            except Exception as exc:  # metrics must never take the service down
                log.warning("metrics publish failed: %s", exc)

    def on_clock_reset(self) -> None:
        """The clock went back (`Clock.epoch`): forget what belongs to the old timeline.

        Called from the loop thread before the next `step`. Services whose state carries over
        from frame to frame (grasping's refined set, the planner's task) override it.
        """

    def run(self) -> None:
        self.setup()
        self.bus.declare_health(self.name)
        metrics_pub = self.bus.publisher(f"metrics/{self.name}", m.ServiceMetrics)
        threading.Thread(target=self._metrics_loop, args=(metrics_pub,), daemon=True, name="metrics").start()
        rate = Rate(self.clock, self.config.rate_hz)
        epoch = self.clock.epoch
        try:
            while not self.stop_event.is_set():
                if self.clock.epoch != epoch:
                    epoch = self.clock.epoch
                    self.metrics.count("clock_resets")
                    log.info("the clock went back (a new sim world or a replay loop): state reset")
                    self.on_clock_reset()
                self.step()
                self._steps += 1
                if not rate.sleep(self.stop_event):
                    break
        finally:
            self.teardown()


def build_arg_parser(service_cls: type[Service]) -> argparse.ArgumentParser:
    doc = (sys.modules[service_cls.__module__].__doc__ or "").strip()
    parser = argparse.ArgumentParser(
        prog=f"handover-{service_cls.name}",
        description=doc,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Config keys (--set KEY=VALUE, or in the TOML file):\n" + _describe(service_cls.Config),
    )
    parser.add_argument("--config", metavar="FILE.toml", help="service config file (TOML)")
    parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                        help="override one config key (repeatable); dotted keys reach nested tables")
    parser.add_argument("--cell", help="robot cell name (keys under handover/<cell>/)")
    parser.add_argument("--zenoh-config", metavar="FILE.json5", help="zenoh session config (default: local peer)")
    parser.add_argument("--sim-time", action="store_true", default=None, help="use the sim's clock")
    parser.add_argument("--print-config", action="store_true", help="print the resolved config as JSON and exit")
    return parser


def _describe(cfg: type[BaseModel]) -> str:
    lines = []
    for name, field in cfg.model_fields.items():
        default = field.default if field.default_factory is None else field.default_factory()
        desc = f"  {field.description}" if field.description else ""
        lines.append(f"  {name} = {default!r}{desc}")
    return "\n".join(lines)


def resolve_config(service_cls: type[Service], args: argparse.Namespace, extra: dict | None = None) -> ServiceConfig:
    overrides = list(args.set)
    for key in ("cell", "zenoh_config"):
        val = getattr(args, key, None)
        if val is not None:
            overrides.append(f"{key}={json.dumps(val)}")
    if getattr(args, "sim_time", None):
        overrides.append("sim_time=true")
    for key, val in (extra or {}).items():
        if val is not None:
            overrides.append(f"{key}={json.dumps(val)}")
    return load_service_config(service_cls.Config, args.config, overrides)  # type: ignore[return-value]


def make_clock(bus: Bus, sim_time: bool) -> Clock:
    if not sim_time:
        return WallClock()
    clock = SimClock()
    bus.subscribe("clock", m.Clock, on_message=clock.feed)
    return clock


# A zenoh session's close can block for seconds (its close timeout is 10 s, e.g. with a peer
# link in trouble); a stopping daemon has about 1 s (systemd, the supervisor) and nothing of
# ours is left to flush by then, so the close gets this long and the process ends anyway.
BUS_CLOSE_TIMEOUT_S = 2.0


def _close_bus(bus: Bus, timeout_s: float) -> None:
    t0 = time.monotonic()
    done = threading.Thread(target=bus.close, daemon=True, name="bus-close")
    done.start()
    done.join(timeout_s)
    if done.is_alive():
        log.warning("the bus session did not close in %.1f s; exiting without it (peers see the link drop)", timeout_s)
    elif time.monotonic() - t0 > 0.5:
        log.info("the bus session closed in %.2f s", time.monotonic() - t0)


def run_service(
    service_cls: type[Service],
    argv: list[str] | None = None,
    parser: argparse.ArgumentParser | None = None,
    extra_from_args: callable = None,
) -> int:
    """CLI entry point of a daemon: parse flags, open the bus, run until SIGINT/SIGTERM.

    Returns an exit code only when the daemon never started (bad flags, bad config, no bus);
    after a run it ends the process itself (``os._exit``, see the end).
    """
    parser = parser or build_arg_parser(service_cls)
    args = parser.parse_args(argv)
    try:
        config = resolve_config(service_cls, args, extra_from_args(args) if extra_from_args else None)
    except HandoverError as exc:
        print(f"handover-{service_cls.name}: {exc}", file=sys.stderr)
        return 2
    if args.print_config:
        print(config.model_dump_json(indent=2))
        return 0
    logging.basicConfig(level=config.log_level.upper(), format=f"%(asctime)s {service_cls.name} %(levelname)s %(message)s")
    # a hung daemon's threads, on demand, even with the main thread stuck in a C call
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    try:
        bus = Bus.open(config.zenoh_config, config.cell)
    except HandoverError as exc:
        print(f"handover-{service_cls.name}: {exc}", file=sys.stderr)
        return 2
    stop_asked: list[float] = []
    try:
        clock = make_clock(bus, config.sim_time)
        service = service_cls(config, bus, clock)

        def on_signal(signum, frame):  # noqa: ARG001
            if not stop_asked:
                stop_asked.append(time.monotonic())
            service.stop_event.set()

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)
        code = 0
        try:
            service.run()
        except HandoverError as exc:
            log.error("%s", exc)
            code = 1
        if stop_asked:
            log.info("stopping: loop and teardown done in %.2f s", time.monotonic() - stop_asked[0])
    finally:
        _close_bus(bus, BUS_CLOSE_TIMEOUT_S)
    # The service has torn down and the session is closed. What is left is the interpreter's own
    # teardown, a garbage collection of every module (torch, MuJoCo, the caches) that took 2-3 s
    # for perception under load, past the 1 s a stopping daemon has (systemd, the supervisor).
    # Nothing of ours is left to flush but the log and the standard streams.
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
