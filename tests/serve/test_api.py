"""The HTTP API against real servers: health, readiness, model info, OpenAPI, /predict answers
(checked against admap.data + admap.deploy.runtime run in this process), auth, the client CLI."""
from __future__ import annotations

import json
import socket
import subprocess
import sys

import httpx
import numpy as np
import pytest

from tests.serve.support import API_TOKEN, REPO, error_of, parts_of, post, reference_outputs, same_elements


def _elements_from_outputs(out: dict, class_names: list, threshold: float = 0.0) -> list:
    order = np.argsort(-out["scores"][0], kind="stable")
    return [{"class": class_names[int(out["labels"][0, i])], "label": int(out["labels"][0, i]),
             "score": float(out["scores"][0, i]), "points": np.round(out["pts"][0, i].astype(np.float64), 4).tolist()}
            for i in order if out["scores"][0, i] >= threshold]


def test_health_ready_model(fusion_server, fusion_model):
    manifest = json.loads((fusion_model / "manifest.json").read_text())
    assert httpx.get(fusion_server.url + "/healthz").json() == {"status": "alive"}
    ready = httpx.get(fusion_server.url + "/readyz")
    assert ready.status_code == 200
    assert ready.json()["ready"]
    assert ready.json()["model_id"] == manifest["model_id"]
    info = httpx.get(fusion_server.url + "/v1/model").json()
    assert info["model_id"] == manifest["model_id"]
    assert info["modality"] == "fusion"
    assert info["backend"] == "ort"
    assert info["camera_names"] == manifest["camera_names"]
    assert info["class_names"] == manifest["class_names"]
    assert info["inputs"] == manifest["inputs"]
    assert info["outputs"] == manifest["outputs"]
    assert info["request"]["required_parts"] == manifest["camera_names"] + ["calibration", "points"]
    assert info["request"]["limits"]["max_points"] == 300_000
    assert info["request"]["default_score_threshold"] == 0.3
    assert info["request"]["auth"] == "none"
    assert "sha256" not in json.dumps(info)


def test_openapi_describes_the_frame(fusion_server, fusion_model):
    cams = json.loads((fusion_model / "manifest.json").read_text())["camera_names"]
    spec = httpx.get(fusion_server.url + "/openapi.json").json()
    op = spec["paths"]["/predict"]["post"]
    body = op["requestBody"]["content"]["multipart/form-data"]
    props = body["schema"]["properties"]
    assert set(props) == set(cams) | {"calibration", "points"}
    assert body["schema"]["required"] == [*cams, "calibration", "points"]
    assert all(props[c]["format"] == "binary" and "JPEG or PNG" in props[c]["description"] for c in cams)
    assert "intrinsics" in props["calibration"]["description"]
    assert "lidar2ego" in props["calibration"]["description"]
    assert "little-endian float32" in props["points"]["description"]
    assert "N x 5" in props["points"]["description"]
    assert body["encoding"]["points"]["contentType"] == "application/octet-stream"
    assert body["encoding"]["calibration"]["contentType"] == "application/json"
    assert "min(900/H, 1600/W)" in op["description"]
    params = {p["name"]: p for p in op["parameters"]}
    assert "score_threshold" in params
    assert "0.3" in params["score_threshold"]["description"]
    assert {"400", "413", "415", "422", "503"} <= set(op["responses"])
    assert "security" not in op, "no ADMAP_API_TOKEN: no auth in the contract"
    assert "401" not in op["responses"], "no ADMAP_API_TOKEN: no auth in the contract"
    schemas = spec["components"]["schemas"]
    assert "class" in schemas["Element"]["properties"]
    assert "timing_ms" in schemas["PredictResponse"]["properties"]
    assert httpx.get(fusion_server.url + "/docs").status_code == 200


def test_predict_matches_the_model_run_directly(fusion_server, fusion_model, frames):
    """Server answer == admap.data.preprocess + ONNX Runtime in this process (manifest recipe)."""
    manifest = json.loads((fusion_model / "manifest.json").read_text())
    r = post(fusion_server.url, parts_of(frames[4]), {"score_threshold": 0})
    assert r.status_code == 200, r.text
    body = r.json()
    want = _elements_from_outputs(reference_outputs(fusion_model, frames[4]), manifest["class_names"])
    assert same_elements(body["elements"], want)
    assert body["model_id"] == manifest["model_id"]
    assert body["coordinate_frame"] == "lidar"
    assert body["units"] == "m"
    assert body["num_points"] == len(frames[4]["points.bin"]) // 20
    assert body["warnings"] == []
    scores = [e["score"] for e in body["elements"]]
    assert scores == sorted(scores, reverse=True)
    assert body["num_elements"] == len(scores) == manifest["config"]["max_num"]
    assert all(len(e["points"]) == manifest["config"]["num_pts"] and len(e["points"][0]) == 2 for e in body["elements"])
    t = body["timing_ms"]
    assert set(t) == {"receive", "decode", "preprocess", "queue", "inference", "postprocess", "total"}
    assert all(v >= 0 for v in t.values())
    assert t["inference"] > 0
    assert t["decode"] > 0
    assert t["total"] >= t["decode"] + t["preprocess"] + t["inference"]


