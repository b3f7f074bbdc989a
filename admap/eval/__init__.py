"""Map-element evaluation: MapTR chamfer-distance AP, ADMap's ACD and a polyline jitter measure."""
from admap.eval.chamfer_ap import (HAVE_SHAPELY, NUM_SAMPLE, THRESHOLDS, average_precision, buffer_pairs,
                                   chamfer_distance, distance_matrix, evaluate, iter_table, match_frame, parse_frames,
                                   resample_polyline)

__all__ = ["HAVE_SHAPELY", "NUM_SAMPLE", "THRESHOLDS", "average_precision", "buffer_pairs",
           "chamfer_distance", "distance_matrix", "evaluate", "iter_table", "match_frame",
           "parse_frames", "resample_polyline"]
