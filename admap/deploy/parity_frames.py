"""Deploy inputs of the export's checks: the parity gate and the int8 drift frames."""
from __future__ import annotations

import numpy as np

from admap.config.presets import ADMapConfig
from admap.deploy.frame_inputs import frame_inputs, resample_points
from admap.deploy.sample_inputs import sample_inputs


def parity_frames(cfg: ADMapConfig, counts: list[int], seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Realistic deploy inputs: synthetic scenes through :func:`frame_inputs` (clouds resampled
    to ``counts``, 0 = the whole cloud), or the seeded sample rig where the synthetic scenes do
    not have the config's cameras."""
    from admap.data.synthetic import SYNTHETIC_CAMERAS, generate_frame

    frames = []
    for i, n in enumerate(counts):
        if set(cfg.camera_names) <= set(SYNTHETIC_CAMERAS):
            arrays = frame_inputs(generate_frame(seed + i), cfg).arrays
            if cfg.fusion and n:
                arrays = resample_points(arrays, n, seed + i)
        else:
            arrays = {k: v.numpy() for k, v in sample_inputs(cfg, num_points=n or 30_000, seed=seed + i).items()}
        frames.append(arrays)
    return frames
