"""The candidate test of the chamfer AP: do the 2 m buffers (flat caps, mitre joins) of a prediction
and a GT line intersect. GEOS (shapely >= 2) when installed, else an exact fallback that cuts
each buffer into convex pieces and runs a separating-axis test; both agree (tests/eval).
"""
from __future__ import annotations

import math

import numpy as np

from admap.eval.polylines import chamfer_pairs

BUFFER_DISTANCE = 2.0
MITRE_LIMIT = 5.0

try:
    import shapely

    HAVE_SHAPELY = int(shapely.__version__.split(".")[0]) >= 2
except ImportError:
    HAVE_SHAPELY = False


def _buffer_pairs_shapely(preds: np.ndarray, gts: np.ndarray, distance: float) -> np.ndarray:
    pb = shapely.buffer(shapely.linestrings(preds), distance, cap_style="flat", join_style="mitre",
                        mitre_limit=MITRE_LIMIT)
    gb = shapely.buffer(shapely.linestrings(gts), distance, cap_style="flat", join_style="mitre",
                        mitre_limit=MITRE_LIMIT)
    gi, pi = shapely.STRtree(pb).query(gb, predicate="intersects")
    return np.stack([pi, gi], -1).astype(np.int64)


def _simplify_collinear(p: np.ndarray) -> np.ndarray:
    """Drop zero-length segments and vertices between two segments of the same direction."""
    keep = [p[0]]
    for q in p[1:]:
        if np.hypot(*(q - keep[-1])) > 1e-12:
            keep.append(q)
    out = [keep[0]]
    for i in range(1, len(keep) - 1):
        d1, d2 = keep[i] - out[-1], keep[i + 1] - keep[i]
        cross = d1[0] * d2[1] - d1[1] * d2[0]
        if abs(cross) > 1e-9 * np.hypot(*d1) * np.hypot(*d2) or d1 @ d2 < 0:
            out.append(keep[i])
    if len(keep) > 1:
        out.append(keep[-1])
    return np.array(out)


def _mitre_join(v, d1, d2, c1, c2, distance: float) -> np.ndarray:
    """Convex outer join piece at vertex ``v``: the mitre kite, or (beyond MITRE_LIMIT) the mitre
    truncated by a line perpendicular to the bisector at MITRE_LIMIT * distance, as GEOS does."""
    cos_t = float(np.clip(d1 @ d2, -1.0, 1.0))
    bis = (c1 - v) + (c2 - v)
    norm = np.hypot(*bis)
    if norm < 1e-12 * distance:
        bis, norm = d1 * distance, distance
    bis = bis / norm
    tip_dist = distance / max(math.sqrt((1 + cos_t) / 2), 1e-12)
    limit = MITRE_LIMIT * distance
    if tip_dist <= limit:
        return np.stack([v, c1, v + bis * tip_dist, c2, c2])
    q1 = c1 + d1 * (limit - (c1 - v) @ bis) / max(d1 @ bis, 1e-12)
    q2 = c2 - d2 * (limit - (c2 - v) @ bis) / max(-(d2 @ bis), 1e-12)
    return np.stack([v, c1, q1, q2, c2])


def buffer_pieces(line: np.ndarray, distance: float) -> np.ndarray:
    """Convex pieces (k, 5, 2) whose union is the flat-cap, mitre-join buffer of ``line``:
    one rectangle per segment plus the outer join piece at each turn."""
    p = _simplify_collinear(np.asarray(line, dtype=np.float64))
    if len(p) < 2:
        return np.zeros((0, 5, 2))
    d = p[1:] - p[:-1]
    d /= np.hypot(d[:, 0], d[:, 1])[:, None]
    nl = np.stack([-d[:, 1], d[:, 0]], -1) * distance
    pieces = [np.stack([a + n, b + n, b - n, a - n, a - n]) for a, b, n in zip(p[:-1], p[1:], nl)]
    for i in range(1, len(p) - 1):
        cross = d[i - 1, 0] * d[i, 1] - d[i - 1, 1] * d[i, 0]
        side = -1.0 if cross > 0 else 1.0
        pieces.append(_mitre_join(p[i], d[i - 1], d[i], p[i] + side * nl[i - 1], p[i] + side * nl[i], distance))
    return np.array(pieces)


