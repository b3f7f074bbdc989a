"""Deterministic synthetic road scenes: six camera images, a lidar sweep stack, map ground truth.

A scene is a road layout in the lidar frame (x right, y forward, metres): straight, curved or a
junction, with 1-4 lanes each way, dashed/solid dividers, curbs, sidewalks, zebra crossings,
walls and poles. It is painted into one top-down raster (material + colour at 5 cm) that serves
both sensors:

* cameras (nuScenes-like rig, 1600x900): the ground plane is a homography of the raster, so an
  image is one ``cv2.warpPerspective`` plus a low-resolution sky/haze layer and projected wall
  and pole quads;
* lidar (32 beams, 10 sweeps at 20 Hz, time lag in column 4): walls and poles are vertical, so
  their ranges are found once per (sweep, azimuth) and shared by all beams; ground returns read
  the material raster (paint is bright).

Ground truth (``divider``, ``ped_crossing`` as closed polygons, ``boundary``) is clipped to the
perception range x in [-15, 15], y in [-30, 30]. Everything is drawn from
``numpy.random.default_rng([seed, index])``.

CLI: ``python -m admap.data.synthetic --out DIR --seed S --count K``.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from admap.data.frame import CAMERA_NAMES, MapElement, SensorFrame, gt_to_json, rigid_inverse

SYNTHETIC_CAMERAS = CAMERA_NAMES

PC_RANGE = (-15.0, -30.0, 15.0, 30.0)
IMAGE_HW = (900, 1600)
RASTER_RES = 0.05
RASTER_X = (-40.0, 40.0)
RASTER_Y = (-80.0, 80.0)
ROAD_HALF_LENGTH = 100.0
MIN_GT_LENGTH = 0.5

GRASS, ASPHALT, SIDEWALK, CURB, WHITE, YELLOW = range(6)
# lidar intensity (mean, spread) per ground material
GROUND_INTENSITY = {GRASS: (6.0, 3.0), ASPHALT: (4.0, 2.0), SIDEWALK: (12.0, 4.0),
                    CURB: (18.0, 5.0), WHITE: (70.0, 15.0), YELLOW: (55.0, 12.0)}

# nuScenes-like rig: ego frame x forward, y left, z up; yaw in degrees, translation in metres
RIG = {
    "CAM_FRONT": (0.0, (1.70, 0.02, 1.51), 1266.0),
    "CAM_FRONT_RIGHT": (-55.0, (1.55, -0.49, 1.50), 1260.0),
    "CAM_FRONT_LEFT": (55.0, (1.52, 0.49, 1.51), 1257.0),
    "CAM_BACK": (180.0, (0.03, 0.00, 1.57), 809.0),
    "CAM_BACK_LEFT": (110.0, (1.04, 0.48, 1.56), 1256.0),
    "CAM_BACK_RIGHT": (-110.0, (1.04, -0.48, 1.56), 1259.0),
}
LIDAR_TRANSLATION = (0.94, 0.0, 1.84)
LIDAR_ELEVATIONS_DEG = np.linspace(-30.67, 10.67, 32)
LIDAR_AZIMUTHS = 1084
LIDAR_SWEEPS = 10
SWEEP_PERIOD = 0.05
LIDAR_MAX_RANGE = 70.0


# ----------------------------------------------------------------------------- geometry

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
    for a, b in zip(p[:-1], p[1:]):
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


# ----------------------------------------------------------------------------- scene layout

@dataclass
class Scene:
    """A road layout in the lidar frame: GT elements plus what the sensors see."""

    kind: str
    dividers: list = field(default_factory=list)
    boundaries: list = field(default_factory=list)
    crossings: list = field(default_factory=list)
    sidewalks: list = field(default_factory=list)  # (polyline, width m) drawn under the areas
    areas: list = field(default_factory=list)      # (polygon, material) filled in order
    strips: list = field(default_factory=list)     # (polyline, width m, material) thick lines
    paints: list = field(default_factory=list)     # (polyline, width m, material)
    zebras: list = field(default_factory=list)     # stripe polygons
    walls: list = field(default_factory=list)      # (p0, p1, height, rgb, intensity)
    poles: list = field(default_factory=list)      # (centre, radius, height, rgb, intensity)

    def ground_truth(self, box=PC_RANGE) -> list[MapElement]:
        out = []
        for p in self.dividers:
            out += [MapElement("divider", q) for q in clip_polyline(p, box)]
        for poly in self.crossings:
            ring = clip_polygon(poly, box)
            if ring is not None:
                out.append(MapElement("ped_crossing", np.concatenate([ring, ring[:1]])))
        for p in self.boundaries:
            out += [MapElement("boundary", q) for q in clip_polyline(p, box)]
        return out


@dataclass(frozen=True)
class Lanes:
    n_fwd: int
    n_back: int
    width: float
    shoulder_r: float
    shoulder_l: float

    @property
    def right(self) -> float:
        return self.n_fwd * self.width + self.shoulder_r

    @property
    def left(self) -> float:
        return self.n_back * self.width + self.shoulder_l


def sample_lanes(rng, max_lanes: int = 4, one_way_p: float = 0.12) -> Lanes:
    n_fwd = int(rng.integers(1, max_lanes + 1))
    n_back = 0 if rng.random() < one_way_p else int(rng.integers(1, max_lanes + 1))
    return Lanes(n_fwd, n_back, float(rng.uniform(2.9, 3.7)), float(rng.uniform(0.2, 0.8)),
                 float(rng.uniform(0.2, 0.8)))


def add_dividers(scene: Scene, road: RoadFrame, lanes: Lanes, spans, rng, step: float) -> None:
    """Lane dividers (dashed white) and the centre line (solid yellow, sometimes double)."""
    dash = (float(rng.uniform(2.5, 4.0)), float(rng.uniform(4.0, 8.0)))
    double = rng.random() < 0.6
    offsets = [i * lanes.width for i in range(1, lanes.n_fwd)] + [-i * lanes.width for i in range(1, lanes.n_back)]
    for s0, s1 in spans:
        for d in offsets:
            line = road.line(d, s0, s1, step)
            scene.dividers.append(line)
            scene.paints += [(q, 0.15, WHITE) for q in split_dashes(line, *dash, phase=float(rng.uniform(0, 9)))]
        if lanes.n_fwd > 0 and lanes.n_back > 0:
            scene.dividers.append(road.line(0.0, s0, s1, step))
            for d in ((-0.12, 0.12) if double else (0.0,)):
                scene.paints.append((road.line(d, s0, s1, step), 0.12, YELLOW))


def add_crossing(scene: Scene, road: RoadFrame, d0: float, d1: float, s0: float, s1: float,
                 along_road: bool) -> None:
    """A zebra crossing on ``road`` spanning offsets [d0, d1] and arc lengths [s0, s1]."""
    scene.crossings.append(road.strip(d0, d1, s0, s1, step=1.0))
    if along_road:
        for a in np.arange(d0 + 0.3, d1 - 0.5, 1.0):
            scene.zebras.append(road.strip(a, a + 0.5, s0 + 0.1, s1 - 0.1, step=1.0))
    else:
        for a in np.arange(s0 + 0.3, s1 - 0.5, 1.0):
            scene.zebras.append(road.strip(d0 + 0.1, d1 - 0.1, a, a + 0.5, step=1.0))


def wall_color(rng) -> tuple:
    base = rng.choice([[150, 140, 130], [120, 110, 100], [170, 160, 150], [110, 115, 125], [160, 120, 95]])
    return tuple(int(np.clip(c + rng.normal(0, 12), 30, 230)) for c in base)


def add_walls(scene: Scene, path: np.ndarray, rng, gap_p: float = 0.25) -> None:
    """Building fronts along ``path`` as 6-20 m segments with random gaps and heights."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = float(rng.uniform(0, 5))
    while s < cum[-1]:
        length = float(rng.uniform(6, 20))
        e = min(s + length, cum[-1])
        if rng.random() > gap_p and e - s > 2:
            p0 = np.array([np.interp(s, cum, path[:, 0]), np.interp(s, cum, path[:, 1])])
            p1 = np.array([np.interp(e, cum, path[:, 0]), np.interp(e, cum, path[:, 1])])
            scene.walls.append((p0, p1, float(rng.uniform(3, 16)), wall_color(rng), float(rng.uniform(15, 60))))
        s = e + float(rng.uniform(0, 4))


