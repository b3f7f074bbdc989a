"""Synthetic road scene layouts in the lidar frame (x right, y forward, metres): straight, curved or a
junction, with 1-4 lanes each way, dashed/solid dividers, curbs, sidewalks, zebra crossings,
walls and poles, and their map ground truth clipped to the perception range.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from admap.data.frame import MapElement
from admap.data.synthetic.geometry import (
    PC_RANGE,
    RoadFrame,
    clip_polygon,
    clip_polyline,
    offset_polyline,
    split_dashes,
)

ROAD_HALF_LENGTH = 100.0
GRASS, ASPHALT, SIDEWALK, CURB, WHITE, YELLOW = range(6)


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