def _axes(pieces: np.ndarray) -> np.ndarray:
    e = np.roll(pieces, -1, axis=1) - pieces
    return np.stack([-e[..., 1], e[..., 0]], -1)


def pieces_intersect(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether any convex piece of ``a`` overlaps (or touches) any piece of ``b`` (separating axes)."""
    if len(a) == 0 or len(b) == 0:
        return False
    ka, kb = a.shape[1], b.shape[1]
    axes = np.concatenate([np.broadcast_to(_axes(a)[:, None], (len(a), len(b), ka, 2)),
                           np.broadcast_to(_axes(b)[None], (len(a), len(b), kb, 2))], axis=2)
    pa = np.einsum("ijkd,ivd->ijkv", axes, a)
    pb = np.einsum("ijkd,jvd->ijkv", axes, b)
    scale = 1e-9 * (1 + np.abs(pa).max() + np.abs(pb).max())
    separated = (pa.max(-1) < pb.min(-1) - scale) | (pb.max(-1) < pa.min(-1) - scale)
    return bool((~separated.any(-1)).any())


def _buffer_pairs_fallback(preds: np.ndarray, gts: np.ndarray, distance: float) -> np.ndarray:
    pp = [buffer_pieces(x, distance) for x in preds]
    gp = [buffer_pieces(x, distance) for x in gts]

    def box(pieces):
        if len(pieces) == 0:
            return np.array([np.inf, np.inf, -np.inf, -np.inf])
        flat = pieces.reshape(-1, 2)
        return np.concatenate([flat.min(0), flat.max(0)])

    pbox, gbox = np.array([box(x) for x in pp]), np.array([box(x) for x in gp])
    pairs = []
    for i, j in np.argwhere((pbox[:, None, 0] <= gbox[None, :, 2]) & (gbox[None, :, 0] <= pbox[:, None, 2])
                            & (pbox[:, None, 1] <= gbox[None, :, 3]) & (gbox[None, :, 1] <= pbox[:, None, 3])):
        if pieces_intersect(pp[i], gp[j]):
            pairs.append((i, j))
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def buffer_pairs(preds: np.ndarray, gts: np.ndarray, distance: float = BUFFER_DISTANCE,
                 backend: str = "auto") -> np.ndarray:
    """(k, 2) (pred, gt) index pairs whose ``distance`` buffers intersect.

    ``backend``: "shapely" (GEOS, what the reference uses), "fallback" (pure numpy convex
    pieces + separating axes, used when shapely 2.x is missing), or "auto".
    """
    if len(preds) == 0 or len(gts) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    if backend == "auto":
        backend = "shapely" if HAVE_SHAPELY else "fallback"
    if backend == "shapely":
        if not HAVE_SHAPELY:
            raise RuntimeError("shapely >= 2 is not installed; use backend='fallback'")
        pairs = _buffer_pairs_shapely(preds, gts, distance)
    elif backend == "fallback":
        pairs = _buffer_pairs_fallback(preds, gts, distance)
    else:
        raise ValueError(f"backend must be 'auto', 'shapely' or 'fallback', got {backend!r}")
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))] if len(pairs) else pairs


def distance_matrix(preds: np.ndarray, gts: np.ndarray, backend: str = "auto") -> np.ndarray:
    """(P, G) chamfer distances, ``inf`` where the buffers do not intersect."""
    cd = np.full((len(preds), len(gts)), np.inf)
    pairs = buffer_pairs(np.ascontiguousarray(preds[..., :2]), np.ascontiguousarray(gts[..., :2]), backend=backend)
    if len(pairs):
        cd[pairs[:, 0], pairs[:, 1]] = chamfer_pairs(preds, gts, pairs)
    return cd
