"""The lidar simulator of the synthetic scenes: a 32-beam spinning lidar (HDL-32E elevations, as on
the nuScenes car), 10 sweeps at 20 Hz with the time lag in column 4. Walls and poles are
vertical, so their ranges are found once per (sweep, azimuth) and shared by all beams; ground
returns read the material raster (paint is bright).
"""
from __future__ import annotations

import math

import numpy as np

from admap.data.synthetic.cameras import Rig
from admap.data.synthetic.raster import GroundRaster
from admap.data.synthetic.scene import ASPHALT, CURB, GRASS, SIDEWALK, WHITE, YELLOW, Scene

# lidar intensity (mean, spread) per ground material
GROUND_INTENSITY = {GRASS: (6.0, 3.0), ASPHALT: (4.0, 2.0), SIDEWALK: (12.0, 4.0),
                    CURB: (18.0, 5.0), WHITE: (70.0, 15.0), YELLOW: (55.0, 12.0)}
LIDAR_ELEVATIONS_DEG = np.linspace(-30.67, 10.67, 32)
LIDAR_AZIMUTHS = 1084
LIDAR_SWEEPS = 10
SWEEP_PERIOD = 0.05
LIDAR_MAX_RANGE = 70.0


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
