import copy
import math
import os
import pickle

import numpy as np
import pytest

from admap.data.frame import FrameError
from admap.data.nuscenes import NuScenesDataset, multi_sweep_points, official_lidar2img, quaternion_matrix, remove_close
from admap.data.safe_pickle import UnsafePickleError
from tests.data.tiny_datasets import matrix_quaternion, shared_nuscenes, write_bin, write_pickle

TS = 1_600_000_000_000_000


def _rot(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    y, p = math.radians(yaw_deg), math.radians(pitch_deg)
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    return rz @ ry


def _sample(tmp_path, sweeps):
    """A key frame and the given sweeps [(points, R, t, lag_us)] as files + an info dict."""
    key = np.array([[10.0, 5.0, -1.0, 30.0, 7.0],       # ring index 7 -> lag 0
                    [0.5, 0.5, 0.0, 1.0, 3.0]], np.float32)   # close, but the key frame keeps it
    write_bin(tmp_path / "samples/LIDAR_TOP/key.pcd.bin", key)
    info = {"token": "t0", "timestamp": TS, "lidar_path": "./data/nuscenes/samples/LIDAR_TOP/key.pcd.bin",
            "sweeps": []}
    for k, (pts, r, t, lag_us) in enumerate(sweeps):
        rel = f"sweeps/LIDAR_TOP/s{k}.pcd.bin"
        write_bin(tmp_path / rel, pts)
        info["sweeps"].append({"data_path": rel, "timestamp": TS - lag_us, "sensor2lidar_rotation": r,
                               "sensor2lidar_translation": np.asarray(t, dtype=np.float64)})
    return key, info


def test_sweeps_land_where_r_p_plus_t_says(tmp_path):
    r, t = _rot(30.0, 2.0), np.array([1.5, -2.0, 0.3])
    pts = np.array([[10.0, 5.0, -1.0, 33.0, 12.0],
                    [0.3, -0.9, 0.0, 9.0, 1.0],      # |x| < 1 and |y| < 1: removed
                    [0.99, 1.2, 0.5, 8.0, 2.0],      # |y| >= 1: kept
                    [-1.0, 0.0, 0.2, 7.0, 3.0]], np.float32)   # |x| == 1: kept
    r2 = _rot(-45.0, 0.0)
    pts2 = np.array([[3.0, 4.0, 0.0, 5.0, 0.0]], np.float32)
    key, info = _sample(tmp_path, [(pts, r, t, 50_000), (pts2, r2, [0.0, 0.0, 0.0], 100_250)])
    out = multi_sweep_points(info, tmp_path, "infos[0]")
    assert out.dtype == np.float32
    assert out.shape == (2 + 3 + 1, 5)
    np.testing.assert_array_equal(out[:2, :4], key[:, :4])
    np.testing.assert_array_equal(out[:2, 4], [0.0, 0.0])
    kept = pts[[0, 2, 3]].astype(np.float64)
    for i, p in enumerate(kept):
        np.testing.assert_allclose(out[2 + i, :3], r @ p[:3] + t, atol=1e-5)
        assert out[2 + i, 3] == p[3]
    np.testing.assert_allclose(out[2, :3], [r[0] @ [10, 5, -1] + 1.5, r[1] @ [10, 5, -1] - 2.0,
                                            r[2] @ [10, 5, -1] + 0.3], atol=1e-5)
    np.testing.assert_allclose(out[2:5, 4], 0.05, atol=1e-6)
    assert out[2, 4] == np.float32(TS / 1e6 - (TS - 50_000) / 1e6)
    np.testing.assert_allclose(out[5, :3], [r2[0] @ [3, 4, 0], r2[1] @ [3, 4, 0], 0.0], atol=1e-5)
    assert out[5, 4] == pytest.approx(0.10025, abs=1e-6)


def test_fewer_sweeps_are_not_padded_and_extra_ones_cut(tmp_path):
    one = np.array([[5.0, 5.0, 0.0, 1.0, 0.0]], np.float32)
    sweeps = [(one + k, np.eye(3), [0.0, 0.0, float(k)], 50_000 * (k + 1)) for k in range(3)]
    _, info = _sample(tmp_path, sweeps)
    assert len(multi_sweep_points(info, tmp_path, "i")) == 2 + 3
    first2 = multi_sweep_points(info, tmp_path, "i", sweeps_num=2)
    assert len(first2) == 2 + 2
    np.testing.assert_allclose(first2[2:, 2], [0.0, 1.0 + 1.0])
    np.testing.assert_allclose(first2[2:, 4], [0.05, 0.10], atol=1e-6)


def test_bad_sweep_fields_are_named(tmp_path):
    _, info = _sample(tmp_path, [(np.zeros((1, 5), np.float32), np.eye(3), [0.0, 0.0, 0.0], 50_000)])
    info["sweeps"][0]["timestamp"] = "soon"
    with pytest.raises(FrameError, match=r"infos\[3\]\.sweeps\[0\]\.timestamp: expected a number, got 'soon'"):
        multi_sweep_points(info, tmp_path, "infos[3]")
    info["sweeps"][0]["timestamp"] = TS
    info["sweeps"][0]["sensor2lidar_rotation"] = np.eye(2)
    with pytest.raises(FrameError, match=r"sweeps\[0\]\.sensor2lidar_rotation: expected shape \(3, 3\)"):
        multi_sweep_points(info, tmp_path, "infos[3]")
    write_bin(tmp_path / "sweeps/LIDAR_TOP/s0.pcd.bin", np.zeros(7, np.float32))
    with pytest.raises(FrameError, match=r"sweeps\[0\]\.data_path: .*expected float32 x 5 per point, got 28 bytes"):
        multi_sweep_points(info, tmp_path, "infos[3]")


def test_no_sweeps_pads_with_the_key_frame_without_close_points(tmp_path):
    key, info = _sample(tmp_path, [])
    out = multi_sweep_points(info, tmp_path, "i", sweeps_num=9)
    assert out.shape == (2 + 9 * 1, 5)
    np.testing.assert_array_equal(out[2:, :4], np.repeat(remove_close(key)[:, :4], 9, axis=0))
    assert (out[:, 4] == 0).all()


def test_quaternion_matrix_matches_a_known_rotation():
    half = math.radians(90.0) / 2
    r = quaternion_matrix([math.cos(half), 0.0, 0.0, math.sin(half)], "q")
    np.testing.assert_allclose(r, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    q = matrix_quaternion(_rot(33.0, -4.0))
    np.testing.assert_allclose(quaternion_matrix([2 * v for v in q], "q"), _rot(33.0, -4.0), atol=1e-12)
    with pytest.raises(FrameError, match="q: a zero quaternion"):
        quaternion_matrix([0, 0, 0, 0], "q")


@pytest.fixture(scope="module")
def tiny():
    return shared_nuscenes()


def test_frames_are_the_synthetic_frames(tiny):
    ds = NuScenesDataset(tiny.root, tiny.info)
    assert ds.tokens == [f.frame_id for f in tiny.frames]   # sorted by timestamp (the pickle is reversed)
    for want in tiny.frames:
        got = ds.frame(want.frame_id)
        assert got.frame_id == want.frame_id
        assert got.gt is None
        assert tuple(got.images) == tuple(want.images)
        for cam in want.images:
            np.testing.assert_array_equal(got.images[cam], want.images[cam])
            np.testing.assert_array_equal(got.intrinsics[cam], want.intrinsics[cam])
            np.testing.assert_allclose(got.camera2ego[cam], want.camera2ego[cam], atol=1e-12)
        np.testing.assert_allclose(got.lidar2ego, want.lidar2ego, atol=1e-12)
        np.testing.assert_array_equal(got.points, want.points)
        lags = np.unique(got.points[:, 4])
        assert len(lags) == 10
        assert lags[0] == 0
        np.testing.assert_allclose(lags, 0.05 * np.arange(10), atol=1e-6)
    assert ds.frame(1, with_points=False).points.shape == (0, 5)


def test_lidar2image_is_the_official_composition(tiny):
    ds = NuScenesDataset(tiny.root, tiny.info)
    frame = ds.frame(0)
    for cam, cam_info in ds.infos[0]["cams"].items():
        np.testing.assert_allclose(frame.lidar2image(cam), official_lidar2img(cam_info), rtol=1e-9, atol=1e-6)


def test_camera2ego_modes_when_the_ego_moved(tiny, tmp_path):
    """sensor2lidar carries the ego motion between the camera and the lidar timestamps."""
    data = pickle.loads(tiny.info.read_bytes())
    moved = copy.deepcopy(data)
    for info in moved["infos"]:
        cam = info["cams"]["CAM_FRONT"]
        cam["sensor2lidar_translation"] = cam["sensor2lidar_translation"] + np.array([0.0, 0.4, 0.0])
        cam["sensor2lidar_rotation"] = _rot(0.5, 0.0) @ cam["sensor2lidar_rotation"]
    info_path = write_pickle(tmp_path / "moved.pkl", moved)
    lidar = NuScenesDataset(tiny.root, info_path, camera2ego="sensor2lidar").frame(0, with_points=False)
    ego = NuScenesDataset(tiny.root, info_path).frame(0, with_points=False)
    cam_info = NuScenesDataset(tiny.root, info_path).infos[0]["cams"]["CAM_FRONT"]
    np.testing.assert_allclose(lidar.lidar2image("CAM_FRONT"), official_lidar2img(cam_info), rtol=1e-9, atol=1e-6)
    k = np.eye(4)
    k[:3, :3] = cam_info["cam_intrinsic"]
    c2e = np.eye(4)
    c2e[:3, :3] = quaternion_matrix(cam_info["sensor2ego_rotation"], "q")
    c2e[:3, 3] = cam_info["sensor2ego_translation"]
    np.testing.assert_allclose(ego.lidar2image("CAM_FRONT"), k @ np.linalg.inv(c2e) @ ego.lidar2ego, atol=1e-6)
    assert np.abs(ego.lidar2image("CAM_FRONT") - lidar.lidar2image("CAM_FRONT")).max() > 1.0


def test_errors_name_the_field(tiny, tmp_path):
    data = pickle.loads(tiny.info.read_bytes())
    bad = copy.deepcopy(data)
    first = min(bad["infos"], key=lambda e: e["timestamp"])
    del first["sweeps"]
    first["cams"]["CAM_BACK"]["data_path"] = "./data/nuscenes/samples/CAM_BACK/gone.jpg"
    ds = NuScenesDataset(tiny.root, write_pickle(tmp_path / "bad.pkl", bad))
    with pytest.raises(FrameError, match=r"infos\[0\]\.cams\.CAM_BACK\.data_path: file .*gone.jpg not found"):
        ds.frame(0)
    first["cams"]["CAM_BACK"] = data["infos"][-1]["cams"]["CAM_BACK"]
    ds = NuScenesDataset(tiny.root, write_pickle(tmp_path / "bad.pkl", bad))
    with pytest.raises(FrameError, match=r"infos\[0\]\.sweeps: missing from the info file"):
        ds.frame(0)
    with pytest.raises(FrameError, match="token 'nope' is not in"):
        ds.frame("nope")
    with pytest.raises(FrameError, match=r"outside 0\.\.1"):
        ds.frame(5)
    with pytest.raises(FrameError, match="not a directory"):
        NuScenesDataset(tmp_path / "no_root", tiny.info)
    with pytest.raises(FrameError, match=r'expected \{"infos"'):
        NuScenesDataset(tiny.root, write_pickle(tmp_path / "wrong.pkl", {"samples": []}))


class _Evil:
    def __reduce__(self):
        return os.system, ("true",)


def test_a_malicious_info_file_is_refused(tiny, tmp_path):
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"infos": [_Evil()]}, protocol=2))
    with pytest.raises(UnsafePickleError, match=r"(posix|os)\.system"):
        NuScenesDataset(tiny.root, path)


