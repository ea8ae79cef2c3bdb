"""Publish valid Clock messages at a rate (tests/distributed: traffic for the recorder test).

    python -m tests.distributed.clockpub --zenoh-config C --cell X --rate 200 --seconds 10
"""

from __future__ import annotations

import argparse
import time

from common import messages as m
from common.bus import Bus


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--zenoh-config")
    p.add_argument("--cell", default="cell0")
    p.add_argument("--rate", type=float, default=200.0)
    p.add_argument("--seconds", type=float, default=10.0)
    a = p.parse_args(argv)
    with Bus.open(a.zenoh_config, a.cell) as bus:
        pub = bus.publisher("clock", m.Clock)
        print("clockpub: ready", flush=True)
        t0, seq = time.monotonic(), 0
        while time.monotonic() - t0 < a.seconds:
            pub.put(m.Clock(header=m.Header(stamp_ns=time.time_ns(), seq=seq)))
            seq += 1
            time.sleep(1.0 / a.rate)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
