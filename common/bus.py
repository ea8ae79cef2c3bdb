"""One zenoh session per process, with typed publishers and subscribers (DESIGN "Bus contract").

Every service, tool and test talks to the bus through `Bus`: it opens the session from a JSON5
file (or the built-in local default), builds keys under ``handover/<cell>/`` and encodes or
decodes `common.messages` models with `common.codec`.

The local default is peer mode with multicast scouting off: every process tries to listen on
one well-known loopback port (``LOCAL_PORT``) and on an ephemeral one, and connects to the
well-known one; gossip then links all peers directly. Whoever holds the well-known port can die:
the others keep their links and re-connect to whoever takes the port next. No router, and no
traffic leaves the machine.

Large payloads (a raw 1280x720 RgbdFrame is ~4.6 MB) cross between the local processes through
shared memory: `local_config` turns on zenoh's implicit SHM transport optimisation, which copies
every payload of `SHM_THRESHOLD` bytes or more into a pool in /dev/shm and sends only a small
reference over the loopback link (see `local_config` for why and what falls back to the network).

Subscriber callbacks run on zenoh's threads: they only decode and store the latest message (or
append to a bounded queue) and count what they drop, so a slow service never stalls a session.
"""

from __future__ import annotations

import collections
import json
import logging
import threading
import time
from pathlib import Path
from typing import Callable, Generic, TypeVar

import zenoh

from common import codec
from common.errors import ConfigError, DecodeError
from common.keys import DEFAULT_QOS, QOS, Keys
from common.messages import Message

log = logging.getLogger(__name__)
M = TypeVar("M", bound=Message)

LOCAL_PORT = 7447
# CONNECTION_TO_SELF is logged as an error whenever a peer holding the well-known port dials it.
ZENOH_LOG_DEFAULT = "error,zenoh_transport::unicast::establishment::open=off,zenoh::api::session=off"
_log_started = False


# Shared memory for large payloads, on the local default only (see local_config): zenoh's
# defaults, made explicit. The pool holds three raw 720p RgbdFrames. A larger one sends fewer
# frames over the TCP fallback, but a subscriber keeps a dead publisher's pool mapped (and in
# /dev/shm) until it exits itself, so a long `handover eval`, which starts a sim per episode,
# holds one pool per episode it has run (zenoh 1.10.2; 64 MiB pools reached 900 MB in 10 minutes).
SHM_POOL_BYTES = 16 * 1024 * 1024
SHM_THRESHOLD = 3072  # payloads of this many bytes or more go through SHM
# Batches per priority in each link's tx queue (zenoh's default 2, its maximum 16), for the
# priorities of the 1 kHz streams (REAL_TIME, INTERACTIVE_HIGH) and of camera frames (DATA_LOW).
TX_QUEUE_BATCHES = 16


def local_config(port: int = LOCAL_PORT, shm: bool = True) -> dict:
    """The single-machine default: peer mode on loopback, no multicast, gossip on.

    Transport tuning, measured with bench/bus.py (bench/README.md, "bus"):

    - Shared memory (``shm``): zenoh's ``transport_optimization`` copies every payload of at
      least `SHM_THRESHOLD` bytes into a `SHM_POOL_BYTES` pool and sends a reference, so a 30 FPS
      raw 720p camera (~140 MB/s) no longer goes through TCP, zenoh's fragmentation and the
      receiver's defragmentation. zenoh negotiates it per link: a peer that cannot map this
      machine's /dev/shm (another host) or has SHM off gets the same payload over its link, and
      so does every peer for a payload published while the pool is full (the receivers still hold
      the earlier ones) and, with zenoh 1.10.2, for a publisher's first large payload. The
      deploy/ configs keep SHM off on purpose (it would bypass the routers' TLS links and access
      control); only this local default turns it on. The pool is a file in /dev/shm (tmpfs): in
      a container with docker's 64 MB default /dev/shm, pass ``shm=False`` or enlarge it.
    - Tx queues: an express publisher (`Bus.publisher`'s default) takes a whole batch per
      message, so zenoh's default queue of 2 batches holds two 1 kHz RobotStates; when the link's
      tx task has not written them out within ``wait_before_drop`` (1 ms; a busy 2-core machine
      delays it that long all the time) the next ones are dropped. 16 batches ride out 16 ms of
      that without blocking the publisher; ``wait_before_drop`` stays at zenoh's 1 ms so a DROP
      publisher never blocks longer than it did.
    """
    conf: dict = {
        "mode": "peer",
        "listen": {"endpoints": [f"tcp/127.0.0.1:{port}", "tcp/127.0.0.1:0"], "exit_on_failure": False},
        "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"], "exit_on_failure": False, "timeout_ms": -1},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}},
        "transport": {
            "link": {"tx": {"queue": {"size": {p: TX_QUEUE_BATCHES for p in
                                               ("real_time", "interactive_high", "data_low")}}}},
            "shared_memory": {
                "enabled": shm,
                "transport_optimization": {"enabled": shm, "pool_size": SHM_POOL_BYTES,
                                           "message_size_threshold": SHM_THRESHOLD},
            },
        },
    }
    return conf