def test_client_posts_a_dataset_sample(tiny):
    import http.server
    import threading

    from admap.config.constants import NUSCENES_CAMERAS
    from admap.data.frame import decode_frame
    from serve import client

    want = tiny.frames[1]
    parts = client.dataset_parts("nuscenes", tiny.root, tiny.info, sample=want.frame_id)
    assert [p[0] for p in parts] == [*NUSCENES_CAMERAS, "calibration", "points"]
    back = decode_frame({fname: data for _, fname, _, data in parts})
    np.testing.assert_array_equal(back.points, want.points)
    np.testing.assert_array_equal(back.images["CAM_BACK"], want.images["CAM_BACK"])   # PNG: lossless
    np.testing.assert_allclose(back.camera2ego["CAM_BACK"], want.camera2ego["CAM_BACK"], atol=1e-12)
    assert "points" not in [p[0] for p in client.dataset_parts("nuscenes", tiny.root, tiny.info, index=0,
                                                                 with_points=False)]

    seen = {}

    class Stub(http.server.BaseHTTPRequestHandler):
        def do_POST(self):
            seen["path"] = self.path
            seen["body"] = self.rfile.read(int(self.headers["Content-Length"]))
            body = b'{"model_id": "stub", "num_elements": 0, "score_threshold": 0.3, "timing_ms": {}, "elements": []}'
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    server = http.server.HTTPServer(("127.0.0.1", 0), Stub)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}"
        assert client.main(["--nuscenes", str(tiny.root), "--info", str(tiny.info), "--index", "0", "--url", url,
                            "--no-points"]) == 0
        assert seen["path"] == "/predict"
        assert b'name="CAM_FRONT"; filename="CAM_FRONT.png"' in seen["body"]
        assert b'name="points"' not in seen["body"]
        assert client.main(["--nuscenes", str(tiny.root), "--info", str(tiny.info), "--sample", "nope",
                            "--url", url]) == 2
    finally:
        server.shutdown()
        server.server_close()