def add_poles(scene: Scene, path: np.ndarray, rng) -> None:
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    for s in np.arange(float(rng.uniform(0, 20)), cum[-1], float(rng.uniform(15, 35))):
        c = np.array([np.interp(s, cum, path[:, 0]), np.interp(s, cum, path[:, 1])])
        scene.poles.append((c, float(rng.uniform(0.08, 0.16)), float(rng.uniform(3.5, 8.0)),
                            (90, 92, 95), float(rng.uniform(60, 120))))


def add_roadside(scene: Scene, curb: np.ndarray, outward: float, rng, sidewalk: float) -> None:
    """Curb strip, sidewalk, poles and walls along one road boundary; ``outward`` = +1 right, -1 left."""
    scene.sidewalks.append((curb, 2 * sidewalk))
    scene.strips.append((offset_polyline(curb, outward * 0.1), 0.22, CURB))
    add_poles(scene, offset_polyline(curb, outward * 0.6), rng)
    add_walls(scene, offset_polyline(curb, outward * (sidewalk + float(rng.uniform(0.3, 6.0)))), rng)


def ego_road(rng, lanes: Lanes, curvature: float = 0.0) -> RoadFrame:
    """Main road frame placed so that the ego (lidar origin) drives in one of its forward lanes."""
    lane = int(rng.integers(0, lanes.n_fwd))
    d_ego = (lane + 0.5) * lanes.width + float(rng.normal(0, 0.25))
    heading = float(rng.normal(0, math.radians(3)))
    origin = (-d_ego * math.cos(heading), d_ego * math.sin(heading))
    return RoadFrame(origin, heading, curvature)


