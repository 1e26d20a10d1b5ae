"""Soak: the paper scenario in realtime, every process's RSS, fds and threads sampled, SIGTERM timed.

    python3 bench/bench_soak.py [--duration 600] [--warmup 60] [--interval 5] [--json OUT] [--progress]

The same run and table as tests/test_soak.py (see its docstring for the definitions):
RSS baseline = max over the last 15 s of warm-up, compared with the max over the last
60 s; fds at the end of warm-up against every later sample; at the end SIGTERM to the
world, then (by the harness) to every other process, each exit timed. Exits 1 if a
limit of the test (RSS growth < 5 %, fds unchanged, exit 0 within 2 s) is broken.
"""

from __future__ import annotations

import argparse
import json
import sys

import _common  # noqa: F401  (the repository on sys.path)

from tests.test_soak import soak, table, violations  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=600.0, help="realtime seconds after start-up")
    ap.add_argument("--warmup", type=float, default=60.0)
    ap.add_argument("--interval", type=float, default=5.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="write every sample here")
    ap.add_argument("--progress", action="store_true", help="print each sample's RSS as it is taken")
    args = ap.parse_args()

    def progress(t_s, procs):
        row = " ".join(f"{n}={f.samples[-1].rss / 2**20:.1f}M/{f.samples[-1].fds}" for n, f in procs.items()
                       if f.samples and f.samples[-1].t_s == t_s)
        print(f"t={t_s:6.0f} s  {row}", flush=True)

    r = soak(args.duration, args.warmup, args.interval, seed=args.seed, on_sample=progress if args.progress else None)
    print(table(r))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({n: {"pid": f.pid, "samples": [vars(s) for s in f.samples], "sigterm_s": f.sigterm_s,
                           "exit_code": f.exit_code} for n, f in r.procs.items()}, fh, indent=1)
    bad = violations(r)
    for b in bad:
        print("FAIL:", b)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