# ----------------------------------------------------------------------------- info-file spellings

def test_admap_info_files_read_like_maptr_ones(tiny, tmp_path):
    """ADMap's dataset reads camera_intrinsics / location / annotation; MapTR's converter writes
    cam_intrinsic / map_location. Both kinds of pickle give the same frames."""
    from tests.data.tiny_datasets import synthetic_frames, write_nuscenes

    admap = write_nuscenes(tmp_path / "admap", list(synthetic_frames()), variant="admap")
    first = min(pickle.loads(admap.info.read_bytes())["infos"], key=lambda e: e["timestamp"])
    assert "camera_intrinsics" in first["cams"]["CAM_FRONT"]
    assert "cam_intrinsic" not in first["cams"]["CAM_FRONT"]
    assert "location" in first
    assert "map_location" not in first
    a, m = NuScenesDataset(admap.root, admap.info), NuScenesDataset(tiny.root, tiny.info)
    assert a.info_variant(0) == {"intrinsics": "camera_intrinsics", "location": "location", "annotation": "annotation"}
    assert m.info_variant(0) == {"intrinsics": "cam_intrinsic", "location": "map_location", "annotation": None}
    for k in range(len(m)):
        fa, fm = a.frame(k), m.frame(k)
        np.testing.assert_array_equal(fa.points, fm.points)
        for cam in fm.images:
            np.testing.assert_array_equal(fa.intrinsics[cam], fm.intrinsics[cam])
            np.testing.assert_array_equal(fa.images[cam], fm.images[cam])
    assert a.fields_read == {"intrinsics": {"camera_intrinsics"}}
    assert m.fields_read == {"intrinsics": {"cam_intrinsic"}}
    assert a.location(0) == m.location(1) == "singapore-onenorth"
    assert a.fields_read["location"] == {"location"}
    assert m.fields_read["location"] == {"map_location"}
    ann = a.annotation(0)
    gt = admap.frames[0].gt
    assert sum(len(v) for v in ann.values()) == len(gt)
    np.testing.assert_array_equal(ann[gt[0].cls][0], gt[0].points)
    with pytest.raises(FrameError, match=r"infos\[0\]\.annotation: missing from the info file"):
        m.annotation(0)
    np.testing.assert_allclose(official_lidar2img(a.infos[0]["cams"]["CAM_BACK"]),
                               official_lidar2img(m.infos[0]["cams"]["CAM_BACK"]), atol=1e-12)


