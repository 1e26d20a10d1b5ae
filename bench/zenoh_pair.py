"""A bare Zenoh publisher -> subscriber pair (one-way latency), the yardstick of bench_latency.

    python3 bench/zenoh_pair.py sub ENDPOINT --listen|--connect --duration S   (prints JSON at the end)
    python3 bench/zenoh_pair.py pub ENDPOINT --listen|--connect --duration S --rate HZ

Payload: 64 bytes starting with the send time (time.time()); the subscriber measures
receive time minus send time in its callback-enqueue-main-loop path, as the fleet does.
"""

from __future__ import annotations

import argparse
import json
import queue
import struct
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from shared.zenoh_bus import SessionConfig, open_bus  # noqa: E402

KEY = "bench/pair/data"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("role", choices=["pub", "sub"])
    ap.add_argument("endpoint")
    ap.add_argument("--mode", default="peer", choices=["peer", "client"])
    ap.add_argument("--listen", action="store_true")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=100.0)
    a = ap.parse_args()
    if a.listen:
        cfg = SessionConfig(mode=a.mode, listen=(a.endpoint,))
    else:
        cfg = SessionConfig(mode=a.mode, connect=(a.endpoint,))
    bus = open_bus(cfg)
    try:
        if a.role == "sub":
            bus.subscribe(KEY)
            bus.token("bench/pair/alive/sub")
            lat = []
            end = time.monotonic() + a.duration + 30
            while time.monotonic() < end:
                try:
                    ev = bus.events.get(timeout=1.0)
                except queue.Empty:
                    if lat:
                        break
                    continue
                t_recv = time.time() - (time.monotonic() - ev.t_s)
                (t_sent,) = struct.unpack_from("<d", ev.payload)
                if t_sent < 0:
                    break
                lat.append(1e3 * (t_recv - t_sent))
            lat.sort()
            n = len(lat)
            print(json.dumps({"n": n, "p50": lat[n // 2] if n else None, "p99": lat[int(0.99 * (n - 1))] if n else None}))
        else:
            bus.watch_alive("bench/pair/alive/**")
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:  # wait for the subscriber's token
                ev = bus.next_event(0.5)
                if ev is not None and ev.kind == "alive":
                    break
            period = 1.0 / a.rate
            next_t = time.monotonic()
            end = next_t + a.duration
            pad = b"\0" * 56
            while time.monotonic() < end:
                bus.put(KEY, struct.pack("<d", time.time()) + pad)
                next_t += period
                time.sleep(max(0.0, next_t - time.monotonic()))
            for _ in range(3):
                bus.put(KEY, struct.pack("<d", -1.0) + pad)
                time.sleep(0.05)
    finally:
        bus.close()


if __name__ == "__main__":
    main()