def road_scene(rng, kind: str) -> Scene:
    """Straight or curved road, with an optional mid-block zebra crossing."""
    lanes = sample_lanes(rng)
    curvature = 0.0
    if kind == "curved":
        curvature = float(rng.choice([-1, 1]) / rng.uniform(35, 160))
    road = ego_road(rng, lanes, curvature)
    half = ROAD_HALF_LENGTH if curvature == 0 else min(ROAD_HALF_LENGTH, 1.6 / abs(curvature))
    step = 2.0 if curvature == 0 else 1.0
    scene = Scene(kind)
    spans = [(-half, half)]
    if rng.random() < 0.45:
        s0 = float(rng.uniform(-25, 22))
        depth = float(rng.uniform(3, 5))
        add_crossing(scene, road, -lanes.left, lanes.right, s0, s0 + depth, along_road=True)
        spans = [(-half, s0 - 1.0), (s0 + depth + 1.0, half)]
    add_dividers(scene, road, lanes, spans, rng, step)
    scene.areas.append((road.strip(-lanes.left, lanes.right, -half, half, step), ASPHALT))
    sidewalk = float(rng.uniform(1.5, 4.0))
    for side, d in ((1, lanes.right), (-1, -lanes.left)):
        curb = road.line(d, -half, half, step)
        scene.boundaries.append(curb)
        add_roadside(scene, curb, side, rng, sidewalk)
    return scene


def quadrant_curb(main: RoadFrame, s_j: float, sign_s: int, sign_d: int, h: float, d_edge: float,
                  radius: float, far: float) -> np.ndarray:
    """Curb of one junction corner: main-road edge, fillet arc, cross-road edge (main-road s, d)."""
    theta = np.linspace(-0.5 * math.pi, -math.pi, 9)
    a = np.concatenate([[far], h + radius + radius * np.cos(theta), [h]])
    b = np.concatenate([[d_edge], d_edge + radius + radius * np.sin(theta), [far]])
    return main.point(s_j + sign_s * a, sign_d * b)


def junction_scene(rng) -> Scene:
    """Four-way or T junction of the ego road (straight) with a perpendicular cross road."""
    lanes = sample_lanes(rng, max_lanes=3)
    cross = sample_lanes(rng, max_lanes=2, one_way_p=0.1)
    main = ego_road(rng, lanes)
    scene = Scene("junction")
    s_j = float(rng.uniform(-12, 26))
    h_near, h_far = cross.right, cross.left
    radius = float(rng.uniform(3, 8))
    arms = [1, -1] if rng.random() < 0.6 else [int(rng.choice([1, -1]))]
    far = half = ROAD_HALF_LENGTH
    sidewalk = float(rng.uniform(1.5, 3.5))
    edge = {1: lanes.right, -1: lanes.left}
    gap = radius + 0.5

    scene.areas.append((main.strip(-lanes.left, lanes.right, -half, half), ASPHALT))
    for sd in arms:
        scene.areas.append((main.strip(sd * edge[sd], sd * far, s_j - h_near, s_j + h_far), ASPHALT))
        for ss, h in ((-1, h_near), (1, h_far)):
            curb = quadrant_curb(main, s_j, ss, sd, h, edge[sd], radius, far)
            scene.boundaries.append(curb)
            corner = main.point(s_j + ss * h, sd * edge[sd])
            scene.areas.append((np.concatenate([corner[None], curb[1:-1]]), ASPHALT))
            add_roadside(scene, curb, -sd * ss, rng, sidewalk)
    for sd in (1, -1):
        if sd not in arms:
            curb = main.line(sd * edge[sd], -half, half)
            scene.boundaries.append(curb)
            add_roadside(scene, curb, sd, rng, sidewalk)

    spans, depth = [], float(rng.uniform(3, 5))
    for ss, h in ((-1, h_near), (1, h_far)):
        stop = h + gap
        if rng.random() < 0.75:
            s0, s1 = sorted((s_j + ss * stop, s_j + ss * (stop + depth)))
            add_crossing(scene, main, -lanes.left, lanes.right, s0, s1, along_road=True)
            stop += depth
        entering = (0.0, lanes.n_fwd * lanes.width) if ss < 0 else (-lanes.n_back * lanes.width, 0.0)
        if entering[1] > entering[0]:
            line_s = s_j + ss * (stop + 1.0)
            scene.paints.append((main.point([line_s, line_s], entering), 0.4, WHITE))
        stop += 1.5
        spans.append((-half, s_j - stop) if ss < 0 else (s_j + stop, half))
    add_dividers(scene, main, lanes, spans, rng, 2.0)

    for sd in arms:
        start = edge[sd] + gap
        if rng.random() < 0.7:
            add_crossing(scene, main, sd * start, sd * (start + depth), s_j - h_near, s_j + h_far, along_road=False)
            start += depth + 1.0
        arm = RoadFrame(tuple(main.point(s_j, sd * start)), main.heading + sd * 0.5 * math.pi)
        arm_lanes = cross if sd > 0 else Lanes(cross.n_back, cross.n_fwd, cross.width, cross.shoulder_l,
                                               cross.shoulder_r)
        add_dividers(scene, arm, arm_lanes, [(0.0, far - start)], rng, 2.0)
    return scene


