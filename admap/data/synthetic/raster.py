"""The top-down ground raster of a scene (material + colour at 5 cm) that both sensors read.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from admap.data.synthetic.scene import GRASS, SIDEWALK, WHITE, Scene

RASTER_RES = 0.05
RASTER_X = (-40.0, 40.0)
RASTER_Y = (-80.0, 80.0)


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
