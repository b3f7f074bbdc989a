"""The nuScenes reader against the official loading code's own outputs (``data_nuscenes`` fixture).

The fixture is a tiny nuScenes root in the official layout and what MapTR's
``CustomLoadPointsFromFile`` / ``CustomLoadPointsFromMultiSweeps`` / ``CustomPointsRangeFilter``
and ``get_data_info`` returned for it (see its README.md). Points, counts and sample / camera
order must match exactly up to float32 rounding (rel 1e-5: ``max |a - b| / max(1, |b|)``),
matrices to rel 1e-5.
"""
import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest

from admap.data.info_files import pose
from admap.data.nuscenes import NuScenesDataset, official_lidar2img
from admap.data.points_range import NUSCENES_POINT_CLOUD_RANGE
from admap.data.preprocess import intrinsics_4x4
from tests import REPO

REL = 1e-5
COPY = REPO / "tests" / "fixtures" / "data_nuscenes"


def _root() -> Path:
    env = os.environ.get("ADMAP_SHARED")
    return Path(env) / "golden" / "data_nuscenes" if env else COPY


ROOT = _root()


def rel_diff(got, want) -> tuple[float, float]:
    """(max |a - b|, max |a - b| / max(1, |b|)) of two arrays of one shape."""
    got, want = np.asarray(got, dtype=np.float64), np.asarray(want, dtype=np.float64)
    assert got.shape == want.shape, (got.shape, want.shape)
    if got.size == 0:
        return 0.0, 0.0
    d = np.abs(got - want)
    return float(d.max()), float((d / np.maximum(1.0, np.abs(want))).max())


@pytest.fixture(scope="module")
def fixture():
    if not (ROOT / "official" / "index.json").exists():
        pytest.fail(f"the data_nuscenes fixture is missing at {ROOT} (ADMAP_SHARED={os.environ.get('ADMAP_SHARED')!r})")
    index = json.loads((ROOT / "official" / "index.json").read_text())["samples"]
    pipeline = json.loads((ROOT / "pipeline.json").read_text())
    arrays = [dict(np.load(ROOT / s["file"])) for s in index]
    return index, pipeline, arrays


def _dataset(pipeline, index, **kw) -> NuScenesDataset:
    sweeps = pipeline["CustomLoadPointsFromMultiSweeps"]
    return NuScenesDataset(ROOT / "data", ROOT / "data" / "nuscenes_map_infos_temporal_val.pkl",
                           camera_names=index[0]["cams"], sweeps_num=sweeps["sweeps_num"],
                           point_cloud_range=pipeline["CustomPointsRangeFilter"]["point_cloud_range"], **kw)


def test_the_repository_copy_matches_its_checksums():
    listed = dict(reversed(line.split(maxsplit=1)) for line in (COPY / "SHA256SUMS").read_text().splitlines())
    listed = {name.removeprefix("./"): digest for name, digest in listed.items()}
    present = {str(p.relative_to(COPY)) for p in COPY.rglob("*") if p.is_file()} - {"SHA256SUMS", "PROVENANCE.md"}
    assert present == set(listed)
    assert "official/sample_0.npz" in listed
    for name, digest in listed.items():
        assert hashlib.sha256((COPY / name).read_bytes()).hexdigest() == digest, name


def test_the_pipeline_is_the_one_the_reader_defaults_to(fixture):
    _, pipeline, _ = fixture
    assert tuple(pipeline["CustomPointsRangeFilter"]["point_cloud_range"]) == NUSCENES_POINT_CLOUD_RANGE
    sweeps = pipeline["CustomLoadPointsFromMultiSweeps"]
    assert (sweeps["sweeps_num"], sweeps["load_dim"], sweeps["use_dim"], sweeps["remove_close"],
            sweeps["pad_empty_sweeps"], sweeps["test_mode"]) == (9, 5, 5, True, True, True)


def test_sample_order_and_info_variant(fixture):
    index, pipeline, _ = fixture
    ds = _dataset(pipeline, index)
    assert ds.tokens == [s["token"] for s in index]          # the official timestamp order
    assert [s["sweeps_in_info"] for s in index] == [len(info["sweeps"]) for info in ds.infos]
    assert ds.info_variant(0) == {"intrinsics": "cam_intrinsic", "location": "map_location",
                                  "annotation": "annotation"}     # MapTR's converter, with map vectors


