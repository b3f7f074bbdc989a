"""The main job end to end: export the default model, serve it, post a frame, draw the answer.

    python scripts/demo.py [--random [--config tiny_fusion]] [--out artifacts/demo]

1. export the default model with export/to_onnx.py: the trained demo checkpoint shipped in
   admap/assets (demo_fusion), or seeded random weights of ``--config`` with ``--random``
   (or when the checkpoint is not installed);
2. write a synthetic sensor frame (six 1600x900 images, calibration, a 10-sweep cloud);
3. start the HTTP service on a free loopback port and wait until it is ready;
4. post the frame with the client, print the map elements;
5. draw GT and predictions (BEV + six cameras) into OUT/demo.png; stop the service.
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from admap.deploy.runtime import ModelDir, ModelDirError, sha256_file
from admap.modeling.checkpoint import DEMO_CHECKPOINT

REPO = Path(__file__).resolve().parents[1]


def _run(cmd: list[str], **kw) -> subprocess.CompletedProcess:
    print("$", " ".join(str(c) for c in cmd), flush=True)
    return subprocess.run([str(c) for c in cmd], check=True, cwd=REPO, **kw)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_ready(url: str, proc: subprocess.Popen, timeout: float = 300) -> None:
    t0 = time.time()
    while time.time() - t0 < timeout:
        if proc.poll() is not None:
            raise RuntimeError(f"service exited with code {proc.returncode}")
        try:
            with urllib.request.urlopen(url + "/readyz", timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            pass
        time.sleep(0.5)
    raise RuntimeError("service did not become ready in time")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--random", action="store_true", help="seeded random weights instead of the shipped demo model")
    ap.add_argument("--config", default="tiny_fusion", help="preset for --random (default tiny_fusion)")
    ap.add_argument("--out", default="artifacts/demo", help="output folder")
    ap.add_argument("--seed", type=int, default=2026, help="synthetic frame seed (training used 0, evaluation 1000)")
    ap.add_argument("--score-thr", type=float, help="lowest score printed and drawn "
                    "(default 0.3 for the trained model, 0 for random weights)")
    args = ap.parse_args(argv)
    out = (REPO / args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    trained = DEMO_CHECKPOINT.is_file() and not args.random
    if trained:
        model_dir = out / f"model_demo_fusion_{sha256_file(DEMO_CHECKPOINT)[:12]}"
        export = [py, "export/to_onnx.py", DEMO_CHECKPOINT, "--out", model_dir]
    else:
        model_dir = out / f"model_{args.config}_random"
        export = [py, "export/to_onnx.py", "--init", "random", "--seed", "0", "--config", args.config,
                  "--out", model_dir]
    score_thr = args.score_thr if args.score_thr is not None else (0.3 if trained else 0.0)
    try:
        ModelDir.open(model_dir)            # an earlier run's export, still intact: reuse it
    except ModelDirError as exc:
        if (model_dir / "manifest.json").exists():
            print(f"# {model_dir.name}: exporting again ({exc})", flush=True)
        _run(export)
    frames = out / "frames"
    _run([py, "-m", "admap.data.synthetic", "--out", frames, "--seed", args.seed, "--count", 1])
    frame_dir = next(p for p in sorted(frames.iterdir()) if (p / "calibration.json").exists())
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    log = open(out / "service.log", "w")
    server = subprocess.Popen([py, "-m", "serve", "--model", str(model_dir), "--port", str(port)],
                              cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        _wait_ready(url, server)
        pred = out / "response.json"
        _run([py, "-m", "serve.client", frame_dir, "--url", url, "--json", pred, "--score-threshold", score_thr])
        response = json.loads(pred.read_text())
    finally:
        server.terminate()
        server.wait(timeout=30)
        log.close()
    elements = response["elements"]
    viz_pred = out / "pred_eval_layout.json"
    viz_pred.write_text(json.dumps({"frames": [{"id": frame_dir.name, "elements": elements}]}))
    picture = out / "demo.png"
    _run([py, "-m", "admap.viz", frame_dir, "--pred", viz_pred, "--score-thr", score_thr, "--out", picture])
    print(f"\n{len(elements)} map elements from model {response.get('model_id')}; picture: {picture}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