def load_config(path: str | Path | None) -> zenoh.Config:
    """A zenoh config from a JSON5 file, or the local default when path is None."""
    if path is None:
        return zenoh.Config.from_json5(json.dumps(local_config()))
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"zenoh config {p} does not exist; pass --zenoh-config with a JSON5 file "
                          "from deploy/zenoh/ or leave it out for the local default")
    try:
        return zenoh.Config.from_file(str(p))
    except Exception as exc:  # zenoh raises ZError with the parser's message
        raise ConfigError(f"zenoh config {p} is not valid: {exc}") from None


def init_zenoh_log() -> None:
    """zenoh's own log to stderr; RUST_LOG overrides the filter (e.g. RUST_LOG=debug)."""
    global _log_started
    if not _log_started:
        zenoh.init_log_from_env_or(ZENOH_LOG_DEFAULT)
        _log_started = True


class Counter:
    """Thread-safe named counters (received, decode errors, drops) for metrics."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.values: dict[str, int] = collections.defaultdict(int)

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.values[name] += n

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.values)


class Subscription(Generic[M]):
    """Latest value (queue=1) or a bounded FIFO of decoded messages of one key."""

    def __init__(self, suffix: str, cls: type[M], queue: int, on_message: Callable[[M], None] | None):
        self.suffix = suffix
        self.cls = cls
        self._queue: collections.deque[M] = collections.deque(maxlen=max(1, queue))
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._latest: M | None = None
        self._on_message = on_message
        self.received = 0
        self.decode_errors = 0
        self.drops = 0
        self.last_error: str = ""
        self._last_error_log = 0.0
        self._zsub = None

    # Runs on a zenoh thread: decode, store, count. Nothing heavy.
    def _callback(self, sample: zenoh.Sample) -> None:
        try:
            msg = codec.decode(sample.payload.to_bytes(), self.cls)
        except DecodeError as exc:
            with self._lock:
                self.decode_errors += 1
                self.last_error = str(exc)
            now = time.monotonic()
            if now - self._last_error_log > 1.0:  # at most once a second per key
                self._last_error_log = now
                log.warning("dropped a bad message on %s: %s", self.suffix, exc)
            return
        with self._cond:
            self.received += 1
            if len(self._queue) == self._queue.maxlen:
                self.drops += 1
            self._queue.append(msg)
            self._latest = msg
            self._cond.notify_all()
        if self._on_message is not None:
            self._on_message(msg)

    def latest(self) -> M | None:
        """The newest message received, kept (None before the first)."""
        with self._lock:
            return self._latest

    def take(self) -> M | None:
        """The newest message if it was not taken yet, else None."""
        with self._lock:
            if not self._queue:
                return None
            msg = self._queue[-1]
            self._queue.clear()
            return msg

    def forget(self) -> None:
        """Drop the latest and the queued messages (their producer died: they are stale now)."""
        with self._lock:
            self._latest = None
            self._queue.clear()

    def drain(self) -> list[M]:
        """Every queued message in arrival order (queue > 1), emptying the queue."""
        with self._lock:
            out = list(self._queue)
            self._queue.clear()
            return out

    def wait(self, timeout: float) -> M | None:
        """Block until a new message is queued (tests and tools), then take it."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not self._queue:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
            msg = self._queue[-1]
            self._queue.clear()
            return msg

    def counters(self) -> dict[str, int]:
        with self._lock:
            return {"received": self.received, "decode_errors": self.decode_errors, "drops": self.drops}


