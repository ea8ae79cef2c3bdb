"""MCAP recording, reading and replay of the bus (DESIGN "Recording and replay").

- `Recorder`: subscribes to ``handover/<cell>/**`` and writes every sample to MCAP: one channel
  per key, message encoding ``msgpack``, schema encoding ``jsonschema`` (the pydantic model's
  JSON Schema), log time = receive time, publish time = the header stamp, zstd chunks. The
  zenoh callback only enqueues; a writer thread writes and flushes every `flush_s` so a SIGKILL
  loses at most that much.
- `read_messages`: yields `RecordedMessage`s in file order, including from a file whose writer
  was killed (it reads up to the last complete record).
- `replay`: publishes a file back onto the bus at its recorded pace (or `rate` times faster),
  republishing ``clock`` from the recorded stamps so services under test can run ``--sim-time``,
  and refusing the keys that move a robot unless `allow_actuation`.

CLI: ``handover record``, ``handover replay``, ``handover inspect`` (see common/cli.py) and the
``handover-recorder`` daemon.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import queue
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from mcap.records import Channel, Chunk, Message as McapMessage, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from common import codec
from common import messages as m
from common.bus import Bus
from common.errors import DecodeError, RecordingError
from common.keys import ACTUATING, message_type

log = logging.getLogger(__name__)


def _publish_stamp(data: bytes, fallback: int) -> int:
    """header.stamp_ns of an encoded message without validating the whole thing."""
    try:
        obj = codec._unpack(data)
        return int(obj["header"]["stamp_ns"])
    except (DecodeError, KeyError, TypeError, ValueError):
        return fallback


class Recorder:
    """Writes every sample under a key expression to an MCAP file."""

    def __init__(self, path: str | Path, bus: Bus, keys: list[str] | None = None,
                 flush_s: float = 0.5, max_queue: int = 20_000):
        self.path = Path(path)
        self.bus = bus
        self.flush_s = flush_s
        self._queue: queue.Queue = queue.Queue(maxsize=max_queue)
        self.dropped = 0
        self.written = 0
        self.counts: collections.Counter[str] = collections.Counter()
        self._stop = threading.Event()
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD, chunk_size=4 * 1024 * 1024)
        self._writer.start(profile="", library="handover")
        exprs = [bus.keys.key(k) for k in keys] if keys else [bus.keys.all()]
        self._subs = [bus.subscribe_raw(e, self._on_sample) for e in exprs]
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    # zenoh thread: copy the bytes out and enqueue. Nothing else.
    def _on_sample(self, sample) -> None:
        item = (str(sample.key_expr), time.time_ns(), sample.payload.to_bytes())
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    def _channel(self, key: str) -> int:
        cid = self._channels.get(key)
        if cid is not None:
            return cid
        try:
            suffix = self.bus.keys.suffix(key)
        except ValueError:
            suffix = key
        cls = message_type(suffix)
        schema_id = 0
        if cls is not None:
            schema_id = self._schemas.get(cls.__name__, 0)
            if not schema_id:
                schema = json.dumps(cls.model_json_schema()).encode()
                schema_id = self._writer.register_schema(cls.__name__, "jsonschema", schema)
                self._schemas[cls.__name__] = schema_id
        cid = self._writer.register_channel(key, "msgpack", schema_id, metadata={"suffix": suffix})
        self._channels[key] = cid
        return cid

    def _run(self) -> None:
        last_flush = time.monotonic()
        seq: collections.Counter[str] = collections.Counter()
        while True:
            try:
                key, t_ns, data = self._queue.get(timeout=0.05)
            except queue.Empty:
                key = None
            if key is not None:
                cid = self._channel(key)
                self._writer.add_message(cid, log_time=t_ns, data=data,
                                         publish_time=_publish_stamp(data, t_ns), sequence=seq[key])
                seq[key] += 1
                self.written += 1
                self.counts[key] += 1
            now = time.monotonic()
            if now - last_flush >= self.flush_s:
                self._writer.flush()
                last_flush = now
            if self._stop.is_set() and self._queue.empty():
                break

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        self._stop.set()
        self._thread.join(timeout=10)
        self._writer.finish()
        self._file.close()


@dataclass(frozen=True)
class RecordedMessage:
    key: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes
    schema: str

    def decode(self) -> m.Message:
        return codec.decode_any(self.data)


@dataclass
class ReadResult:
    truncated: bool = False
    error: str = ""


def read_messages(path: str | Path, keys: list[str] | None = None, result: ReadResult | None = None,
                  ) -> Iterator[RecordedMessage]:
    """Messages in file order. A file cut short (writer killed) yields what is complete."""
    p = Path(path)
    if not p.is_file():
        raise RecordingError(f"recording {p} does not exist")
    channels: dict[int, Channel] = {}
    schemas: dict[int, Schema] = {0: None}  # type: ignore[dict-item]
    result = result if result is not None else ReadResult()

    def wanted(key: str) -> bool:
        return not keys or any(key.endswith("/" + k) or key == k for k in keys)

    def emit(rec: McapMessage) -> RecordedMessage | None:
        ch = channels.get(rec.channel_id)
        if ch is None or not wanted(ch.topic):
            return None
        sc = schemas.get(ch.schema_id)
        return RecordedMessage(ch.topic, rec.log_time, rec.publish_time, rec.data, sc.name if sc else "")

    def handle(rec) -> Iterator[RecordedMessage]:
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            channels[rec.id] = rec
        elif isinstance(rec, McapMessage):
            out = emit(rec)
            if out is not None:
                yield out
        elif isinstance(rec, Chunk):
            for sub in breakup_chunk(rec):
                yield from handle(sub)

    with open(p, "rb") as f:
        reader = StreamReader(f, skip_magic=False, record_size_limit=1 << 31)
        try:
            for rec in reader.records:
                yield from handle(rec)
        except Exception as exc:  # noqa: BLE001
            # A killed writer leaves a partial record and no footer: everything before it stands.
            result.truncated = True
            result.error = f"{type(exc).__name__}: {exc}"


@dataclass
class ChannelStats:
    key: str
    schema: str
    count: int = 0
    bytes: int = 0
    first_ns: int = 0
    last_ns: int = 0

    @property
    def rate_hz(self) -> float:
        span = (self.last_ns - self.first_ns) * 1e-9
        return (self.count - 1) / span if span > 0 and self.count > 1 else 0.0


@dataclass
class Inspection:
    path: str
    channels: dict[str, ChannelStats] = field(default_factory=dict)
    truncated: bool = False
    error: str = ""

    @property
    def start_ns(self) -> int:
        return min((c.first_ns for c in self.channels.values()), default=0)

    @property
    def end_ns(self) -> int:
        return max((c.last_ns for c in self.channels.values()), default=0)

    def to_dict(self) -> dict:
        return {
            "path": self.path,
            "truncated": self.truncated,
            "duration_s": (self.end_ns - self.start_ns) * 1e-9,
            "channels": {k: {"schema": c.schema, "count": c.count, "bytes": c.bytes,
                             "rate_hz": round(c.rate_hz, 2)} for k, c in sorted(self.channels.items())},
        }


def inspect(path: str | Path) -> Inspection:
    res = ReadResult()
    out = Inspection(str(path))
    for msg in read_messages(path, result=res):
        st = out.channels.get(msg.key)
        if st is None:
            st = out.channels[msg.key] = ChannelStats(msg.key, msg.schema, first_ns=msg.log_time_ns)
        st.count += 1
        st.bytes += len(msg.data)
        st.last_ns = msg.log_time_ns
    out.truncated, out.error = res.truncated, res.error
    return out


def replay(path: str | Path, bus: Bus, rate: float = 1.0, keys: list[str] | None = None,
           loop: bool = False, allow_actuation: bool = False, stop: threading.Event | None = None,
           clock_hz: float = 250.0, progress: bool = False) -> int:
    """Publish a recording onto `bus`; returns the number of messages published."""
    if rate <= 0:
        raise RecordingError("replay rate must be positive")
    blocked = tuple(bus.keys.key(k) for k in ACTUATING)
    if keys and not allow_actuation:
        refused = [k for k in keys if bus.keys.key(k) in blocked]
        if refused:
            raise RecordingError(f"replay refuses the actuating keys {refused}: they move a robot. "
                                 "Pass --allow-actuation if that is really what you want.")
    stop = stop or threading.Event()
    pubs: dict[str, object] = {}
    clock_pub = bus.publisher("clock", m.Clock)
    sent = 0
    while True:
        msgs = list(read_messages(path, keys))
        if not msgs:
            raise RecordingError(f"{path} holds no messages to replay")
        has_clock = any(mm.key.endswith("/clock") for mm in msgs)
        t0_log = msgs[0].log_time_ns
        t0_wall = time.monotonic_ns()
        sim_t = 0
        next_clock_wall = 0
        for i, mm in enumerate(msgs):
            if stop.is_set():
                return sent
            suffix = mm.key.split("/", 2)[-1] if mm.key.count("/") >= 2 else mm.key
            key = bus.keys.key(suffix)  # replay into the bus's own cell
            if key in blocked and not allow_actuation:
                continue
            due = t0_wall + int((mm.log_time_ns - t0_log) / rate)
            while True:
                now = time.monotonic_ns()
                if not has_clock and sim_t and now >= next_clock_wall:
                    clock_pub.put(m.Clock(header=m.Header(stamp_ns=sim_t), rtf=rate))
                    next_clock_wall = now + int(1e9 / clock_hz)
                if now >= due:
                    break
                time.sleep(min((due - now) * 1e-9, 1.0 / clock_hz))
            if not has_clock:
                sim_t = max(sim_t, mm.publish_time_ns)
                clock_pub.put(m.Clock(header=m.Header(stamp_ns=sim_t), rtf=rate))
            pub = pubs.get(key)
            if pub is None:
                pub = pubs[key] = bus.session.declare_publisher(key)
            pub.put(mm.data)
            sent += 1
            if progress and i % 200 == 0:
                print(f"\rreplayed {i + 1}/{len(msgs)}", end="", file=sys.stderr, flush=True)
        if progress:
            print(f"\rreplayed {len(msgs)}/{len(msgs)}", file=sys.stderr)
        if not loop:
            return sent


# --- CLI -------------------------------------------------------------------------------------


def add_bus_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cell", default="cell0", help="robot cell (keys under handover/<cell>/)")
    p.add_argument("--zenoh-config", metavar="FILE.json5", help="zenoh config (default: local peer)")


def record_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="handover record", description=(
        "Record every message under handover/<cell>/ (or only --keys) to an MCAP file until Ctrl-C.\n"
        "The file is flushed every --flush seconds, so a killed recorder leaves a readable file."),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("-o", "--output", required=True, help="MCAP file to write")
    p.add_argument("--keys", nargs="*", help="key suffixes to record (default: everything), e.g. camera/rgbd")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--flush", type=float, default=0.5, help="seconds between flushes (default 0.5)")
    add_bus_args(p)
    args = p.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    with Bus.open(args.zenoh_config, args.cell) as bus:
        bus.declare_health("recorder")
        rec = Recorder(args.output, bus, args.keys, flush_s=args.flush)
        print(f"recording {bus.keys.all() if not args.keys else args.keys} -> {args.output} (Ctrl-C to stop)",
              file=sys.stderr)
        from common.launch import LiveLine

        line = LiveLine(sys.stderr)  # rewritten in place on a terminal; a line per 10 s into a log
        t0 = time.monotonic()
        while not stop.wait(1.0):
            elapsed = time.monotonic() - t0
            if args.duration and elapsed >= args.duration:
                break
            line.show(f"{rec.written} messages, {len(rec.counts)} keys, {rec.dropped} dropped",
                      key=str(int(elapsed // 10)))
        rec.close()
        line.end()
        print(f"wrote {rec.written} messages to {args.output} ({rec.dropped} dropped)", file=sys.stderr)
    return 0


def recorder_main(argv: list[str] | None = None) -> int:
    """The handover-recorder daemon: `handover record` with a default file name under runs/."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if "-o" not in argv and "--output" not in argv:
        argv += ["-o", time.strftime("runs/recording-%Y%m%d-%H%M%S.mcap")]
    return record_main(argv)