LAYOUTS = ("straight", "curved", "junction")


def sample_scene(rng, kind: str | None = None) -> Scene:
    kind = kind or str(rng.choice(LAYOUTS, p=[0.35, 0.3, 0.35]))
    if kind not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {kind!r}")
    return junction_scene(rng) if kind == "junction" else road_scene(rng, kind)


# ----------------------------------------------------------------------------- raster

@dataclass
class GroundRaster:
    """Top-down material and colour rasters over RASTER_X x RASTER_Y (row 0 = far +y)."""

    material: np.ndarray
    color: np.ndarray
    res: float = RASTER_RES
    x0: float = RASTER_X[0] + RASTER_RES / 2
    y0: float = RASTER_Y[1] - RASTER_RES / 2

    def affine(self) -> np.ndarray:
        """3x3 map from raster pixel (col, row, 1) to lidar (x, y, 1)."""
        return np.array([[self.res, 0, self.x0], [0, -self.res, self.y0], [0, 0, 1.0]])

    def lookup(self, xy: np.ndarray) -> np.ndarray:
        col = np.rint((xy[:, 0] - self.x0) / self.res).astype(np.int64)
        row = np.rint((self.y0 - xy[:, 1]) / self.res).astype(np.int64)
        h, w = self.material.shape
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        out = np.full(len(xy), GRASS, dtype=np.uint8)
        out[inside] = self.material[row[inside], col[inside]]
        return out


SHIFT = 3


def _pix(p: np.ndarray) -> np.ndarray:
    col = (p[:, 0] - (RASTER_X[0] + RASTER_RES / 2)) / RASTER_RES
    row = ((RASTER_Y[1] - RASTER_RES / 2) - p[:, 1]) / RASTER_RES
    return np.rint(np.stack([col, row], -1) * (1 << SHIFT)).astype(np.int32)


def sample_palette(rng) -> np.ndarray:
    grass = rng.choice([[78, 98, 52], [96, 104, 70], [120, 110, 84], [70, 88, 60]])
    asphalt = rng.uniform(62, 105) + rng.normal(0, 3, 3)
    sidewalk = rng.uniform(125, 165) + np.array([6.0, 2.0, -4.0]) + rng.normal(0, 3, 3)
    curb = sidewalk + rng.uniform(15, 35)
    white = rng.uniform(200, 235) + rng.normal(0, 3, 3)
    yellow = np.array([215, 180, 60]) + rng.normal(0, 8, 3)
    return np.clip(np.array([grass, asphalt, sidewalk, curb, white, yellow], dtype=np.float64), 0, 255).astype(np.uint8)


def rasterize(scene: Scene, rng) -> GroundRaster:
    """Paint the scene into material and colour rasters (anti-aliased colour, hard material)."""
    import cv2

    h = int(round((RASTER_Y[1] - RASTER_Y[0]) / RASTER_RES))
    w = int(round((RASTER_X[1] - RASTER_X[0]) / RASTER_RES))
    palette = sample_palette(rng)
    mat = np.full((h, w), GRASS, dtype=np.uint8)
    col = np.empty((h, w, 3), dtype=np.uint8)
    col[:] = palette[GRASS]

    def color(m):
        return tuple(int(c) for c in palette[m])

    def thick(width_m):
        return max(1, int(round(width_m / RASTER_RES)))

    for line, width_m in scene.sidewalks:
        pts = [_pix(line)]
        cv2.polylines(mat, pts, False, SIDEWALK, thick(width_m), cv2.LINE_8, SHIFT)
        cv2.polylines(col, pts, False, color(SIDEWALK), thick(width_m), cv2.LINE_AA, SHIFT)
    for poly, m in scene.areas:
        pts = [_pix(poly)]
        cv2.fillPoly(mat, pts, m, cv2.LINE_8, SHIFT)
        cv2.fillPoly(col, pts, color(m), cv2.LINE_AA, SHIFT)
    for layer in (scene.strips, scene.paints):
        for line, width_m, m in layer:
            pts = [_pix(line)]
            cv2.polylines(mat, pts, False, m, thick(width_m), cv2.LINE_8, SHIFT)
            cv2.polylines(col, pts, False, color(m), thick(width_m), cv2.LINE_AA, SHIFT)
    for poly in scene.zebras:
        pts = [_pix(poly)]
        cv2.fillPoly(mat, pts, WHITE, cv2.LINE_8, SHIFT)
        cv2.fillPoly(col, pts, color(WHITE), cv2.LINE_AA, SHIFT)
    return GroundRaster(mat, add_texture(col, mat, rng))


