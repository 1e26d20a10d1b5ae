"""Where the slowest frame -> command paths spend their time (realtime), from FLEET_TRACE.

    python3 bench/trace_realtime.py [--duration S] [--worst 0.01] [--load N] [FLEET]

Runs FLEET (default: the paper scenario) in realtime with FLEET_TRACE set: every process's bus
logs each put, each receive (Zenoh's callback thread) and each hand-over to its own loop
("take"), on the machine's monotonic clock (one clock for every process). Each command an agent
puts is traced back through its process to the sensing it acted on, the bridge's put of that
sensing, the frame the bridge was handling, and the world's put of that frame:

    frame put (world) -> recv -> take (bridge) -> sense put (bridge) -> recv -> take (agent)
      -> cmd put (agent) -> recv (world)

and the time of each segment is printed for the median path and for the slowest `--worst`
fraction, so the tail's cause reads off the table (a hop, a hand-over, or a process's own work:
`take -> put` includes any wait for the tick). As the world counts latency, a command that acts
again on sensing an earlier command answered (an agent's fallback tick) is not a new path.
`--load N` runs N busy processes beside the fleet (a fixed duty cycle, see bench/cpu_load.py).
"""

from __future__ import annotations

import argparse
import bisect
import json
import os
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np

from _common import PAPER, run
from cpu_load import cpu_load
from trace_lockstep import role_of

SEGMENTS = ("frame hop", "bridge hand-over", "bridge work", "sense hop", "agent hand-over", "agent work",
            "cmd hop")


def load_traces(trace_dir: Path) -> dict[str, list[tuple[int, str, str]]]:
    """role -> its events (ns, kind, key), every bus of the process together, in time order."""
    by_role: dict[str, list] = defaultdict(list)
    for f in sorted(trace_dir.glob("*.json")):
        d = json.loads(f.read_text())
        by_role[role_of(d["argv"])].extend(tuple(e) for e in d["events"])
    return {r: sorted(ev) for r, ev in by_role.items()}


def _times(events, kind: str, key_end: str) -> np.ndarray:
    return np.array([t for t, k, key in events if k == kind and key.endswith(key_end)], dtype=np.int64)


def _before(ts: np.ndarray, t: int) -> int | None:
    """The latest of ts at or before t."""
    i = bisect.bisect_right(ts, t) - 1
    return int(ts[i]) if i >= 0 else None


def _after(ts: np.ndarray, t: int) -> int | None:
    i = bisect.bisect_left(ts, t)
    return int(ts[i]) if i < len(ts) else None


def paths(traces: dict, robot: int) -> list[list[int]]:
    """Every traced path of one robot's commands: the 8 timestamps of the chain (module docstring)."""
    world, bridge, agent = traces.get("world", []), traces.get("bridge", []), traces.get(f"agent{robot}", [])
    frame_put = _times(world, "put", "/frames")
    b_recv, b_take = _times(bridge, "recv", "/frames"), _times(bridge, "take", "/frames")
    s_put = _times(bridge, "put", f"/sense/{robot}")
    a_recv, a_take = _times(agent, "recv", f"/sense/{robot}"), _times(agent, "take", f"/sense/{robot}")
    c_put = _times(agent, "put", f"/cmd/{robot}")
    w_recv = _times(world, "recv", f"/cmd/{robot}")
    out, used = [], set()
    for cp in c_put:
        at = _before(a_take, cp)
        if at in used:  # a fallback tick's command, on sensing an earlier command answered (as the world counts)
            continue
        used.add(at)
        ar = _before(a_recv, at) if at is not None else None
        sp = _before(s_put, ar) if ar is not None else None
        bt = _before(b_take, sp) if sp is not None else None
        br = _before(b_recv, bt) if bt is not None else None
        fp = _before(frame_put, br) if br is not None else None
        wr = _after(w_recv, cp)
        chain = [fp, br, bt, sp, ar, at, int(cp), wr]
        if None not in chain:
            out.append(chain)
    return out


def table(all_paths: np.ndarray, worst: float) -> None:
    seg = np.diff(all_paths, axis=1) / 1e3  # µs
    total = (all_paths[:, -1] - all_paths[:, 0]) / 1e3
    order = np.argsort(total)
    tail = order[int(len(order) * (1 - worst)):]
    print(f"{len(total)} paths; total frame -> command: p50 {np.median(total) / 1e3:.2f} ms, "
          f"p99 {np.percentile(total, 99) / 1e3:.2f} ms, max {total.max() / 1e3:.2f} ms")
    print(f"{'segment (us)':<20} {'median path':>12} {'worst ' + format(worst, '.0%') + ' (mean)':>16} "
          f"{'worst (max)':>12}")
    for j, name in enumerate(SEGMENTS):
        print(f"{name:<20} {np.median(seg[:, j]):>12.0f} {seg[tail, j].mean():>16.0f} {seg[tail, j].max():>12.0f}")
    print(f"{'total':<20} {np.median(total):>12.0f} {total[tail].mean():>16.0f} {total[tail].max():>12.0f}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("fleet", nargs="?", default=str(PAPER))
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--worst", type=float, default=0.01)
    ap.add_argument("--load", type=int, default=0, help="busy processes beside the fleet")
    ap.add_argument("--zenoh-mode", default="client", choices=["client", "peer"],
                    help="the children's sessions: through the harness's router, or direct peer links")
    args = ap.parse_args()
    trace_dir = Path(tempfile.mkdtemp(prefix="fleet-trace-"))
    os.environ["FLEET_TRACE"] = str(trace_dir)
    with cpu_load(args.load):
        s = run(Path(args.fleet), mode="realtime", duration_s=args.duration, seed=1, zenoh_mode=args.zenoh_mode)
    print(f"traces in {trace_dir}; the run's own latency_ms {s['latency_ms']}")
    traces = load_traces(trace_dir)
    robots = sorted(int(r.removeprefix("agent")) for r in traces if r.startswith("agent"))
    found = np.array([p for r in robots for p in paths(traces, r)], dtype=np.int64)
    if not len(found):
        raise SystemExit("no complete path traced")
    # the stepping phase only, less its first tenth (start-up frames come every 0.1 s; warm-up)
    frames = _times(traces["world"], "put", "/frames")
    stepping = frames[1:][np.diff(frames) < 50_000_000]
    t0 = stepping[0] + (stepping[-1] - stepping[0]) // 10
    table(found[(found[:, 0] >= t0) & (found[:, 0] <= stepping[-1])], args.worst)


if __name__ == "__main__":
    main()
