"""The largest fleet that runs in realtime at 20 Hz with under 1 % deadline misses.

    python3 bench/bench_max_fleet.py [--sizes 10,20,30,40,50] [--duration S]

Each size is a random tree of TurtleBot3 Burgers (grid formation, avoidance on), run
as separate processes (one agent per follower) for the given duration. Stops at the
first size over the limit.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from _common import run, tree_fleet_file


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="10,20,30,40,50")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=20.0)
    args = ap.parse_args()
    best = None
    print(f"{'followers':>9} {'ticks':>8} {'misses':>7} {'miss %':>7} {'min rate':>9} {'lat p50':>8} {'lat p99':>8}")
    for n in [int(x) for x in args.sizes.split(",")]:
        with tempfile.TemporaryDirectory() as d:
            path = tree_fleet_file(n, Path(d), rate_hz=args.rate)
            s = run(path, mode="realtime", duration_s=args.duration, seed=1, ready_timeout_s=240.0)
        ticks = sum(s["ticks"].values())
        misses = sum(s["deadline_misses"].values())
        frac = misses / max(1, ticks)
        min_rate = min(s["ticks"].values()) / args.duration
        lat = s.get("latency_ms") or {}
        print(f"{n:>9} {ticks:>8} {misses:>7} {100 * frac:>6.2f}% {min_rate:>8.1f}Hz"
              f" {lat.get('p50', float('nan')):>8.2f} {lat.get('p99', float('nan')):>8.2f}")
        if frac < 0.01 and min_rate >= 0.95 * args.rate:
            best = n
        else:
            break
    print(f"largest fleet under 1 % deadline misses at {args.rate:g} Hz: {best} followers")


if __name__ == "__main__":
    main()
