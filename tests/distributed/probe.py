"""A bus probe for tests/distributed: publish or record raw samples with one zenoh config.

    python -m tests.distributed.probe pub --config C --key K [--key K2] --rate HZ --seconds S
    python -m tests.distributed.probe sub --config C --key K --seconds S --out FILE.json

`pub` sends JSON payloads {"seq", "t"} (t = time.time(), one clock for every namespace of the
host) on each key; `sub` writes every sample it received as [key, seq, sent_t, received_t].
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

import zenoh


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("mode", choices=["pub", "sub"])
    p.add_argument("--config", required=True)
    p.add_argument("--key", action="append", required=True)
    p.add_argument("--rate", type=float, default=50.0)
    p.add_argument("--seconds", type=float, default=3.0)
    p.add_argument("--out")
    a = p.parse_args(argv)
    zenoh.init_log_from_env_or("error")
    with zenoh.open(zenoh.Config.from_file(a.config)) as s:
        if a.mode == "pub":
            print("probe: ready", flush=True)
            pubs = [s.declare_publisher(k) for k in a.key]
            seq, t_end = 0, time.monotonic() + a.seconds
            while time.monotonic() < t_end:
                for pub in pubs:
                    pub.put(json.dumps({"seq": seq, "t": time.time()}))
                seq += 1
                time.sleep(1.0 / a.rate)
            print(f"probe: sent {seq}", flush=True)
        else:
            got, lock = [], threading.Lock()

            def on(sample):
                msg = json.loads(sample.payload.to_bytes())
                with lock:
                    got.append([str(sample.key_expr), msg["seq"], msg["t"], time.time()])

            s.declare_subscriber(a.key[0], on)
            print("probe: ready", flush=True)
            time.sleep(a.seconds)
            with lock:
                data = list(got)
            with open(a.out, "w") as f:
                json.dump(data, f)
            print(f"probe: received {len(data)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
