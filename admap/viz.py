"""Pictures of a frame: a BEV plot of GT / predicted map elements and the six cameras with the
elements projected onto them (lidar -> ego -> camera -> pixels, points behind a camera skipped).

CLI: ``python -m admap.viz FRAME_DIR [--pred PRED.json] [--score-thr 0.3] --out OUT.png``.
PRED.json uses the evaluation layout ``{"frames": [{"id", "elements": [...]}]}``; the frame
whose id matches the frame directory's is drawn (or the only one).
Rendering uses matplotlib's Agg canvas directly (no pyplot state, no display needed).
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from admap.config.constants import MAP_CLASSES, MAP_CLASSES_CENTERLINE
from admap.data.frame import FrameError, MapElement, SensorFrame

CLASS_COLORS = {"divider": "#ff8c00", "ped_crossing": "#1f5fd6", "boundary": "#16a34a", "centerline": "#9333ea"}
PC_RANGE = (-15.0, -30.0, 15.0, 30.0)
PANEL_ORDER = (("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"),
               ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"))
NEAR = 0.3


def densify(points: np.ndarray, step: float = 0.5) -> np.ndarray:
    """Insert vertices so that no segment is longer than ``step`` (keeps near-plane cuts short)."""
    p = np.asarray(points, dtype=np.float64)
    out = [p[:1]]
    for a, b in itertools.pairwise(p):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(out)


def ground_z(frame: SensorFrame, xy: np.ndarray) -> np.ndarray:
    """Lidar-frame z of the ground plane (ego z = 0) under lidar-frame points ``xy``."""
    r, t = frame.lidar2ego[:3, :3], frame.lidar2ego[:3, 3]
    return -(r[2, 0] * xy[:, 0] + r[2, 1] * xy[:, 1] + t[2]) / r[2, 2]


def project_polyline(frame: SensorFrame, camera: str, xy: np.ndarray) -> list[np.ndarray]:
    """Pixel polylines of a polyline in one camera, split where it passes behind it: 2-D points
    are drawn on the ground plane, 3-D ones where they are."""
    p = densify(xy)
    z = p[:, 2] if p.shape[1] > 2 else ground_z(frame, p)
    pts = np.concatenate([p[:, :2], z[:, None], np.ones((len(p), 1))], axis=1)
    cam = pts @ frame.lidar2image(camera).T
    front = cam[:, 2] > NEAR
    uv = cam[:, :2] / np.where(front, cam[:, 2], 1.0)[:, None]
    h, w = frame.images[camera].shape[:2]
    runs, cur = [], []
    for ok, q in zip(front, uv):
        if ok:
            cur.append(q)
        elif cur:
            runs.append(np.array(cur))
            cur = []
    if cur:
        runs.append(np.array(cur))
    visible = []
    for r in runs:
        inside = (r[:, 0] > -w) & (r[:, 0] < 2 * w) & (r[:, 1] > -h) & (r[:, 1] < 2 * h)
        if len(r) > 1 and inside.any():
            visible.append(r)
    return visible


def _draw_bev(ax, frame: SensorFrame, gt: Sequence[MapElement], preds: Sequence[MapElement]) -> None:
    p = frame.points
    m = (p[:, 0] > PC_RANGE[0]) & (p[:, 0] < PC_RANGE[2]) & (p[:, 1] > PC_RANGE[1]) & (p[:, 1] < PC_RANGE[3])
    sub = p[m][:: max(1, int(m.sum()) // 40000)]
    if len(sub):
        ax.scatter(sub[:, 0], sub[:, 1], s=0.3, c=np.clip(sub[:, 3], 0, 80), cmap="Greys", vmin=-90, vmax=80,
                   linewidths=0, rasterized=True)
    for e in gt:
        ax.plot(e.points[:, 0], e.points[:, 1], "-", color=CLASS_COLORS[e.cls], lw=2.2, alpha=0.9)
    for e in preds:
        ax.plot(e.points[:, 0], e.points[:, 1], "--", color=CLASS_COLORS[e.cls], lw=1.4)
        ax.plot(e.points[:, 0], e.points[:, 1], ".", color=CLASS_COLORS[e.cls], ms=2.5)
        ax.text(e.points[0, 0], e.points[0, 1], f"{e.score:.2f}", fontsize=6, color=CLASS_COLORS[e.cls])
    ax.add_patch(_ego_patch())
    ax.set_xlim(PC_RANGE[0], PC_RANGE[2])
    ax.set_ylim(PC_RANGE[1], PC_RANGE[3])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, right)")
    ax.set_ylabel("y (m, forward)")
    ax.set_title("BEV (lidar frame)" + ("  GT solid, pred dashed" if preds else "  GT"), fontsize=9)
    ax.tick_params(labelsize=7)


def _ego_patch():
    from matplotlib.patches import Rectangle

    return Rectangle((-0.95, -2.3), 1.9, 4.6, facecolor="#d62728", edgecolor="k", lw=0.6, alpha=0.8, zorder=5)


def _draw_camera(ax, frame: SensorFrame, name: str, gt, preds, scale: float) -> None:
    import cv2

    img = frame.images[name]
    h, w = img.shape[:2]
    ax.imshow(cv2.resize(img, (int(w * scale), int(h * scale)), interpolation=cv2.INTER_AREA))
    for elements, style, lw in ((gt, "-", 2.0), (preds, "--", 1.4)):
        for e in elements:
            for run in project_polyline(frame, name, e.points):
                ax.plot(run[:, 0] * scale, run[:, 1] * scale, style, color=CLASS_COLORS[e.cls], lw=lw)
    ax.set_xlim(0, w * scale)
    ax.set_ylim(h * scale, 0)
    ax.set_title(name, fontsize=8)
    ax.axis("off")


def render(frame: SensorFrame, predictions: Sequence[MapElement] | None = None,
           score_threshold: float = 0.3, out=None, dpi: int = 100):
    """Draw the BEV and camera panels; save a PNG to ``out`` if given; return the Figure."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    gt = list(frame.gt or [])
    preds = [e for e in (predictions or []) if e.score is None or e.score >= score_threshold]
    fig = Figure(figsize=(19.5, 6.6), dpi=dpi)
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2, 4, width_ratios=[0.55, 1, 1, 1], wspace=0.03, hspace=0.08,
                            left=0.035, right=0.995, top=0.93, bottom=0.07)
    _draw_bev(fig.add_subplot(grid[:, 0]), frame, gt, preds)
    for r, row in enumerate(PANEL_ORDER):
        for c, name in enumerate(row):
            ax = fig.add_subplot(grid[r, c + 1])
            if name in frame.images:
                _draw_camera(ax, frame, name, gt, preds, scale=0.5)
            else:
                ax.axis("off")
    shown = MAP_CLASSES_CENTERLINE if any(e.cls == "centerline" for e in [*gt, *preds]) else MAP_CLASSES
    handles = [Line2D([], [], color=CLASS_COLORS[c], lw=2, label=c) for c in shown]
    fig.legend(handles=handles, loc="upper right", ncol=3, fontsize=8, frameon=False)
    fig.suptitle(f"{frame.frame_id or 'frame'}: {len(gt)} GT elements"
                 + (f", {len(preds)} predictions (score >= {score_threshold})" if predictions is not None else ""),
                 x=0.01, ha="left", fontsize=10)
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=dpi)
    return fig


