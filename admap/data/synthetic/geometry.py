"""Plane geometry of the synthetic scenes: rotations, rigid transforms, road centreline frames,
polyline dashes / offsets and clipping to the perception range.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

PC_RANGE = (-15.0, -30.0, 15.0, 30.0)
MIN_GT_LENGTH = 0.5


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def rigid(r: np.ndarray, t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = t
    return m

# camera axes (x right, y down, z forward) expressed in ego axes for a camera looking along ego +x
CAM_BASE = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class RoadFrame:
    """Arc-length / lateral-offset coordinates of a road centreline with constant curvature.

    ``heading`` is the bearing of the centreline at ``s = 0`` measured from +y towards +x;
    positive offsets ``d`` lie to the right of the direction of travel.
    """

    origin: tuple[float, float]
    heading: float
    curvature: float = 0.0

    def _phi(self, s):
        return self.heading + self.curvature * s

    def point(self, s, d) -> np.ndarray:
        s, d = np.broadcast_arrays(np.asarray(s, dtype=np.float64), np.asarray(d, dtype=np.float64))
        phi = self._phi(s)
        if abs(self.curvature) < 1e-9:
            cx = self.origin[0] + s * math.sin(self.heading)
            cy = self.origin[1] + s * math.cos(self.heading)
        else:
            k = self.curvature
            cx = self.origin[0] + (math.cos(self.heading) - np.cos(phi)) / k
            cy = self.origin[1] + (np.sin(phi) - math.sin(self.heading)) / k
        return np.stack([cx + d * np.cos(phi), cy - d * np.sin(phi)], axis=-1)

    def line(self, d: float, s0: float, s1: float, step: float = 2.0) -> np.ndarray:
        n = max(2, int(math.ceil(abs(s1 - s0) / step)) + 1)
        return self.point(np.linspace(s0, s1, n), d)

    def strip(self, d0: float, d1: float, s0: float, s1: float, step: float = 2.0) -> np.ndarray:
        """Polygon between offsets d0 and d1 over [s0, s1]."""
        return np.concatenate([self.line(d0, s0, s1, step), self.line(d1, s1, s0, step)])


def polyline_length(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def split_dashes(p: np.ndarray, on: float, off: float, phase: float = 0.0) -> list[np.ndarray]:
    """Cut a polyline into dashes of length ``on`` separated by ``off``."""
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total, period = cum[-1], on + off
    dashes = []
    start = -phase % period - period
    while start < total:
        a, b = max(start, 0.0), min(start + on, total)
        if b - a > 0.05:
            inner = (cum > a) & (cum < b)
            ts = np.concatenate([[a], cum[inner], [b]])
            dashes.append(np.stack([np.interp(ts, cum, p[:, 0]), np.interp(ts, cum, p[:, 1])], -1))
        start += period
    return dashes


def offset_polyline(p: np.ndarray, d: float) -> np.ndarray:
    """Offset to the right of the direction of travel by ``d`` (vertex normals, no mitre)."""
    t = np.gradient(p, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
    return p + d * np.stack([t[:, 1], -t[:, 0]], -1)


def _clip_segment(a: np.ndarray, b: np.ndarray, box) -> tuple[float, float] | None:
    """Liang-Barsky: parameter range [t0, t1] of segment a->b inside the box, or None."""
    xmin, ymin, xmax, ymax = box
    d = b - a
    t0, t1 = 0.0, 1.0
    for q, r in ((-d[0], a[0] - xmin), (d[0], xmax - a[0]), (-d[1], a[1] - ymin), (d[1], ymax - a[1])):
        if abs(q) < 1e-12:
            if r < 0:
                return None
        elif q < 0:
            t0 = max(t0, r / q)
        else:
            t1 = min(t1, r / q)
    return (t0, t1) if t0 <= t1 else None


def clip_polyline(p: np.ndarray, box=PC_RANGE, min_length: float = MIN_GT_LENGTH) -> list[np.ndarray]:
    """Parts of a polyline inside an axis-aligned box, each at least ``min_length`` long."""
    parts, cur = [], None
    for a, b in itertools.pairwise(p):
        span = _clip_segment(a, b, box)
        if span is None:
            parts.append(cur)
            cur = None
            continue
        t0, t1 = span
        pa, pb = a + t0 * (b - a), a + t1 * (b - a)
        if cur is not None and t0 == 0.0:
            cur.append(pb)
        else:
            parts.append(cur)
            cur = [pa, pb]
        if t1 < 1.0:
            parts.append(cur)
            cur = None
    parts.append(cur)
    return [np.array(q) for q in parts if q is not None and polyline_length(np.array(q)) >= min_length]


def clip_polygon(poly: np.ndarray, box=PC_RANGE) -> np.ndarray | None:
    """Sutherland-Hodgman clip of a polygon (open vertex ring) to an axis-aligned box."""
    xmin, ymin, xmax, ymax = box
    pts = [tuple(v) for v in poly]
    for axis, bound, keep_greater in ((0, xmin, True), (0, xmax, False), (1, ymin, True), (1, ymax, False)):
        out = []
        for i, cur in enumerate(pts):
            prev = pts[i - 1]
            cin = (cur[axis] >= bound) if keep_greater else (cur[axis] <= bound)
            pin = (prev[axis] >= bound) if keep_greater else (prev[axis] <= bound)
            if cin != pin:
                t = (bound - prev[axis]) / (cur[axis] - prev[axis])
                out.append(tuple(prev[k] + t * (cur[k] - prev[k]) for k in range(2)))
            if cin:
                out.append(cur)
        pts = out
        if not pts:
            return None
    ring = np.array(pts)
    area = 0.5 * abs(np.dot(ring[:, 0], np.roll(ring[:, 1], -1)) - np.dot(ring[:, 1], np.roll(ring[:, 0], -1)))
    return ring if len(ring) >= 3 and area > 0.25 else None
