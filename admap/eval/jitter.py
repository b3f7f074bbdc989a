"""Polyline jitter (ADMap's concern, not in the reference protocol): mean absolute turning angle
and second-difference energy of a polyline resampled by arc length."""
from __future__ import annotations

import numpy as np

JITTER_POINTS = 20


def turning_angles_deg(p: np.ndarray) -> np.ndarray:
    """Absolute turning angle at each interior vertex (zero-length segments skipped)."""
    d = np.diff(p, axis=0)
    d = d[np.hypot(d[:, 0], d[:, 1]) > 1e-9]
    if len(d) < 2:
        return np.zeros(0)
    cross = d[:-1, 0] * d[1:, 1] - d[:-1, 1] * d[1:, 0]
    dot = (d[:-1] * d[1:]).sum(-1)
    return np.degrees(np.abs(np.arctan2(cross, dot)))


def mean_turning_deg(p: np.ndarray) -> float:
    a = turning_angles_deg(p)
    return float(a.mean()) if len(a) else 0.0


def second_difference_energy(p: np.ndarray) -> float:
    """Mean of |p[i+1] - 2 p[i] + p[i-1]|^2 (m^2)."""
    if len(p) < 3:
        return 0.0
    dd = p[2:] - 2 * p[1:-1] + p[:-2]
    return float((dd ** 2).sum(-1).mean())
