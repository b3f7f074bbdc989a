"""Camera rendering of a synthetic scene: a nuScenes-like rig (1600x900), the ground plane as a
homography of the raster (one ``cv2.warpPerspective``), a low-resolution sky / haze layer and
projected wall and pole quads.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from admap.data.frame import CAMERA_NAMES, rigid_inverse
from admap.data.synthetic.geometry import CAM_BASE, rigid, rot_x, rot_y, rot_z
from admap.data.synthetic.raster import GroundRaster
from admap.data.synthetic.scene import Scene

SYNTHETIC_CAMERAS = CAMERA_NAMES
IMAGE_HW = (900, 1600)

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
