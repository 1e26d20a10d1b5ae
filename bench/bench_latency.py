"""Realtime latency from a mocap frame to the command it caused, beside bare Zenoh pairs, quiet and loaded.

    python3 bench/bench_latency.py [--duration S] [--load 3] [--duty 1.0] [--rounds 1]

Runs the paper scenario in realtime and, during the same time window (same machine load), two bare
publisher -> subscriber pairs at 100 Hz: one peer-to-peer, one through the fleet network's router
like the fleet's own traffic. Then the same again with `--load` busy processes beside them (a fixed,
bounded CPU load: bench/cpu_load.py, each spinning `--duty` of every 10 ms). Prints p50/p99 of each,
the ratios to the bare pair measured in the same window, and how the tail grows under load.
The fleet's path is frame -> bridge -> sense -> agent -> cmd -> world: three Zenoh hops through the
router plus the processing at each end. Targets (issue 12): the fleet's p50 <= 2 ms and p99 <= 5 ms,
quiet; goal: p99 at most 3x the bare pair's through the router.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
from pathlib import Path

from _common import PAPER, run
from cpu_load import cpu_load

from deploy.harness import free_tcp_endpoint

PAIR = str(Path(__file__).with_name("zenoh_pair.py"))


def start_pair(endpoint: str, mode: str, duration: float, listen_side: str | None):
    sub_args = [sys.executable, PAIR, "sub", endpoint, "--mode", mode, "--duration", str(duration)]
    pub_args = [sys.executable, PAIR, "pub", endpoint, "--mode", mode, "--duration", str(duration)]
    if listen_side == "sub":
        sub_args.append("--listen")
    sub = subprocess.Popen(sub_args, stdout=subprocess.PIPE, text=True)
    pub = subprocess.Popen(pub_args, stdout=subprocess.DEVNULL)
    return sub, pub


def window(duration: float, rt_priority: int | None = None, zenoh_mode: str = "client") -> dict:
    """One measurement: the fleet and the two bare pairs side by side (`rt_priority`: the fleet's processes
    under SCHED_RR, `fleet run --rt-priority`; the pairs stay at normal priority)."""
    fleet_ep = free_tcp_endpoint()
    result: dict = {}
    th = threading.Thread(target=lambda: result.setdefault(
        "summary", run(PAPER, mode="realtime", duration_s=duration, seed=1, fleet_endpoint=fleet_ep,
                       rt_priority=rt_priority, zenoh_mode=zenoh_mode)))
    th.start()
    pair_duration = duration + 5  # the fleet's start-up is a few seconds
    pairs = {"bare pair, peer to peer": start_pair(free_tcp_endpoint(), "peer", pair_duration, listen_side="sub"),
             "bare pair, via the router": start_pair(fleet_ep, "client", pair_duration, listen_side=None)}
    th.join()
    out = {}
    for name, (sub, pub) in pairs.items():
        text, _ = sub.communicate(timeout=120)
        pub.wait(timeout=60)
        out[name] = json.loads(text.strip().splitlines()[-1])
    s = result["summary"]
    out["fleet: frame -> command (3 hops)"] = s["latency_ms"]
    out["_misses"] = (sum(s["deadline_misses"].values()), sum(s["ticks"].values()))
    return out


def show(label: str, f: dict) -> None:
    print(f"\n{label}")
    print(f"{'path':<40} {'n':>7} {'p50 ms':>8} {'p99 ms':>8}")
    for name in ("fleet: frame -> command (3 hops)", "bare pair, via the router", "bare pair, peer to peer"):
        x = f[name]
        print(f"{name:<40} {x['n']:>7} {x['p50']:>8.3f} {x['p99']:>8.3f}")
    fl, bare = f["fleet: frame -> command (3 hops)"], f["bare pair, via the router"]
    misses, ticks = f["_misses"]
    print(f"ratio fleet / bare pair via the router: p50 {fl['p50'] / bare['p50']:.1f}x, p99 {fl['p99'] / bare['p99']:.1f}x"
          f"; agent ticks {ticks}, deadline misses {misses} ({100.0 * misses / max(1, ticks):.2f} %)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--load", type=int, default=3, help="busy processes in the loaded variant (0: quiet only)")
    ap.add_argument("--duty", type=float, default=1.0, help="each busy process spins this share of every 10 ms")
    ap.add_argument("--rounds", type=int, default=1, help="quiet/loaded pairs, alternating")
    ap.add_argument("--rt-priority", type=int, default=None,
                    help="also a loaded window with the fleet's processes under SCHED_RR at this priority "
                         "(fleet run --rt-priority; the load stays at normal priority)")
    ap.add_argument("--zenoh-mode", default="client", choices=["client", "peer"],
                    help="the fleet's sessions (the bare pairs are the same either way)")
    args = ap.parse_args()
    quiet, loaded, loaded_rt = [], [], []
    for _ in range(args.rounds):
        quiet.append(window(args.duration, zenoh_mode=args.zenoh_mode))
        show("quiet", quiet[-1])
        if args.load:
            with cpu_load(args.load, args.duty):
                loaded.append(window(args.duration, zenoh_mode=args.zenoh_mode))
            show(f"loaded: {args.load} busy processes at {args.duty:.0%} duty beside the fleet", loaded[-1])
            if args.rt_priority:
                with cpu_load(args.load, args.duty):
                    loaded_rt.append(window(args.duration, args.rt_priority, args.zenoh_mode))
                show(f"loaded, the fleet under SCHED_RR {args.rt_priority} (--rt-priority)", loaded_rt[-1])
    key = "fleet: frame -> command (3 hops)"
    for i, (q, lo) in enumerate(zip(quiet, loaded)):
        print(f"\nunder load the fleet's p50 grew {lo[key]['p50'] / q[key]['p50']:.1f}x, its p99 "
              f"{lo[key]['p99'] / q[key]['p99']:.1f}x (bare pair via the router: p99 "
              f"{lo['bare pair, via the router']['p99'] / q['bare pair, via the router']['p99']:.1f}x)")
        if i < len(loaded_rt):
            rt = loaded_rt[i]
            print(f"under load with --rt-priority {args.rt_priority}: the fleet's p50 {rt[key]['p50'] / q[key]['p50']:.1f}x, "
                  f"p99 {rt[key]['p99'] / q[key]['p99']:.1f}x of quiet")
    f = quiet[-1][key]
    print(f"targets, quiet: p50 <= 2 ms ({f['p50']:.2f}: {'met' if f['p50'] <= 2 else 'NOT met'}), "
          f"p99 <= 5 ms ({f['p99']:.2f}: {'met' if f['p99'] <= 5 else 'NOT met'})")


if __name__ == "__main__":
    main()