def replay_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="handover replay", description=(
        "Publish a recording back onto the bus at its recorded pace (or --rate times faster).\n"
        "clock is replayed from the recorded stamps: run the services under test with --sim-time.\n"
        "Keys that move a robot (planner/command, robot/command, robot/gripper, control/estop) are\n"
        "skipped unless --allow-actuation."), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", help="MCAP file")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (default 1.0)")
    p.add_argument("--keys", nargs="*", help="only these key suffixes, e.g. camera/rgbd camera/body")
    p.add_argument("--loop", action="store_true", help="start over at the end")
    p.add_argument("--allow-actuation", action="store_true", help="also publish keys that move a robot")
    add_bus_args(p)
    args = p.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    try:
        with Bus.open(args.zenoh_config, args.cell) as bus:
            time.sleep(0.5)  # let peers connect before the first message
            n = replay(args.file, bus, args.rate, args.keys, args.loop, args.allow_actuation, stop, progress=True)
    except RecordingError as exc:
        print(f"handover replay: {exc}", file=sys.stderr)
        return 2
    print(f"published {n} messages", file=sys.stderr)
    return 0


def inspect_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="handover inspect",
                                description="Channels, schemas, counts, rates and time span of an MCAP file "
                                            "(also one whose writer was killed).")
    p.add_argument("file")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    try:
        ins = inspect(args.file)
    except RecordingError as exc:
        print(f"handover inspect: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(ins.to_dict()))
        return 0
    d = ins.to_dict()
    print(f"{d['path']}: {sum(c['count'] for c in d['channels'].values())} messages, "
          f"{d['duration_s']:.2f} s{' (truncated: writer was killed)' if ins.truncated else ''}")
    print(f"{'key':<44} {'schema':<18} {'count':>8} {'rate Hz':>9} {'MB':>9}")
    for k, c in d["channels"].items():
        print(f"{k:<44} {c['schema']:<18} {c['count']:>8} {c['rate_hz']:>9.2f} {c['bytes'] / 1e6:>9.2f}")
    return 0
