"""Golden-fixture checks: run one of our modules on a fixture made by the official code.

A fixture directory holds ``meta.json`` (official class, constructor kwargs, input and
output names, tolerance), ``state_dict.npz`` (official key names), ``inputs.npz`` and
``outputs.npz``. Runners, one per official class, build our module from the metadata,
load the state_dict strictly and return the outputs named in ``meta['outputs']``.
"""
from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

RUNNERS: dict[str, Callable[[Fixture], dict[str, np.ndarray]]] = {}

# Outputs whose float32 rounding noise is larger than their fixture's tolerance, and the
# bound checked instead. In e2e_fusion_small the camera BEV sums many frustum features
# weighted by depth probabilities, and the deep camera path before it amplifies rounding:
# the fixture's own cam_bev_c16 (fused_bev_c16) is 2.3e-3 (1.7e-3) from a float64
# evaluation of the same model, ours 7.8e-4 (5.6e-4), and our 1- and 2-thread runs differ
# by 8.8e-4 (6.3e-4). Measured with ``scripts/golden_float64.py``; the final outputs keep
# the fixture's 1e-3.
NOISE_BOUNDS: dict[tuple[str, str], float] = {
    ("e2e_fusion_small", "cam_bev_c16"): 5e-3,
    ("e2e_fusion_small", "fused_bev_c16"): 5e-3,
}


class FixtureError(RuntimeError):
    """The fixture is malformed or names something we cannot build."""


def register(*official_classes: str):
    """Register a runner for the given official class names."""

    def deco(fn):
        for name in official_classes:
            RUNNERS[name] = fn
        return fn

    return deco


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    if not path.exists():
        return {}
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@dataclass
class Fixture:
    """One fixture directory, loaded."""

    path: Path
    meta: dict
    state_dict: dict[str, torch.Tensor]
    inputs: dict[str, np.ndarray]
    outputs: dict[str, np.ndarray]
    golden_root: Path = field(default=None)

    @classmethod
    def load(cls, path: str | Path) -> Fixture:
        path = Path(path)
        meta_path = path / "meta.json"
        if not meta_path.exists():
            raise FixtureError(f"{path}: no meta.json; not a fixture directory")
        meta = json.loads(meta_path.read_text())
        for key in ("official_class", "inputs", "outputs"):
            if key not in meta:
                raise FixtureError(f"{meta_path}: missing required key {key!r}")
        golden_root = path.parent
        sd_file = path / "state_dict.npz"
        if meta.get("state_dict"):
            sd_file = golden_root / meta["state_dict"]
            if not sd_file.exists():
                raise FixtureError(f"{meta_path}: state_dict file {sd_file} not found")
        sd = {k: torch.from_numpy(np.array(v)) for k, v in _load_npz(sd_file).items()}
        return cls(path, meta, sd, _load_npz(path / "inputs.npz"),
                   _load_npz(path / "outputs.npz"), golden_root)

    @property
    def kwargs(self) -> dict:
        return dict(self.meta.get("module_kwargs") or {})

    @property
    def tolerance(self) -> float:
        return float(self.meta.get("tolerance", 1e-4))

    def input(self, name: str) -> torch.Tensor:
        if name not in self.inputs:
            raise FixtureError(f"{self.path}: input {name!r} missing from inputs.npz")
        return torch.from_numpy(np.array(self.inputs[name]))

    def input_list(self, name: str) -> list[torch.Tensor]:
        """Per-sample list stored as name_0, name_1, ..."""
        out, i = [], 0
        while f"{name}_{i}" in self.inputs:
            out.append(torch.from_numpy(np.array(self.inputs[f"{name}_{i}"])))
            i += 1
        if not out:
            raise FixtureError(f"{self.path}: no {name}_0 in inputs.npz")
        return out


def is_module_fixture(path: str | Path) -> bool:
    """``path`` holds a module fixture (``meta.json`` naming an ``official_class``); a data-loading
    fixture such as ``data_nuscenes`` has a meta.json of its own layout and is checked by the
    dataset readers' tests instead."""
    meta = Path(path) / "meta.json"
    return meta.exists() and "official_class" in json.loads(meta.read_text())


