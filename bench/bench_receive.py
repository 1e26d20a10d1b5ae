"""What one received sample costs a fleet process, per way of receiving it (shared.zenoh_bus).

    python3 bench/bench_receive.py [--rate 1000] [--seconds 5] [--subscribers 3] [--repeat 2]

A publisher puts 64-byte samples at `--rate` through a router; `--subscribers` processes take each
one into their own loop, as the fleet's processes do, and measure, over the sending window only
(start-up excluded), their own CPU time (every thread of the process: Zenoh's, the callback's, the
loop's) per sample, and the latency from put to the loop. The variants run side by side, in
alternation, in one run (`receive="thread"`: Zenoh-Python's default, a Python thread per subscriber
runs the callback; `"direct"`: the callback runs on Zenoh's receiving thread), beside `"bare"`: a
callback that only notes the sample, no queue and no loop, the floor any Python subscriber pays.
"""

from __future__ import annotations

import argparse
import json
import statistics
import struct
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from deploy.harness import free_tcp_endpoint  # noqa: E402
from shared.zenoh_bus import SessionConfig, open_bus  # noqa: E402

KEY = "bench/receive/data"


def bare_subscriber(bus, idx: int) -> None:
    """The floor: Zenoh-Python's own callback thread calling a function that only notes the sample
    (no queue, no hand-over to a loop): what any Python subscriber pays per sample before its own work."""
    import threading

    got, done = [], threading.Event()
    c0 = []

    def on_sample(sample) -> None:
        (t_sent, seq) = struct.unpack_from("<dq", sample.payload.to_bytes())
        if seq < 0:
            done.set()
            return
        if not c0:
            c0.append(time.process_time())
        got.append(time.monotonic() - t_sent)

    sub = bus.session.declare_subscriber(KEY, on_sample)
    bus.token(f"bench/receive/ready/{idx}")
    done.wait(120)
    cpu = time.process_time() - (c0[0] if c0 else 0.0)
    sub.undeclare()
    lat = sorted(got)
    n = len(lat)
    print(json.dumps({"n": n, "cpu_us_per_sample": 1e6 * cpu / max(n, 1),
                      "p50_ms": 1e3 * lat[n // 2] if lat else None,
                      "p99_ms": 1e3 * lat[int(0.99 * (n - 1))] if lat else None}))


def subscriber(endpoint: str, receive: str, idx: int) -> None:
    if receive == "bare":
        with open_bus(SessionConfig(mode="client", connect=(endpoint,))) as bus:
            bare_subscriber(bus, idx)
        return
    with open_bus(SessionConfig(mode="client", connect=(endpoint,), receive=receive)) as bus:
        bus.subscribe(KEY)
        bus.token(f"bench/receive/ready/{idx}")
        lat, cpu0, n = [], None, 0
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            ev = bus.next_event(1.0)
            if ev is None or ev.kind != "sample":
                continue
            (t_sent, seq) = struct.unpack_from("<dq", ev.payload)
            if seq < 0:
                break
            if cpu0 is None:
                cpu0 = time.process_time()
            n += 1
            lat.append(ev.t_s - t_sent)
        cpu = time.process_time() - (cpu0 or 0.0)
        lat.sort()
        print(json.dumps({"n": n, "cpu_us_per_sample": 1e6 * cpu / max(n, 1),
                          "p50_ms": 1e3 * lat[len(lat) // 2] if lat else None,
                          "p99_ms": 1e3 * lat[int(0.99 * (len(lat) - 1))] if lat else None}))


def trial(receive: str, rate: float, seconds: float, subscribers: int) -> list[dict]:
    endpoint = free_tcp_endpoint()
    with open_bus(SessionConfig(mode="router", listen=(endpoint,))) as _router, \
            open_bus(SessionConfig(mode="client", connect=(endpoint,))) as pub:
        pub.watch_alive("bench/receive/ready/**")
        subs = [subprocess.Popen([sys.executable, __file__, "--sub", endpoint, receive, str(i)], stdout=subprocess.PIPE,
                                 text=True) for i in range(subscribers)]
        try:
            ready, deadline = set(), time.monotonic() + 60
            while len(ready) < subscribers and time.monotonic() < deadline:
                ev = pub.next_event(1.0)
                if ev is not None and ev.kind == "alive":
                    ready.add(ev.key)
            pad, period, t_next = b"\0" * 48, 1.0 / rate, time.monotonic()
            for seq in range(int(rate * seconds)):
                pub.put(KEY, struct.pack("<dq", time.monotonic(), seq) + pad)
                t_next += period
                time.sleep(max(0.0, t_next - time.monotonic()))
            for _ in range(3):
                pub.put(KEY, struct.pack("<dq", time.monotonic(), -1) + pad)
                time.sleep(0.05)
            return [json.loads(p.communicate(timeout=60)[0].strip().splitlines()[-1]) for p in subs]
        finally:
            for p in subs:
                if p.poll() is None:
                    p.kill()
                    p.wait(5)


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--sub":
        subscriber(sys.argv[2], sys.argv[3], int(sys.argv[4]))
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--subscribers", type=int, default=3)
    ap.add_argument("--receive", default="bare,thread,direct",
                    help="bare: Zenoh's callback only (the floor); thread, direct: into the loop, as the fleet")
    ap.add_argument("--repeat", type=int, default=2)
    a = ap.parse_args()
    results: dict[str, list[dict]] = {}
    for _ in range(a.repeat):
        for receive in a.receive.split(","):
            results.setdefault(receive, []).extend(trial(receive, a.rate, a.seconds, a.subscribers))
    print(f"{a.rate:.0f} samples/s for {a.seconds:.0f} s to {a.subscribers} subscribers, {a.repeat} alternations")
    print(f"{'receive':<8} {'CPU us/sample (median, range)':>32} {'latency p50 ms':>15} {'p99 ms':>8}")
    for receive, rs in results.items():
        cpu = [r["cpu_us_per_sample"] for r in rs]
        print(f"{receive:<8} {statistics.median(cpu):>14.0f} ({min(cpu):.0f}-{max(cpu):.0f}){'':>8} "
              f"{statistics.median(r['p50_ms'] for r in rs):>15.3f} {statistics.median(r['p99_ms'] for r in rs):>8.3f}")


if __name__ == "__main__":
    main()