class Publisher(Generic[M]):
    """Typed publisher with the key's quality of service from `common.keys.QOS`."""

    def __init__(self, session: zenoh.Session, key: str, cls: type[M], express: bool | None = None,
                 suffix: str = ""):
        self.key = key
        self.cls = cls
        self.sent = 0
        priority, congestion, key_express = QOS.get(suffix, DEFAULT_QOS)
        express = key_express if express is None else express
        self._pub = session.declare_publisher(
            key,
            priority=getattr(zenoh.Priority, priority),
            congestion_control=getattr(zenoh.CongestionControl, congestion),
            express=express,
        )

    def put(self, msg: M) -> None:
        if not isinstance(msg, self.cls):
            raise TypeError(f"{self.key} carries {self.cls.__name__}, not {type(msg).__name__}")
        self._pub.put(codec.encode(msg))
        self.sent += 1

    def put_bytes(self, data: bytes) -> None:
        """Raw bytes, for replay and fault tests only."""
        self._pub.put(data)
        self.sent += 1

    def undeclare(self) -> None:
        self._pub.undeclare()


class Bus:
    """The process's zenoh session, scoped to one cell."""

    def __init__(self, session: zenoh.Session, cell: str = "cell0"):
        self.session = session
        self.keys = Keys(cell)
        self.subscriptions: list[Subscription] = []
        self.publishers: list[Publisher] = []
        self._tokens: list = []
        self._health_subs: list = []

    @classmethod
    def open(cls, zenoh_config: str | Path | dict | None = None, cell: str = "cell0") -> "Bus":
        init_zenoh_log()
        if isinstance(zenoh_config, dict):
            conf = zenoh.Config.from_json5(json.dumps(zenoh_config))
        else:
            conf = load_config(zenoh_config)
        return cls(zenoh.open(conf), cell)

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for tok in self._tokens:
            try:
                tok.undeclare()
            except Exception:
                pass
        self._tokens.clear()
        try:
            self.session.close()
        except Exception:
            pass

    def subscribe(
        self, suffix: str, cls: type[M], queue: int = 1, on_message: Callable[[M], None] | None = None
    ) -> Subscription[M]:
        sub: Subscription[M] = Subscription(suffix, cls, queue, on_message)
        sub._zsub = self.session.declare_subscriber(self.keys.key(suffix), sub._callback)
        self.subscriptions.append(sub)
        return sub

    def publisher(self, suffix: str, cls: type[M], express: bool | None = None) -> Publisher[M]:
        """Typed publisher on <cell>/<suffix>; express None = the key's QOS entry."""
        pub: Publisher[M] = Publisher(self.session, self.keys.key(suffix), cls, express, suffix)
        self.publishers.append(pub)
        return pub

    def subscribe_raw(self, key_expr: str, callback: Callable[[zenoh.Sample], None]):
        """Undecoded samples on any key expression (recorder, topics)."""
        return self.session.declare_subscriber(key_expr, callback)

    def declare_health(self, service: str):
        """A liveliness token under health/<service>: it vanishes when the process dies."""
        tok = self.session.liveliness().declare_token(self.keys.health(service))
        self._tokens.append(tok)
        return tok

    def watch_health(self, on_change: Callable[[str, bool], None]):
        """Call on_change(service, alive) on a zenoh thread whenever a health token appears or
        vanishes. A killed process's token vanishes as soon as its session's link closes (a
        SIGKILL closes the TCP link at once; a dead machine only when the link's lease runs out,
        so deadlines stay the backstop)."""
        prefix = self.keys.health("")

        def cb(sample: zenoh.Sample) -> None:
            on_change(str(sample.key_expr)[len(prefix):], sample.kind == zenoh.SampleKind.PUT)

        sub = self.session.liveliness().declare_subscriber(self.keys.health("*"), cb)
        self._health_subs.append(sub)
        return sub

    def live_services(self, timeout: float = 1.0) -> list[str]:
        """Names of services whose health token is alive now."""
        prefix = self.keys.health("")
        names = []
        for reply in self.session.liveliness().get(self.keys.health("*"), timeout=timeout):
            if reply.ok is not None:
                key = str(reply.ok.key_expr)
                names.append(key[len(prefix):])
        return sorted(set(names))

    def counters(self) -> dict[str, dict[str, int]]:
        return {s.suffix: s.counters() for s in self.subscriptions}