def test_score_threshold(fusion_server, frames):
    everything = post(fusion_server.url, parts_of(frames[5]), {"score_threshold": 0}).json()["elements"]
    scores = sorted(e["score"] for e in everything)
    cut = scores[len(scores) // 2]
    some = post(fusion_server.url, parts_of(frames[5]), {"score_threshold": cut}).json()
    assert some["score_threshold"] == cut
    assert some["elements"] == [e for e in everything if e["score"] >= cut]
    default = post(fusion_server.url, parts_of(frames[5])).json()
    assert default["score_threshold"] == 0.3
    assert default["elements"] == [e for e in everything if e["score"] >= 0.3]


def test_binds_loopback_by_default(fusion_server):
    """Started without --host: reachable on 127.0.0.1, not on another loopback address."""
    with socket.create_connection(("127.0.0.1", fusion_server.port), timeout=5):
        pass
    with pytest.raises(ConnectionRefusedError):  # nothing listens there: refused, not a timeout
        socket.create_connection(("127.0.0.2", fusion_server.port), timeout=5).close()


def test_client_cli(fusion_server, frame_dir, tmp_path):
    out = tmp_path / "answer.json"
    run = subprocess.run([sys.executable, "-m", "serve.client", str(frame_dir), "--url", fusion_server.url,
                          "--score-threshold", "0", "--json", str(out)], cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    body = json.loads(out.read_text())
    lines = run.stdout.strip().splitlines()
    assert lines[0].startswith(f"# {body['model_id']}: {body['num_elements']} elements")
    assert len(lines) == 1 + body["num_elements"]
    first = body["elements"][0]
    assert lines[1].split()[0] == first["class"]
    assert float(lines[1].split()[1]) == pytest.approx(first["score"], abs=1e-3)
    assert f"{first['points'][0][0]:8.3f}" in lines[1]
    assert f"{first['points'][-1][1]:8.3f}" in lines[1]


def test_client_cli_errors(camera_server, frame_dir, tmp_path):
    denied = subprocess.run([sys.executable, "-m", "serve.client", str(frame_dir), "--url", camera_server.url],
                            cwd=REPO, capture_output=True, text=True, timeout=120)
    assert denied.returncode == 1
    assert "401" in denied.stderr
    assert "authorization" in denied.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    missing = subprocess.run([sys.executable, "-m", "serve.client", str(empty)], cwd=REPO, capture_output=True,
                             text=True, timeout=60)
    assert missing.returncode == 2
    assert "no camera images" in missing.stderr


def test_bearer_token(camera_server, frames):
    for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": f"Basic {API_TOKEN}"}):
        r = post(camera_server.url, parts_of(frames[0]), headers=headers)
        assert r.status_code == 401, r.text
        assert r.headers["www-authenticate"] == "Bearer"
        assert error_of(r)["field"] == "authorization"
    bad_and_unauthorised = post(camera_server.url, parts_of(frames[0]), {"score_threshold": 7})
    assert bad_and_unauthorised.status_code == 401
    assert httpx.get(camera_server.url + "/healthz").status_code == 200
    assert httpx.get(camera_server.url + "/v1/model").json()["request"]["auth"] == "bearer"
    op = httpx.get(camera_server.url + "/openapi.json").json()["paths"]["/predict"]["post"]
    assert op["security"] == [{"HTTPBearer": []}]
    assert "401" in op["responses"]
    ok = post(camera_server.url, parts_of(frames[0]), {"score_threshold": 0},
              headers={"Authorization": f"Bearer {API_TOKEN}"})
    assert ok.status_code == 200, ok.text


def test_torchscript_camera_model_matches_onnx(camera_server, camera_model, frames):
    """The TorchScript backend of the camera model gives the ONNX Runtime answer (1e-5), and
    a points part is optional for a camera-only model (validated, ignored)."""
    auth = {"Authorization": f"Bearer {API_TOKEN}"}
    manifest = json.loads((camera_model / "manifest.json").read_text())
    info = httpx.get(camera_server.url + "/v1/model").json()
    assert info["backend"] == "ts"
    assert info["modality"] == "camera"
    with_points = post(camera_server.url, parts_of(frames[6]), {"score_threshold": 0}, headers=auth)
    without = post(camera_server.url, parts_of(frames[6], drop=("points",)), {"score_threshold": 0}, headers=auth)
    assert with_points.status_code == without.status_code == 200, (with_points.text, without.text)
    assert without.json()["num_points"] is None
    want = _elements_from_outputs(reference_outputs(camera_model, frames[6]), manifest["class_names"])
    assert same_elements(with_points.json()["elements"], want)
    assert same_elements(without.json()["elements"], want)
    nan_points = np.full((3, 5), np.nan, np.float32).tobytes()
    r = post(camera_server.url, parts_of(frames[6], replace={"points": nan_points}), headers=auth)
    assert r.status_code == 422
    assert error_of(r)["field"] == "points"
