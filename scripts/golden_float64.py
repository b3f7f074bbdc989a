"""Rounding noise of a whole-model golden fixture: ours (float32), the fixture, and both
against a float64 evaluation of the same model (the lidar branch stays float32: its
voxel cells are defined in float32 arithmetic).

    python scripts/golden_float64.py [tests/fixtures/golden/e2e_fusion_small]

Prints, per output, the max abs difference fixture vs float64, ours vs float64, ours vs
fixture, and ours at 1 thread vs 2 threads: the evidence behind ``admap.golden.NOISE_BOUNDS``.
"""
from __future__ import annotations

import copy
import sys
from pathlib import Path

import numpy as np
import torch

from admap import golden
from admap.golden import runners_model
from admap.modeling.lidar.branch import LidarBranch
from admap.modeling.model import ADMap


def run(fx, threads: int, float64: bool) -> dict[str, np.ndarray]:
    torch.set_num_threads(threads)
    if not float64:
        with torch.no_grad():
            return runners_model.run_maptr(fx)
    fx64 = copy.copy(fx)
    fx64.input = lambda name: _double(fx.input(name))
    eval_, lidar_forward = ADMap.eval, LidarBranch.forward

    def eval64(self):
        return eval_(self).double()

    def lidar32(self, points):
        return lidar_forward(copy.deepcopy(self).float(), points.float()).double()

    ADMap.eval, LidarBranch.forward = eval64, lidar32
    dtype = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        with torch.no_grad():
            return runners_model.run_maptr(fx64)
    finally:
        ADMap.eval, LidarBranch.forward = eval_, lidar_forward
        torch.set_default_dtype(dtype)


def _double(t):
    return t.double() if torch.is_tensor(t) and t.is_floating_point() else t


def main(argv: list[str]) -> int:
    path = Path(argv[0] if argv else Path(__file__).resolve().parents[1] / "tests/fixtures/golden/e2e_fusion_small")
    fx = golden.Fixture.load(path)
    ref = fx.outputs
    ours, ours1, exact = run(fx, 2, False), run(fx, 1, False), run(fx, 2, True)
    print(f"{'output':<28}{'fixture-f64':>13}{'ours-f64':>11}{'ours-fixture':>14}{'1thr-2thr':>11}")
    for name in fx.meta["outputs"]:
        if name not in exact or np.issubdtype(np.asarray(ref[name]).dtype, np.integer):
            continue
        d = [float(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)).max())
             for a, b in ((ref[name], exact[name]), (ours[name], exact[name]), (ours[name], ref[name]),
                          (ours1[name], ours[name]))]
        print(f"{name:<28}" + "".join(f"{v:>{w}.2e}" for v, w in zip(d, (13, 11, 14, 11))))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