def test_a_camera_without_intrinsics_names_both_spellings(tiny, tmp_path):
    data = pickle.loads(tiny.info.read_bytes())
    for info in data["infos"]:
        del info["cams"]["CAM_BACK"]["cam_intrinsic"]
    ds = NuScenesDataset(tiny.root, write_pickle(tmp_path / "no_k.pkl", data))
    with pytest.raises(FrameError, match=r"infos\[0\]\.cams\.CAM_BACK\.cam_intrinsic: missing from the info file "
                                         r"\(looked for 'cam_intrinsic' / 'camera_intrinsics'\)"):
        ds.frame(0, with_points=False)


# ----------------------------------------------------------------------------- sweep choice

def _twelve_sweeps(tmp_path):
    sweeps = [(np.array([[5.0 + k, 5.0, 0.0, 1.0, 0.0]], np.float32), np.eye(3), [0.0, 0.0, 0.0],
               50_000 * (k + 1)) for k in range(12)]
    _, info = _sample(tmp_path, sweeps)
    return info


def test_sweep_choice_first_is_test_mode_and_random_is_the_official_draw(tmp_path):
    info = _twelve_sweeps(tmp_path)
    first = multi_sweep_points(info, tmp_path, "i")
    np.testing.assert_array_equal(first[2:, 0], 5.0 + np.arange(9))
    drawn = multi_sweep_points(info, tmp_path, "i", rng=np.random.RandomState(1000))
    order = np.random.RandomState(1000).choice(12, 9, replace=False)
    np.testing.assert_array_equal(drawn[2:, 0], 5.0 + order)      # in the order drawn, as the loader appends
    assert sorted(order.tolist()) != list(range(9))
    np.random.seed(7)
    unseeded = multi_sweep_points(info, tmp_path, "i", rng=np.random)
    np.testing.assert_array_equal(unseeded[2:, 0], 5.0 + np.random.RandomState(7).choice(12, 9, replace=False))


