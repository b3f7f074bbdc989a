"""Complete synthetic frames (six camera images, a lidar sweep stack, map ground truth), drawn from
``numpy.random.default_rng([seed, index])``, and writing them in the frame-directory layout.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from admap.data.frame import CAMERA_NAMES, SensorFrame, gt_to_json
from admap.data.synthetic.cameras import render_camera, sample_look, sample_rig
from admap.data.synthetic.lidar import simulate_lidar
from admap.data.synthetic.raster import rasterize
from admap.data.synthetic.scene import sample_scene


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
