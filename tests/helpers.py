"""Helpers for multi-process tests: run the harness on loopback with its own ports."""

from __future__ import annotations

import json
import math
from pathlib import Path

from deploy.harness import RunOptions, run_fleet

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "deploy" / "fleets" / "paper.toml"


def run(fleet_path: Path, tmp: Path, **kw) -> tuple[dict, object]:
    """`fleet run` in-process (the routers live here, every role is its own OS process)."""
    opts = RunOptions(progress=False, workdir=tmp / "work", summary_path=tmp / "summary.json", **kw)
    return run_fleet(fleet_path, opts)


def angle_diff(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 2 * math.pi))


def write_initial(path: Path, robots: dict) -> Path:
    path.write_text(json.dumps({"robots": {str(k): v for k, v in robots.items()}}))
    return path


def steady_initial(fleet, displaced: dict[int, tuple[float, float]] | None = None) -> dict:
    """Every follower on its slot around a leader at the origin, all headings 0 (the formation
    reached), small non-degenerate estimates; `displaced` moves some robots by (dx, dy)."""
    displaced = displaced or {}
    robots = {0: {"x": 0.0, "y": 0.0, "theta": 0.0}}
    for rid, (dx, dy) in fleet.active_offsets().items():
        ox, oy = displaced.get(rid, (0.0, 0.0))
        entry = {"x": dx + ox, "y": dy + oy, "theta": 0.0}
        if fleet.group(rid) == "A":
            entry["varsigma"] = 0.05
        else:  # ê = e (zero on the slot), (ŝ, ĉ) a little off (sin 0, cos 0)
            entry.update(ex_hat=0.0, ey_hat=0.0, s_hat=0.2, c_hat=0.98)
        robots[rid] = entry
    return robots
