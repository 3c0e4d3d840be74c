"""Visible and self-occluded parts of the ground truth for one view (the paper's
cross-dataset table), from the render's depth map.

A ground-truth surface point is visible when it projects inside the image and its camera z
is at most the largest rendered depth of the four pixel centres around it plus a tolerance
(on a sloped surface the point's depth lies between theirs), or when none of them shows the
object (a point on the silhouette's edge has nothing in front of it). Given outward normals,
a point must also face the camera, which settles the one-pixel band along the silhouette
where the depth map is ambiguous. Everything else is occluded.

The predicted points are split by the part of their nearest ground-truth point, so the parts'
precision and recall reuse the whole clouds' nearest-neighbour distances.
"""

from __future__ import annotations

import numpy as np

from ..camera import project
from ..geometry.surface import sample_surface
from ..seeding import rng_for
from .metrics import (DEFAULT_THRESHOLDS, empty_scores, match_point_clouds,
                      scores_from_matching, warn_empty)
from .volume import has_surface

#: Default depth tolerance (units of the unit side): about one and a half pixels' footprint
#: at the original's framing (camera 2.75 normalized units away, 256 px, 50 mm lens on a
#: 32 mm sensor: 0.0069 per pixel), for depth maps rendered with anti-aliasing or stored at
#: reduced precision.
DEPTH_TOLERANCE = 0.01


def visible_mask(points: np.ndarray, depth: np.ndarray, K: np.ndarray,
                 world_to_camera: np.ndarray, tolerance: float = DEPTH_TOLERANCE,
                 normals: np.ndarray | None = None) -> np.ndarray:
    """(N,) bool: which of the (N, 3) object-frame points the view sees.

    depth (H, W) float planar camera z, 0 where no object; K (3, 3) intrinsics (pixel (r, c)
    centre at (c + .5, r + .5)); world_to_camera (4, 4) normalized object frame -> OpenCV
    camera frame; tolerance in units of the unit side. normals (N, 3) outward surface
    normals, optional: with them a point must also face the camera, which settles the
    grazing band along the silhouette that a depth map cannot resolve.
    """
    depth = np.asarray(depth, dtype=np.float64)
    h, w = depth.shape
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    w2c = np.asarray(world_to_camera, dtype=np.float64)
    xyz = project(pts, np.asarray(K, dtype=np.float64), w2c)
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    finite = np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
    x, y = np.where(finite, x, -1.0), np.where(finite, y, -1.0)
    inside = finite & (z > 0) & (x >= 0) & (x < w) & (y >= 0) & (y < h)
    # The four pixel centres around the point: on a sloped surface the point's depth lies
    # between theirs, so a visible point is never deeper than the farthest of them.
    c0 = np.floor(x - 0.5).astype(np.int64)
    r0 = np.floor(y - 0.5).astype(np.int64)
    farthest = np.zeros(len(pts))
    background = np.zeros(len(pts), dtype=bool)
    for dr in (0, 1):
        for dc in (0, 1):
            d = depth[np.clip(r0 + dr, 0, h - 1), np.clip(c0 + dc, 0, w - 1)]
            d = np.where(inside, d, 0.0)
            farthest = np.maximum(farthest, d)
            background |= d <= 0
    in_front = z <= farthest + tolerance
    if normals is None:
        # no object at any of the four: nothing lies in front of the point
        return inside & ((farthest <= 0) | in_front)
    camera = np.linalg.inv(w2c)[:3, 3]
    facing = np.einsum("ij,ij->i", np.asarray(normals, dtype=np.float64).reshape(-1, 3),
                       camera - pts) > 0
    # on the silhouette's edge the depth map is ambiguous and facing the camera decides
    return inside & facing & (background | in_front)


def score_visible_occluded(pred_points: np.ndarray, pred_normals: np.ndarray | None,
                           gt_points: np.ndarray, gt_normals: np.ndarray | None,
                           gt_visible: np.ndarray, *, thresholds=DEFAULT_THRESHOLDS,
                           convention: str = "paper", workers: int = -1) -> dict:
    """Metrics for the visible part, the occluded part and the whole.

    pred_points (N, 3), gt_points (M, 3), normals likewise or None, gt_visible (M,) bool
    (from :func:`visible_mask`). Returns {"visible": {...}, "occluded": {...}, "all": {...}}
    with the keys of :func:`.metrics.scores_from_matching`, plus "fraction" (of GT points in
    the part). A part with no GT points scores NaN.
    """
    vis = np.asarray(gt_visible, dtype=bool).reshape(-1)
    m = match_point_clouds(pred_points, gt_points, pred_normals, gt_normals, workers)
    if len(vis) != len(m.gt_to_pred):
        raise ValueError(f"gt_visible has {len(vis)} entries for {len(m.gt_to_pred)} points")
    pred_vis = vis[m.pred_nearest]
    out = {}
    for name, gmask, pmask in (("visible", vis, pred_vis), ("occluded", ~vis, ~pred_vis),
                               ("all", None, None)):
        s = scores_from_matching(m, thresholds, convention, pred_mask=pmask, gt_mask=gmask)
        s["fraction"] = 1.0 if gmask is None else float(gmask.mean())
        out[name] = s
    return out


__all__ = ["DEPTH_TOLERANCE", "visible_mask", "score_visible_occluded"]


def score_view_parts(pred_vertices: np.ndarray, pred_faces: np.ndarray, geometry,
                     view, *, pred_points: int = 300_000, thresholds=DEFAULT_THRESHOLDS,
                     convention: str = "paper", tolerance: float = DEPTH_TOLERANCE,
                     object_to_pred: np.ndarray | None = None, seed: int = 0,
                     uid: str = "", workers: int = -1) -> dict:
    """Visible / occluded / all metrics of a predicted mesh for one view of a dataset object.

    geometry: ``ds.geometry(uid)`` (surface_points (M, 3), surface_normals (M, 3)); view:
    ``ds.view(uid, scene, i)`` (depth (H, W), K (3, 3), world_to_camera (4, 4)), both in
    the object's normalized frame. ``object_to_pred`` (4, 4) maps that frame to the
    prediction's (None: the same frame). An empty or broken prediction scores as empty in
    every part, with one EmptyPredictionWarning. Returns the dict of
    :func:`score_visible_occluded`.
    """
    g = np.asarray(geometry["surface_points"], dtype=np.float64).reshape(-1, 3)
    gn = np.asarray(geometry["surface_normals"], dtype=np.float64).reshape(-1, 3)
    vis = visible_mask(g, view["depth"], view["K"], view["world_to_camera"], tolerance, gn)
    if not has_surface(pred_vertices, pred_faces):
        warn_empty(f"object {uid!r}: predicted mesh has no surface")
        out = {}
        for name, frac in (("visible", vis.mean()), ("occluded", 1 - vis.mean()),
                           ("all", 1.0)):
            out[name] = empty_scores(thresholds, convention) | {"fraction": float(frac)}
        return out
    p, pn = sample_surface(pred_vertices, pred_faces, pred_points,
                           rng_for(seed, uid, "metrics", "pred_surface"))
    if object_to_pred is not None:
        # score in the object's frame, where the depth map's camera is defined
        m = np.linalg.inv(np.asarray(object_to_pred, dtype=np.float64))
        p = p @ m[:3, :3].T + m[:3, 3]
        pn = pn @ np.linalg.inv(m[:3, :3])
    return score_visible_occluded(p, pn, g, gn, vis, thresholds=thresholds,
                                  convention=convention, workers=workers)


__all__ += ["score_view_parts"]
