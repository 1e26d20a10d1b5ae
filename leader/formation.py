"""Formation shapes and the leader's validation of change requests.

Offsets d_i0 are in the common world-aligned frame (they do not rotate with the
leader), relative to the leader. Built-in shapes place followers in id order.
"""

from __future__ import annotations

import math

from shared.fleetfile import FleetFile, formation_problems

BUILTIN_SHAPES = ("line", "wedge", "column", "grid", "circle")


def default_spacing(fleet: FleetFile) -> float:
    """Keeps every pair of desired positions at least 2·d_s apart."""
    return 2.0 * fleet.avoidance.d_s


def builtin_shape(name: str, follower_ids: list[int], spacing_m: float) -> dict[int, tuple[float, float]]:
    """Offsets for a built-in shape; raises ValueError for an unknown name."""
    ids = sorted(follower_ids)
    n = len(ids)
    s = float(spacing_m)
    if name == "line":  # abreast of the leader, along +x
        pts = [(s * (k + 1), 0.0) for k in range(n)]
    elif name == "column":  # behind one another along -y
        pts = [(0.0, -s * (k + 1)) for k in range(n)]
    elif name == "wedge":  # a V opening along -y, alternating sides
        pts = []
        for k in range(n):
            rank = k // 2 + 1
            side = 1.0 if k % 2 == 0 else -1.0
            pts.append((side * s * rank, -s * rank))
    elif name == "grid":  # rows of ceil(sqrt(n+1)) behind the leader, leader at a corner
        cols = math.ceil(math.sqrt(n + 1))
        cells = [(c, r) for r in range(cols + 1) for c in range(cols)][1 : n + 1]
        pts = [(s * c, -s * r) for c, r in cells]
    elif name == "circle":  # around the leader: chord between neighbours = spacing
        radius = max(s, s / (2.0 * math.sin(math.pi / n))) if n > 1 else s
        pts = [(radius * math.cos(2 * math.pi * k / n), radius * math.sin(2 * math.pi * k / n)) for k in range(n)]
    else:
        raise ValueError(f"unknown formation {name!r}: not in the fleet file, built-ins are {', '.join(BUILTIN_SHAPES)}")
    return {i: (round(x, 12), round(y, 12)) for i, (x, y) in zip(ids, pts)}


def resolve_request(fleet: FleetFile, name: str | None, offsets: dict | None, spacing_m: float | None):
    """(name, offsets) for a request, or raise ValueError with the reason it is refused."""
    if spacing_m is not None and (offsets is not None or (name in fleet.formations.shapes)):
        what = "explicit offsets" if offsets is not None else f"{name!r}, a shape of the fleet file"
        raise ValueError(f"a spacing applies to built-in shapes only ({', '.join(BUILTIN_SHAPES)}), not to {what}")
    if offsets is not None:
        try:
            offs = {int(k): (float(v[0]), float(v[1])) for k, v in offsets.items()}
        except (TypeError, ValueError, IndexError) as err:
            raise ValueError(f"offsets must map robot ids to [dx, dy]: {err}") from None
        label = name or "custom"
    elif name is None:
        raise ValueError("a request needs a formation name or offsets")
    elif name in fleet.formations.shapes:
        offs, label = dict(fleet.formations.shapes[name]), name
    else:
        if spacing_m is not None and not (math.isfinite(spacing_m) and spacing_m > 0):
            raise ValueError(f"spacing {spacing_m} must be a positive number of metres")
        offs = builtin_shape(name, fleet.follower_ids, spacing_m or default_spacing(fleet))
        label = name
    problem = formation_problems(offs, fleet.follower_ids, fleet.avoidance.d_s)
    if problem:
        raise ValueError(problem)
    return label, offs