def test_dataset_sweep_seed_is_per_sample(tiny, tmp_path):
    data = pickle.loads(tiny.info.read_bytes())
    for info in data["infos"]:
        info["sweeps"] = info["sweeps"] + info["sweeps"][:3]       # 12 sweeps: a choice to make
    path = write_pickle(tmp_path / "more_sweeps.pkl", data)
    first = NuScenesDataset(tiny.root, path)
    seeded = NuScenesDataset(tiny.root, path, sweep_choice="random", sweep_seed=1000)
    again = NuScenesDataset(tiny.root, path, sweep_choice="random", sweep_seed=1000)
    for k in range(len(first)):
        a, b = seeded.points(k, range_filter=False), again.points(k, range_filter=False)
        np.testing.assert_array_equal(a, b)
        lags = [np.float32(v) for v in dict.fromkeys(a[:, 4].tolist())][1:]
        sweeps = seeded.infos[k]["sweeps"]
        ts = seeded.infos[k]["timestamp"]
        want = [np.float32(ts / 1e6 - sweeps[i]["timestamp"] / 1e6)
                for i in np.random.RandomState(1000 + k).choice(12, 9, replace=False)]
        assert [float(v) for v in dict.fromkeys(want)] == [float(v) for v in lags]
    assert not np.array_equal(first.points(0, range_filter=False), seeded.points(0, range_filter=False))
    with pytest.raises(FrameError, match=r"sweep_choice: expected one of \['first', 'random'\], got 'all'"):
        NuScenesDataset(tiny.root, path, sweep_choice="all")
    with pytest.raises(FrameError, match="sweep_seed: expected a non-negative integer or None"):
        NuScenesDataset(tiny.root, path, sweep_choice="random", sweep_seed=-1)


def test_client_posts_the_official_random_sweep_draw(tiny, tmp_path):
    """``python -m serve.client --sweep-choice random --sweep-seed S`` posts the reader's seeded draw."""
    from admap.data.frame import decode_frame
    from serve import client

    data = pickle.loads(tiny.info.read_bytes())
    for info in data["infos"]:
        info["sweeps"] = info["sweeps"] + info["sweeps"][:3]
    path = write_pickle(tmp_path / "more_sweeps.pkl", data)
    want = NuScenesDataset(tiny.root, path, sweep_choice="random", sweep_seed=5).frame(0).points
    parts = client.dataset_parts("nuscenes", tiny.root, path, index=0, sweep_choice="random", sweep_seed=5)
    np.testing.assert_array_equal(decode_frame({f: d for _, f, _, d in parts}).points, want)
    first = client.dataset_parts("nuscenes", tiny.root, path, index=0)
    assert not np.array_equal(decode_frame({f: d for _, f, _, d in first}).points, want)
