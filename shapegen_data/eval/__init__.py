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

from __future__ import annotations

import importlib

# Each name loads its module on first use (PEP 562), so a command that needs only the metrics
# (``shapegen metrics``) does not pay for the floor's matplotlib or the visibility code.
_HOME = {
    "floor": ("DEFAULT_SAMPLES", "FLOOR_THRESHOLDS", "FloorResult", "floor_of_mesh",
              "floor_summary", "plot_floor", "sampling_floor"),
    "metrics": ("CONVENTIONS", "DEFAULT_THRESHOLDS", "MAX_DISTANCE", "EmptyPredictionWarning",
                "Matching", "empty_scores", "fscore_curve", "iou", "match_point_clouds",
                "nearest", "parse_thresholds", "score_point_clouds", "scores_from_matching",
                "threshold_key"),
    "score": ("cube_side", "score_against_object", "score_meshes"),
    "visibility": ("DEPTH_TOLERANCE", "score_view_parts", "score_visible_occluded",
                   "visible_mask"),
    "volume": ("NEAR_SURFACE_LAYOUT", "has_surface", "is_watertight", "occupancy",
               "sample_near_surface", "sample_uniform_cube"),
}
_MODULE_OF = {name: module for module, names in _HOME.items() for name in names}


def __getattr__(name: str):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_MODULE_OF))


__all__ = list(_MODULE_OF)