def load_strict(module: torch.nn.Module, state_dict: dict[str, torch.Tensor],
                ignore_prefixes: tuple[str, ...] = ()) -> None:
    """Load a state_dict, failing on any missing, unexpected or mis-shaped key.

    Keys under ``ignore_prefixes`` are allowed to be absent from the state_dict (the
    fixture omitted sub-modules that cannot affect its outputs) or to be present but
    unused by our module.
    """
    own = module.state_dict()
    sd = {k: v for k, v in state_dict.items()}
    missing = [k for k in own if k not in sd and not k.startswith(ignore_prefixes)]
    unexpected = [k for k in sd if k not in own and not k.startswith(ignore_prefixes)]
    if missing or unexpected:
        raise FixtureError(f"state_dict mismatch: missing={missing[:10]} "
                           f"(total {len(missing)}), unexpected={unexpected[:10]} "
                           f"(total {len(unexpected)})")
    for k, v in sd.items():
        if k in own and tuple(own[k].shape) != tuple(v.shape):
            raise FixtureError(f"shape mismatch for {k}: ours {tuple(own[k].shape)}, "
                               f"fixture {tuple(v.shape)}")
    module.load_state_dict({k: v for k, v in sd.items() if k in own}, strict=False)


def align_topk(pred_scores: np.ndarray, ref_scores: np.ndarray, pred_labels: np.ndarray,
               ref_labels: np.ndarray, tol: float = 1e-5) -> np.ndarray:
    """Permutation of predicted top-k rows that matches the reference order.

    Top-k order can legitimately flip between elements whose scores are within ``tol``;
    inside each run of near-equal reference scores, rows are paired by label and score.
    Returns indices ``perm`` so that ``pred[perm]`` lines up with ``ref``.
    """
    n = len(ref_scores)
    perm = np.arange(n)
    if len(pred_scores) != n:
        return perm
    used = np.zeros(n, dtype=bool)
    for i in range(n):
        cand = [j for j in range(max(0, i - 8), min(n, i + 9))
                if not used[j] and abs(pred_scores[j] - ref_scores[i]) <= tol * 10 + 1e-6
                and pred_labels[j] == ref_labels[i]]
        if i < n and not used[i] and abs(pred_scores[i] - ref_scores[i]) <= tol * 10 + 1e-6 \
                and pred_labels[i] == ref_labels[i]:
            j = i
        elif cand:
            j = min(cand, key=lambda c: abs(pred_scores[c] - ref_scores[i]))
        else:
            j = i if not used[i] else int(np.flatnonzero(~used)[0])
        perm[i] = j
        used[j] = True
    return perm


@dataclass
class Comparison:
    name: str
    max_abs_err: float
    tolerance: float
    exact: bool
    noise_bound: bool = False

    @property
    def ok(self) -> bool:
        return self.max_abs_err <= (0.0 if self.exact else self.tolerance)


def compare(fixture: Fixture, produced: dict[str, np.ndarray]) -> list[Comparison]:
    """Compare produced outputs with the fixture's; integer outputs must match exactly."""
    results = []
    for name in fixture.meta["outputs"]:
        if name not in fixture.outputs:
            raise FixtureError(f"{fixture.path}: output {name!r} missing from outputs.npz")
        ref = np.asarray(fixture.outputs[name])
        if name not in produced:
            raise FixtureError(f"runner for {fixture.meta['official_class']} did not produce {name!r}")
        got = np.asarray(produced[name])
        exact = np.issubdtype(ref.dtype, np.integer) or ref.dtype == np.bool_
        if got.shape != ref.shape:
            results.append(Comparison(f"{name} (shape {got.shape} != {ref.shape})",
                                      float("inf"), fixture.tolerance, exact))
            continue
        err = float(np.max(np.abs(got.astype(np.float64) - ref.astype(np.float64)))) if ref.size else 0.0
        bound = NOISE_BOUNDS.get((fixture.path.name, name))
        results.append(Comparison(name, err, fixture.tolerance if bound is None else bound, exact,
                                  bound is not None))
    return results


def run_fixture(path: str | Path) -> tuple[Fixture, list[Comparison]]:
    """Load a fixture, run our matching module and compare every output."""
    from admap.golden import runners  # noqa: F401  (registers the runners)

    fixture = Fixture.load(path)
    cls = fixture.meta["official_class"]
    if cls not in RUNNERS:
        raise FixtureError(f"{fixture.path}: official class {cls!r} has no admap counterpart "
                           f"(known: {sorted(RUNNERS)})")
    torch.manual_seed(0)
    with torch.no_grad():
        produced = RUNNERS[cls](fixture)
    return fixture, compare(fixture, produced)
