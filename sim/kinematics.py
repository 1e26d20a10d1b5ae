"""Exact unicycle motion over one tick with the command held (the closed-form arc)."""

from __future__ import annotations

import numpy as np


def arc_step(x, y, theta, v, omega, dt):
    """Integrate x' = v cos θ, y' = v sin θ, θ' = ω exactly over dt (v, ω constant).

    Written with sinc so it is exact and smooth at ω = 0 (no branch, no division):
    Δx = v dt cos(θ + ω dt/2) sinc(ω dt/2), Δy likewise with sin. Broadcasts."""
    half = 0.5 * omega * dt
    chord = v * dt * np.sinc(half / np.pi)  # np.sinc(u) = sin(πu)/(πu)
    mid = theta + half
    return x + chord * np.cos(mid), y + chord * np.sin(mid), theta + omega * dt