def predictions_for(path: Path, frame_id: str) -> list[MapElement]:
    """The predicted elements of ``frame_id`` from an evaluation-layout JSON file."""
    from admap.eval.io import parse_frames

    frames = parse_frames(json.loads(Path(path).read_text()), with_scores=True, where="pred.frames")
    if frame_id in frames:
        return frames[frame_id]
    if len(frames) == 1:
        return next(iter(frames.values()))
    raise FrameError("pred.frames", f"no frame with id {frame_id!r} among {len(frames)} frames")


def main(argv=None, prog: str = "python -m admap.viz") -> int:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n")[0])
    ap.add_argument("frame_dir", type=Path, help="SensorFrame directory (images, calibration.json, points.bin)")
    ap.add_argument("--pred", type=Path, help="predictions JSON (evaluation layout)")
    ap.add_argument("--score-thr", type=float, default=0.3, help="hide predictions scoring below this")
    ap.add_argument("--out", type=Path, required=True, help="output PNG")
    args = ap.parse_args(argv)
    try:
        frame = SensorFrame.load(args.frame_dir, required_cameras=None)
        preds = predictions_for(args.pred, frame.frame_id) if args.pred else None
    except (FrameError, OSError, json.JSONDecodeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    render(frame, preds, args.score_thr, out=args.out)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