def test_points_match_the_official_loader(fixture):
    index, pipeline, arrays = fixture
    ds = _dataset(pipeline, index)
    drawn = _dataset(pipeline, index, sweep_choice="random", sweep_seed=1000)
    for k, (meta, want) in enumerate(zip(index, arrays)):
        raw = ds.points(k, range_filter=False)
        filtered = ds.frame(k).points
        assert len(raw) == meta["points"]
        assert len(filtered) == meta["points_range_filtered"]
        for name, got in (("points", raw), ("points_range_filtered", filtered),
                          ("points_test_mode_false", drawn.points(k, range_filter=False))):
            abs_d, rel_d = rel_diff(got, want[name])
            print(f"sample {k} {name}: n={len(got)} max abs {abs_d:.3g} max rel {rel_d:.3g}")
            assert rel_d <= REL, (k, name, rel_d)
        removed = len(raw) - len(filtered)
        print(f"sample {k}: the range filter removes {removed} of {len(raw)} points")
        assert removed > 0


def test_points_on_the_range_bounds_are_removed(fixture):
    """The fixture's clouds hold points exactly on the bounds: the strict filter removes every one."""
    index, pipeline, _arrays = fixture
    lo = np.float32(pipeline["CustomPointsRangeFilter"]["point_cloud_range"][:3])
    hi = np.float32(pipeline["CustomPointsRangeFilter"]["point_cloud_range"][3:])
    ds = _dataset(pipeline, index)
    on_bound = 0
    for k in range(len(index)):
        raw = ds.points(k, range_filter=False)[:, :3]
        inside = np.all((raw >= lo) & (raw <= hi), axis=1)
        on = inside & np.any((raw == lo) | (raw == hi), axis=1)
        on_bound += int(on.sum())
        kept = ds.frame(k).points[:, :3]
        assert not np.any((kept == lo) | (kept == hi))
    print(f"points exactly on a bound of the closed range (removed by the strict filter): {on_bound}")
    assert on_bound > 0


def test_matrices_match_get_data_info(fixture):
    index, pipeline, arrays = fixture
    ego = _dataset(pipeline, index)
    lidar = _dataset(pipeline, index, camera2ego="sensor2lidar")
    worst: dict[str, tuple[float, float]] = {}

    def check(name, got, want):
        abs_d, rel_d = rel_diff(got, want)
        a, r = worst.get(name, (0.0, 0.0))
        worst[name] = (max(a, abs_d), max(r, rel_d))
        assert rel_d <= REL, (name, rel_d)

    for k, (meta, want) in enumerate(zip(index, arrays)):
        cams = meta["cams"]
        fe, fl = ego.frame(k, with_points=False), lidar.frame(k, with_points=False)
        info = ego.infos[k]
        assert tuple(fe.images) == tuple(cams)
        for c, official_path in zip(cams, meta["img_filename"]):
            assert official_path.endswith("/".join(Path(info["cams"][c]["data_path"]).parts[-3:]))
            assert fe.images[c].shape[2] == 3
        check("camera_intrinsics", np.stack([intrinsics_4x4(fe.intrinsics[c]) for c in cams]),
              want["camera_intrinsics"])
        viewpad = np.tile(np.eye(4), (len(cams), 1, 1))
        viewpad[:, :3, :3] = [fe.intrinsics[c] for c in cams]
        check("cam_intrinsic", viewpad, want["cam_intrinsic"])
        check("camera2ego", np.stack([fe.camera2ego[c] for c in cams]).astype(np.float32), want["camera2ego"])
        check("lidar2ego", np.asarray(fe.lidar2ego, np.float32), want["lidar2ego"])
        check("lidar2img", np.stack([fl.lidar2image(c) for c in cams]), want["lidar2img"])
        check("lidar2img (official composition)", np.stack([official_lidar2img(info["cams"][c]) for c in cams]),
              want["lidar2img"])
        check("lidar2cam", np.stack([fl.lidar2camera(c) for c in cams]), want["lidar2cam"])
        ego2global = pose(info, "ego2global", "info")
        check("ego2global", ego2global, want["ego2global"])
        check("lidar2global", ego2global @ fe.lidar2ego, want["lidar2global"])
        check("camego2global", np.stack([pose(info["cams"][c], "ego2global", c) for c in cams]).astype(np.float32),
              want["camego2global"])
        check("ego2global_translation", info["ego2global_translation"], want["ego2global_translation"])
        check("ego2global_rotation", info["ego2global_rotation"], want["ego2global_rotation"])
    for name, (a, r) in worst.items():
        print(f"{name}: max abs {a:.3g} max rel {r:.3g}")
    # the ego poses of the fixture differ on purpose: camera2ego-based lidar2img is not the official one
    assert rel_diff(np.stack([fe.lidar2image(c) for c in cams]), want["lidar2img"])[1] > 1e-3