@lru_cache(maxsize=1)
def _grain(h: int, w: int) -> np.ndarray:
    return np.random.default_rng(12345).normal(0, 6, (h, w)).astype(np.float32)


def add_texture(col: np.ndarray, mat: np.ndarray, rng) -> np.ndarray:
    """Blotchy low-frequency shading plus fine grain (grain tile is cached, offset per frame)."""
    import cv2

    h, w = mat.shape
    blotch = cv2.resize(rng.normal(0, 9, (h // 32, w // 32)).astype(np.float32), (w, h),
                        interpolation=cv2.INTER_CUBIC)
    gh, gw = h // 4, w // 4
    grain = np.roll(_grain(gh, gw), (int(rng.integers(gh)), int(rng.integers(gw))), axis=(0, 1))
    shade = blotch + cv2.resize(grain, (w, h), interpolation=cv2.INTER_LINEAR)
    shade[mat >= WHITE] *= 0.4
    return cv2.add(col.astype(np.int16), cv2.merge([shade.astype(np.int16)] * 3), dtype=cv2.CV_8U)


# ----------------------------------------------------------------------------- rig and cameras

@dataclass
class Rig:
    intrinsics: dict
    camera2ego: dict
    lidar2ego: np.ndarray

    @property
    def lidar_height(self) -> float:
        return float(self.lidar2ego[2, 3])


def sample_rig(rng, jitter: bool = True) -> Rig:
    """nuScenes-like calibration with small per-frame jitter (degrees, centimetres, 1% focal)."""
    j = 1.0 if jitter else 0.0
    intr, c2e = {}, {}
    for name in CAMERA_NAMES:
        yaw, t, f = RIG[name]
        f = f * (1 + j * rng.normal(0, 0.01))
        intr[name] = np.array([[f, 0, 800 + j * rng.normal(0, 8)], [0, f, 450 + j * rng.normal(0, 8)], [0, 0, 1.0]])
        r = (rot_z(math.radians(yaw + j * rng.normal(0, 0.5))) @ rot_y(math.radians(0.5 + j * rng.normal(0, 0.6)))
             @ rot_x(math.radians(j * rng.normal(0, 0.3))) @ CAM_BASE)
        c2e[name] = rigid(r, np.asarray(t) + j * rng.normal(0, 0.01, 3))
    lidar = rigid(rot_z(math.radians(-90.0 + j * rng.normal(0, 0.2))),
                  np.asarray(LIDAR_TRANSLATION) + j * rng.normal(0, 0.01, 3))
    return Rig(intr, c2e, lidar)


@dataclass(frozen=True)
class Look:
    """Per-frame appearance: sky, haze, exposure."""

    horizon: np.ndarray
    zenith: np.ndarray
    tree: np.ndarray
    fog_length: float
    skyline: np.ndarray  # (K, 3): amplitude deg, frequency, phase

    def skyline_deg(self, az: np.ndarray) -> np.ndarray:
        """Height of the distant tree line (degrees above the horizon) at bearing ``az``."""
        grid = np.linspace(-math.pi, math.pi, 4097)
        a, k, ph = self.skyline[:, 0], self.skyline[:, 1], self.skyline[:, 2]
        table = np.clip(1.2 + (a * np.sin(k * grid[:, None] + ph)).sum(-1), 0, None)
        return np.interp(az, grid, table)


def sample_look(rng) -> Look:
    horizon = np.array([200, 210, 222]) + rng.normal(0, 10, 3)
    zenith = np.array([95, 140, 205]) + rng.normal(0, 15, 3)
    tree = np.array([60, 75, 55]) + rng.normal(0, 8, 3)
    sky = np.stack([rng.uniform(0.1, 0.6, 16), rng.integers(3, 120, 16), rng.uniform(0, 2 * math.pi, 16)], -1)
    return Look(np.clip(horizon, 0, 255), np.clip(zenith, 0, 255), np.clip(tree, 0, 255),
                float(rng.uniform(60, 120)), sky)


def camera_pose_in_lidar(rig: Rig, name: str) -> np.ndarray:
    return rigid_inverse(rig.lidar2ego) @ rig.camera2ego[name]


def ground_homography(rig: Rig, name: str, raster: GroundRaster) -> np.ndarray:
    """3x3 map raster pixel -> image pixel through the ground plane z = -lidar height."""
    cam_from_lidar = rigid_inverse(camera_pose_in_lidar(rig, name))
    r, t = cam_from_lidar[:3, :3], cam_from_lidar[:3, 3]
    z_ground = -rig.lidar_height
    plane = np.stack([r[:, 0], r[:, 1], r[:, 2] * z_ground + t], axis=1)
    return rig.intrinsics[name] @ plane @ raster.affine()


def sky_layer(rig: Rig, name: str, look: Look, step: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Low-resolution (haze weight, sky colour) for one camera, upsampled by the caller."""
    h, w = IMAGE_HW[0] // step, IMAGE_HW[1] // step
    u = (np.arange(w) + 0.5) * step - 0.5
    v = (np.arange(h) + 0.5) * step - 0.5
    pix = np.stack(np.broadcast_arrays(u[None, :], v[:, None], np.ones((1, 1))), -1)
    pose = camera_pose_in_lidar(rig, name)
    rays = pix @ np.linalg.inv(rig.intrinsics[name]).T @ pose[:3, :3].T
    horiz = np.hypot(rays[..., 0], rays[..., 1])
    elev = np.degrees(np.arctan2(rays[..., 2], horiz))
    height = pose[2, 3] + rig.lidar_height
    dist = np.where(rays[..., 2] < 0, height * horiz / np.maximum(-rays[..., 2], 1e-9), np.inf)
    haze = 1.0 - np.exp(-dist / look.fog_length)
    t = np.clip(elev / 35.0, 0, 1)[..., None] ** 0.7
    sky = look.horizon * (1 - t) + look.zenith * t
    az = np.arctan2(rays[..., 0], rays[..., 1])
    trees = (elev >= 0) & (elev < look.skyline_deg(az))
    sky[trees] = 0.6 * look.tree + 0.4 * look.horizon
    haze[elev >= 0] = 1.0
    return haze.astype(np.float32), np.clip(sky, 0, 255).astype(np.uint8)


def clip_near(poly_cam: np.ndarray, near: float = 0.1) -> np.ndarray:
    """Clip a camera-frame polygon to z >= near."""
    out = []
    for i, cur in enumerate(poly_cam):
        prev = poly_cam[i - 1]
        if (cur[2] >= near) != (prev[2] >= near):
            t = (near - prev[2]) / (cur[2] - prev[2])
            out.append(prev + t * (cur - prev))
        if cur[2] >= near:
            out.append(cur)
    return np.array(out)


def vertical_quads(scene: Scene, cam_from_lidar: np.ndarray, z0: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Walls and poles as (4 x 3 camera-frame corners, shaded RGB); poles face the camera."""
    r, t = cam_from_lidar[:3, :3], cam_from_lidar[:3, 3]
    quads = []
    for p0, p1, height, rgb, _ in scene.walls:
        corners = np.array([[p0[0], p0[1], z0], [p1[0], p1[1], z0], [p1[0], p1[1], z0 + height],
                            [p0[0], p0[1], z0 + height]])
        normal = np.array([p1[1] - p0[1], p0[0] - p1[0]]) / max(np.linalg.norm(p1 - p0), 1e-9)
        shade = 0.75 + 0.25 * abs(normal @ np.array([0.6, 0.8]))
        quads.append((corners @ r.T + t, np.asarray(rgb, dtype=np.float64) * shade))
    for c, radius, height, rgb, _ in scene.poles:
        bottom, top = np.array([[c[0], c[1], z0], [c[0], c[1], z0 + height]]) @ r.T + t
        off = np.array([radius, 0.0, 0.0])
        quads.append((np.array([bottom - off, bottom + off, top + off, top - off]), np.asarray(rgb, dtype=np.float64)))
    return quads


def draw_vertical(img: np.ndarray, rig: Rig, name: str, scene: Scene, look: Look) -> None:
    """Paint walls and poles far to near, hazed by distance, clipped at the camera's near plane."""
    import cv2

    cam_from_lidar = rigid_inverse(camera_pose_in_lidar(rig, name))
    k = rig.intrinsics[name]
    drawn = []
    for pts, rgb in vertical_quads(scene, cam_from_lidar, -rig.lidar_height):
        dist = float(np.linalg.norm(pts.mean(0)))
        if (pts[:, 2] > 0.1).any() and dist < 150:
            drawn.append((dist, pts, rgb))
    for dist, pts, rgb in sorted(drawn, key=lambda x: -x[0]):
        poly = clip_near(pts)
        if len(poly) < 3:
            continue
        uv = poly @ k.T
        uv = uv[:, :2] / uv[:, 2:3]
        if np.abs(uv).max() > 1e6:
            continue
        a = 1.0 - math.exp(-dist / look.fog_length)
        color = tuple(float(x) for x in rgb * (1 - a) + look.horizon * a)
        cv2.fillPoly(img, [np.rint(uv * 8).astype(np.int32)], color, cv2.LINE_AA, 3)


@lru_cache(maxsize=1)
def _sensor_noise(n: int) -> tuple[np.ndarray, np.ndarray]:
    noise = np.random.default_rng(54321).normal(0, 3.0, n)
    return (np.clip(noise, 0, 255).astype(np.uint8), np.clip(-noise, 0, 255).astype(np.uint8))


def render_camera(raster: GroundRaster, rig: Rig, name: str, scene: Scene, look: Look, rng) -> np.ndarray:
    """One 1600x900 RGB image: warped ground, haze and sky, vertical structures, sensor noise."""
    import cv2

    h, w = IMAGE_HW
    mean = tuple(float(c) for c in raster.color[::64, ::64].reshape(-1, 3).mean(0))
    ground = cv2.warpPerspective(raster.color, ground_homography(rig, name, raster), (w, h),
                                 flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=mean)
    haze, sky = sky_layer(rig, name, look)
    haze = cv2.resize(haze, (w, h), interpolation=cv2.INTER_LINEAR)
    sky = cv2.resize(sky, (w, h), interpolation=cv2.INTER_LINEAR)
    img = cv2.blendLinear(ground, sky, 1.0 - haze, haze)
    draw_vertical(img, rig, name, scene, look)
    gain, bias = float(rng.uniform(0.85, 1.12)), float(rng.normal(0, 6))
    img = cv2.convertScaleAbs(img, alpha=gain, beta=bias)
    size = h * w * 3
    pos, neg = _sensor_noise(size + 65537)
    off = int(rng.integers(0, 65537))
    img = cv2.add(img, pos[off:off + size].reshape(h, w, 3))
    return cv2.subtract(img, neg[off:off + size].reshape(h, w, 3))


# ----------------------------------------------------------------------------- lidar

def vertical_hits(origins: np.ndarray, dirs: np.ndarray, scene: Scene):
    """Nearest wall/pole along horizontal rays: (range, top height above ground, intensity)."""
    shape = dirs.shape[:-1]
    best = np.full(shape, np.inf)
    top = np.zeros(shape)
    inten = np.zeros(shape)
    o = origins[:, None, :]
    if scene.walls:
        p = np.array([w[0] for w in scene.walls])
        e = np.array([w[1] for w in scene.walls]) - p
        heights = np.array([w[2] for w in scene.walls])
        wi = np.array([w[4] for w in scene.walls])
        po = p[None, None] - o[:, :, None]
        dx, dy = dirs[..., None, 0], dirs[..., None, 1]
        denom = dx * e[:, 1] - dy * e[:, 0]
        safe = np.where(np.abs(denom) < 1e-9, np.nan, denom)
        r = (po[..., 0] * e[:, 1] - po[..., 1] * e[:, 0]) / safe
        s = (po[..., 0] * dy - po[..., 1] * dx) / safe
        r = np.where((r > 0.5) & (s >= 0) & (s <= 1), r, np.inf)
        idx = np.argmin(r, axis=-1)
        rmin = np.take_along_axis(r, idx[..., None], -1)[..., 0]
        best, top, inten = rmin, heights[idx], wi[idx]
    if scene.poles:
        c = np.array([q[0] for q in scene.poles])
        rad = np.array([q[1] for q in scene.poles])
        co = c[None, None] - o[:, :, None]
        b = co[..., 0] * dirs[..., None, 0] + co[..., 1] * dirs[..., None, 1]
        disc = b * b - ((co ** 2).sum(-1) - rad ** 2)
        r = np.where(disc >= 0, b - np.sqrt(np.maximum(disc, 0)), np.inf)
        r = np.where(r > 0.5, r, np.inf)
        idx = np.argmin(r, axis=-1)
        rmin = np.take_along_axis(r, idx[..., None], -1)[..., 0]
        closer = rmin < best
        best = np.where(closer, rmin, best)
        top = np.where(closer, np.array([q[2] for q in scene.poles])[idx], top)
        inten = np.where(closer, np.array([q[4] for q in scene.poles])[idx], inten)
    return best, top, inten


def simulate_lidar(scene: Scene, raster: GroundRaster, rig: Rig, rng, speed: float,
                   sweeps: int = LIDAR_SWEEPS, azimuths: int = LIDAR_AZIMUTHS) -> np.ndarray:
    """(N, 5) float32 x, y, z, intensity, time lag in the current lidar frame (ego moves along +y)."""
    height = rig.lidar_height
    lag = SWEEP_PERIOD * np.arange(sweeps)
    origins = np.stack([np.zeros(sweeps), -speed * lag], -1)
    az = (np.arange(azimuths) / azimuths * 2 * math.pi)[None, :] + rng.uniform(0, 2 * math.pi, (sweeps, 1))
    dirs = np.stack([np.sin(az), np.cos(az)], -1)
    r_v, top_v, int_v = vertical_hits(origins, dirs, scene)
    tan_el = np.tan(np.radians(LIDAR_ELEVATIONS_DEG + rng.normal(0, 0.05, len(LIDAR_ELEVATIONS_DEG))))
    z_v = r_v[..., None] * tan_el
    hit_v = np.isfinite(r_v)[..., None] & (z_v >= -height) & (z_v <= top_v[..., None] - height)
    r_g = np.where(tan_el < 0, height / np.maximum(-tan_el, 1e-9), np.inf)
    hit_g = ~hit_v & np.isfinite(r_g)
    r = np.where(hit_v, r_v[..., None], r_g)
    slant = r * np.sqrt(1 + tan_el ** 2)
    keep = (hit_v | hit_g) & (slant <= LIDAR_MAX_RANGE) & (rng.random(r.shape) > 0.06)
    si, ai, bi = np.nonzero(keep)
    rr = r[si, ai, bi] * (1 + rng.normal(0, 0.02, len(si)) / np.maximum(slant[si, ai, bi], 1.0))
    xy = origins[si] + rr[:, None] * dirs[si, ai]
    z = rr * tan_el[bi]
    ground = hit_g[si, ai, bi]
    z[ground] = -height + rng.normal(0, 0.015, int(ground.sum()))
    intensity = np.empty(len(si))
    mat = raster.lookup(xy[ground])
    means = np.array([GROUND_INTENSITY[m][0] for m in range(6)])
    spreads = np.array([GROUND_INTENSITY[m][1] for m in range(6)])
    intensity[ground] = means[mat] + spreads[mat] * rng.standard_normal(len(mat))
    intensity[~ground] = int_v[si, ai][~ground] * rng.uniform(0.7, 1.3, int((~ground).sum()))
    pts = np.stack([xy[:, 0], xy[:, 1], z, np.clip(intensity, 0, 255), lag[si]], -1)
    return pts.astype(np.float32)


# ----------------------------------------------------------------------------- frames

def generate_frame(seed: int, index: int = 0, layout: str | None = None,
                   frame_id: str | None = None) -> SensorFrame:
    """One complete synthetic frame with ground truth; identical for identical (seed, index)."""
    rng = np.random.default_rng([int(seed), int(index)])
    scene = sample_scene(rng, layout)
    rig = sample_rig(rng)
    look = sample_look(rng)
    raster = rasterize(scene, rng)
    images = {n: render_camera(raster, rig, n, scene, look, rng) for n in CAMERA_NAMES}
    speed = float(rng.uniform(0, 12)) if rng.random() < 0.85 else 0.0
    points = simulate_lidar(scene, raster, rig, rng, speed)
    return SensorFrame(images=images, intrinsics=dict(rig.intrinsics), camera2ego=dict(rig.camera2ego),
                       lidar2ego=rig.lidar2ego, points=points, gt=scene.ground_truth(),
                       frame_id=frame_id or f"synth_{seed}_{index:04d}" + (f"_{layout}" if layout else ""))


def write_frames(out: Path, seed: int, count: int, image_format: str = "jpg", layout: str | None = None,
                 log=None) -> list[str]:
    """Write ``count`` frames under ``out/<frame_id>/`` and all GT to ``out/ground_truth.json``
    (the evaluation layout, so ``python -m admap.eval PRED out/ground_truth.json`` works)."""
    out.mkdir(parents=True, exist_ok=True)
    ids, gt_frames = [], []
    for k in range(count):
        t0 = time.perf_counter()
        frame = generate_frame(seed, k, layout)
        dt = time.perf_counter() - t0
        frame.save(out / frame.frame_id, image_format=image_format)
        ids.append(frame.frame_id)
        gt_frames.append(gt_to_json(frame.gt, frame.frame_id))
        if log:
            log(f"{frame.frame_id}: {len(frame.gt)} elements, {len(frame.points)} points, generated in {dt:.2f} s")
    (out / "ground_truth.json").write_text(json.dumps({"frames": gt_frames}))
    return ids


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m admap.data.synthetic", description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, type=Path, help="output directory")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--count", type=int, default=1)
    ap.add_argument("--format", default="jpg", choices=["jpg", "png"], help="camera image format")
    ap.add_argument("--layout", choices=LAYOUTS, help="force one road layout (default: drawn per frame)")
    args = ap.parse_args(argv)
    if args.count < 1:
        ap.error("--count must be at least 1")
    write_frames(args.out, args.seed, args.count, args.format, args.layout, log=lambda m: print(m, file=sys.stderr))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
