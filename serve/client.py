"""Post a frame stored on disk to a running service and print the map elements.

    python -m serve.client FRAME_DIR [--url http://127.0.0.1:8000] [--token T]
                           [--score-threshold S] [--json OUT] [--timeout SEC]
    python -m serve.client --nuscenes ROOT --info INFO.pkl (--sample TOKEN | --index I) [...]
    python -m serve.client --av2 ROOT --info INFO.pkl (--sample TOKEN | --index I) [...]

FRAME_DIR is the ``admap.data`` frame layout: ``<CAMERA>.jpg|.jpeg|.png`` (one per camera; the
file stem is the part name), ``calibration.json`` and ``points.bin`` (raw little-endian
float32, N x 5). ``--nuscenes`` / ``--av2`` read the sample from an official info pickle with
the readers of ``admap.data.nuscenes`` / ``admap.data.av2`` (multi-sweep lidar, calibration,
padding as the official test pipeline) and post it with lossless PNG images. One line per
element: class, score, first and last point (metres, lidar frame). Standard library only for
frame directories. Exit status: 0 ok, 1 the server answered with an error, 2 the frame
directory or dataset sample is unusable or the server cannot be reached. The token may also
come from ``ADMAP_API_TOKEN``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import urllib.error
import urllib.parse
import urllib.request
import uuid
from pathlib import Path

IMAGE_TYPES = {".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".png": "image/png"}


class FrameDirError(ValueError):
    """The frame directory lacks a file the service needs."""


def frame_parts(frame_dir) -> list[tuple[str, str, str, bytes]]:
    """``(part name, file name, content type, bytes)`` for every file of a frame directory."""
    d = Path(frame_dir)
    if not d.is_dir():
        raise FrameDirError(f"{d} is not a directory")
    parts = [(p.stem, p.name, IMAGE_TYPES[p.suffix.lower()], p.read_bytes())
             for p in sorted(d.iterdir()) if p.is_file() and p.suffix.lower() in IMAGE_TYPES]
    if not parts:
        raise FrameDirError(f"{d}: no camera images (<CAMERA>.jpg or .png)")
    cal = d / "calibration.json"
    if not cal.is_file():
        raise FrameDirError(f"{d}: no calibration.json")
    parts.append(("calibration", cal.name, "application/json", cal.read_bytes()))
    pts = d / "points.bin"
    if pts.is_file():
        parts.append(("points", pts.name, "application/octet-stream", pts.read_bytes()))
    return parts


def dataset_parts(kind: str, root, info, sample: str | None = None, index: int | None = None,
                  with_points: bool = True, image_format: str = "png",
                  **reader_options) -> list[tuple[str, str, str, bytes]]:
    """The parts of one sample of a nuScenes (``kind="nuscenes"``) or Argoverse 2 (``"av2"``)
    info pickle: by token ``sample`` or position ``index``; ``reader_options`` go to the reader
    (e.g. nuScenes ``sweep_choice`` / ``sweep_seed``)."""
    from admap.data.frame import CALIBRATION_FILE, POINTS_FILE, encode_frame

    if kind == "nuscenes":
        from admap.data.nuscenes import NuScenesDataset as Dataset
    elif kind == "av2":
        from admap.data.av2 import AV2Dataset as Dataset
    else:
        raise ValueError(f"kind must be 'nuscenes' or 'av2', got {kind!r}")
    key = sample if sample is not None else int(index or 0)
    frame = Dataset(root, info, **reader_options).frame(key, with_points=with_points)
    files = encode_frame(frame, image_format)
    parts = [(Path(n).stem, n, IMAGE_TYPES[Path(n).suffix.lower()], data) for n, data in files.items()
             if Path(n).suffix.lower() in IMAGE_TYPES]
    parts.append(("calibration", CALIBRATION_FILE, "application/json", files[CALIBRATION_FILE]))
    if with_points:
        parts.append(("points", POINTS_FILE, "application/octet-stream", files[POINTS_FILE]))
    return parts


def encode_multipart(parts) -> tuple[bytes, str]:
    """``(body, Content-Type)`` of a multipart/form-data request with these file parts."""
    boundary = "admap-" + uuid.uuid4().hex
    chunks = []
    for name, filename, ctype, data in parts:
        chunks.append(f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"; filename="{filename}"\r\n'
                      f"Content-Type: {ctype}\r\n\r\n".encode())
        chunks.append(data)
        chunks.append(b"\r\n")
    chunks.append(f"--{boundary}--\r\n".encode())
    return b"".join(chunks), f"multipart/form-data; boundary={boundary}"


def predict(url: str, parts, token: str | None = None, score_threshold: float | None = None,
            timeout: float = 120.0) -> tuple[int, dict]:
    """POST the parts to ``url``/predict; ``(HTTP status, JSON body)``."""
    body, ctype = encode_multipart(parts)
    target = url.rstrip("/") + "/predict"
    if score_threshold is not None:
        target += "?" + urllib.parse.urlencode({"score_threshold": score_threshold})
    headers = {"Content-Type": ctype, "Accept": "application/json"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    req = urllib.request.Request(target, data=body, headers=headers, method="POST")
    try:
        with urllib.request.urlopen(req, timeout=timeout) as resp:
            return resp.status, json.loads(resp.read())
    except urllib.error.HTTPError as err:
        raw = err.read()
        try:
            return err.code, json.loads(raw)
        except ValueError:
            return err.code, {"error": {"code": "http_error", "field": "", "message": raw.decode(errors="replace")}}


def format_element(el: dict) -> str:
    first, last = el["points"][0], el["points"][-1]
    return (f"{el['class']:<13} {el['score']:.3f}  ({first[0]:8.3f}, {first[1]:8.3f}) -> "
            f"({last[0]:8.3f}, {last[1]:8.3f})  {len(el['points'])} pts")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m serve.client", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("frame_dir", nargs="?", help="frame directory (or use --nuscenes / --av2)")
    data = ap.add_mutually_exclusive_group()
    data.add_argument("--nuscenes", metavar="ROOT", help="nuScenes data root (with --info and --sample/--index)")
    data.add_argument("--av2", metavar="ROOT", help="Argoverse 2 data root (with --info and --sample/--index)")
    ap.add_argument("--info", help="official info pickle of --nuscenes / --av2")
    pick = ap.add_mutually_exclusive_group()
    pick.add_argument("--sample", help="sample token in the info file")
    pick.add_argument("--index", type=int, help="sample position in the info file (sorted by timestamp)")
    ap.add_argument("--no-points", action="store_true", help="post no lidar points (camera-only models)")
    ap.add_argument("--sweep-choice", choices=("first", "random"), default="first",
                    help="nuScenes sweeps: the first 9 (default, deterministic) or the official configs' random "
                         "draw of 9 (np.random.choice, test_mode=False)")
    ap.add_argument("--sweep-seed", type=int, help="seed of the random sweep draw (sample k uses seed + k)")
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--token", default=os.environ.get("ADMAP_API_TOKEN"), help="bearer token (ADMAP_API_TOKEN)")
    ap.add_argument("--score-threshold", type=float, help="server default if not given")
    ap.add_argument("--json", dest="json_out", help="also write the whole response JSON here")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds (default 120)")
    args = ap.parse_args(argv)
    root = args.nuscenes or args.av2
    if root is None and args.frame_dir is None:
        ap.error("give a FRAME_DIR, or --nuscenes / --av2 ROOT with --info")
    if root is not None and (args.frame_dir is not None or args.info is None):
        ap.error("--nuscenes / --av2 take --info INFO.pkl and --sample TOKEN or --index I, not a FRAME_DIR")
    try:
        if root is None:
            parts = frame_parts(args.frame_dir)
        else:
            from admap.data.frame import FrameError

            options = dict(sweep_choice=args.sweep_choice, sweep_seed=args.sweep_seed) if args.nuscenes else {}
            try:
                parts = dataset_parts("nuscenes" if args.nuscenes else "av2", root, args.info, args.sample,
                                      args.index, with_points=not args.no_points, **options)
            except FrameError as exc:
                raise FrameDirError(str(exc)) from None
    except (FrameDirError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        status, body = predict(args.url, parts, args.token, args.score_threshold, args.timeout)
    except (urllib.error.URLError, OSError) as exc:
        print(f"error: cannot reach {args.url}: {getattr(exc, 'reason', exc)}", file=sys.stderr)
        return 2
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(body, indent=1))
    if status != 200:
        err = body.get("error", {})
        print(f"error: HTTP {status} {err.get('code', '')}: {err.get('field', '')}: {err.get('message', '')}"
              + (f" (expected {err['expected']})" if err.get("expected") else ""), file=sys.stderr)
        return 1
    t = body.get("timing_ms", {})
    print(f"# {body['model_id']}: {body['num_elements']} elements with score >= {body['score_threshold']}; "
          + " ".join(f"{k}={v:.1f}ms" for k, v in t.items()))
    for w in body.get("warnings", []):
        print(f"# warning: {w}")
    for el in body["elements"]:
        print(format_element(el))
    return 0


if __name__ == "__main__":
    sys.exit(main())
