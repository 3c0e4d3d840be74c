"""Metrics (CD, NC, F-score, IoU) and the sampling-floor analysis (numpy only).

- :mod:`.metrics`: point-cloud metrics in the paper's and Occupancy Networks' conventions;
- :mod:`.volume`: IoU points (uniform cube, near-surface, the original's strata) and inside
  tests;
- :mod:`.extract`: the evaluation grid (box of side 1.7), coarse-to-fine sampling of an
  implicit function, marching cubes;
- :mod:`.score`: a predicted mesh against a ground-truth mesh or a dataset object;
- :mod:`.visibility`: the visible / self-occluded split of one view;
- :mod:`.floor`: the sampling floor, its JSON summary and its plot.
"""

from .floor import (DEFAULT_SAMPLES, FLOOR_THRESHOLDS, FloorResult, floor_of_mesh,
                    floor_summary, plot_floor, sampling_floor)
from .metrics import (CONVENTIONS, DEFAULT_THRESHOLDS, MAX_DISTANCE, EmptyPredictionWarning,
                      Matching, empty_scores, fscore_curve, iou, match_point_clouds, nearest,
                      parse_thresholds, score_point_clouds, scores_from_matching,
                      threshold_key)
from .score import cube_side, score_against_object, score_meshes
from .visibility import (DEPTH_TOLERANCE, score_view_parts, score_visible_occluded,
                         visible_mask)
from .volume import (NEAR_SURFACE_LAYOUT, has_surface, is_watertight, occupancy,
                     sample_near_surface, sample_uniform_cube)

__all__ = [
    "DEFAULT_SAMPLES", "FLOOR_THRESHOLDS", "FloorResult", "floor_of_mesh", "floor_summary",
    "plot_floor", "sampling_floor",
    "CONVENTIONS", "DEFAULT_THRESHOLDS", "MAX_DISTANCE", "EmptyPredictionWarning", "Matching",
    "empty_scores", "fscore_curve", "iou", "match_point_clouds", "nearest",
    "parse_thresholds", "score_point_clouds", "scores_from_matching", "threshold_key",
    "cube_side", "score_against_object", "score_meshes",
    "DEPTH_TOLERANCE", "score_view_parts", "score_visible_occluded", "visible_mask",
    "NEAR_SURFACE_LAYOUT", "has_surface", "is_watertight", "occupancy", "sample_near_surface",
    "sample_uniform_cube",
]
