"""Put malformed payloads on bus keys (tests/distributed fault test: 10,000 per key).

    python -m tests.distributed.flood --zenoh-config C --cell X --count 10000 --key robot/state ...

Cycles through kinds of garbage a decoder meets: random bytes, empty payloads, msgpack of the
wrong shape, a map of another schema version, and a well-formed map whose floats are NaN.
"""

from __future__ import annotations

import argparse
import math
import os

import msgpack
import zenoh


def payloads():
    yield os.urandom(37)
    yield b""
    yield msgpack.packb([1, 2, 3])
    yield msgpack.packb({"__schema__": 999, "header": {"stamp_ns": 1}})
    yield msgpack.packb({"header": {"stamp_ns": 1, "seq": 0, "frame_id": "base"}, "q": [math.nan] * 7,
                         "dq": [math.inf] * 7})
    yield b"\xc1" * 64  # a byte msgpack never uses
    yield msgpack.packb("x" * 10_000)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--zenoh-config", required=True)
    p.add_argument("--cell", default="cell0")
    p.add_argument("--count", type=int, default=10_000)
    p.add_argument("--key", action="append", required=True)
    a = p.parse_args(argv)
    garbage = list(payloads())
    with zenoh.open(zenoh.Config.from_file(a.zenoh_config)) as s:
        pubs = [s.declare_publisher(f"handover/{a.cell}/{k}", congestion_control=zenoh.CongestionControl.BLOCK)
                for k in a.key]
        for i in range(a.count):
            for pub in pubs:
                pub.put(garbage[i % len(garbage)])
        print(f"flood: sent {a.count} on each of {len(pubs)} keys", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
