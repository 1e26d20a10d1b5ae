"""Convergence statistics of the paper's scenario over many random starts (reference simulator, 50 Hz).

    python3 bench/convergence_stats.py [--fleet deploy/fleets/paper.toml] [--seeds 50] [--duration 600]

For the paper's law with and without eq (30), and the baseline (17): how many runs
converged, median and worst time to |x_e|, |y_e| < 0.2 m for every follower, the minimum
distance, the largest final error, and the per-run ratio law / baseline."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from shared.fleetfile import load_fleet  # noqa: E402
from sim.initial import draw_initial_state  # noqa: E402
from sim.reference import SimOptions, simulate_batch  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fleet", default=str(ROOT / "deploy" / "fleets" / "paper.toml"))
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--duration", type=float, default=600.0)
    args = ap.parse_args()
    fleet = load_fleet(args.fleet)
    starts = [draw_initial_state(fleet, seed) for seed in range(args.seeds)]
    print(f"fleet {fleet.name}: {args.seeds} seeds x {args.duration:g} s at {fleet.rate_hz:g} Hz")
    print(f"{'controller':<10} {'eq (30)':<8} {'converged':>9} {'median s':>9} {'worst s':>8} {'min dist m':>10} "
          f"{'final err m':>11} {'wall s':>7}")
    times = {}
    for controller in ("paper", "baseline"):
        for avoid in (True, False):
            t0 = time.perf_counter()
            res = simulate_batch(fleet, starts, args.duration,
                                 SimOptions(controller=controller, avoidance=avoid, record_estimates=False))
            wall = time.perf_counter() - t0
            conv = res.convergence_time_s
            times[controller, avoid] = conv
            ok = np.isfinite(conv)
            final = float(np.max(np.maximum(np.abs(res.x_e[:, -1]), np.abs(res.y_e[:, -1]))))
            med = f"{np.median(conv[ok]):9.1f}" if ok.any() else f"{'-':>9}"
            worst = f"{np.max(conv[ok]):8.1f}" if ok.all() else f"{'-':>8}"
            print(f"{controller:<10} {'on' if avoid else 'off':<8} {ok.sum():>4}/{ok.size:<4} {med} {worst} "
                  f"{res.min_distance_m.min():10.3f} {final:11.1e} {wall:7.1f}")
    for avoid in (True, False):
        ratio = times["paper", avoid] / times["baseline", avoid]
        print(f"per-run ratio law / baseline, eq (30) {'on' if avoid else 'off'}: median {np.nanmedian(ratio):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
