"""Map-element evaluation: MapTR chamfer-distance AP, ADMap's ACD and a polyline jitter measure.

polylines.py (resampling, chamfer distance), buffers.py (the buffer candidate test), jitter.py,
chamfer_ap.py (matching, AP, :func:`evaluate`), io.py (frames JSON in, report lines out).
"""
from admap.eval.buffers import HAVE_SHAPELY, buffer_pairs, distance_matrix
from admap.eval.chamfer_ap import THRESHOLDS, average_precision, evaluate, match_frame
from admap.eval.io import iter_table, parse_frames
from admap.eval.polylines import NUM_SAMPLE, chamfer_distance, resample_polyline

__all__ = ["HAVE_SHAPELY", "NUM_SAMPLE", "THRESHOLDS", "average_precision", "buffer_pairs",
           "chamfer_distance", "distance_matrix", "evaluate", "iter_table", "match_frame",
           "parse_frames", "resample_polyline"]
