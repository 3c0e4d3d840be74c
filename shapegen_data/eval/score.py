"""Score a predicted mesh against a ground-truth mesh or a dataset object's stored truth.

Sampling follows the paper: 300K area-uniform points (with face normals) on the prediction
(100K under ``convention="occnet"``, as Occupancy Networks), 100K on the ground truth; the
point metrics are those of :mod:`.metrics`. IoU comes from inside tests on two point sets
(:mod:`.volume`):

- ``iou_uniform``: uniform points in the cube of side 1.2 (1.1 under ``convention="occnet"``,
  OccNet's 100K points in the unit cube padded by 0.1);
- ``iou_near``: the original's strata (:func:`.volume.original_strata`: 32,768 nodes of the
  256^3 grid over the cube of side 1.2 drawn by bins of the ground truth's signed distance),
  inside for the ground truth where that distance is <= 0 and for the prediction by its own
  inside test (paper convention only; for a dataset object, :func:`.volume.object_strata`);
- ``iou``: the convention's IoU, ``iou_near`` for the paper, ``iou_uniform`` for occnet.

Empty or broken predictions (no faces, NaN vertices, zero area) score as the original did
(:func:`.metrics.empty_scores`: NC -1, IoU 0) with an EmptyPredictionWarning, never an
exception.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ..errors import MeshError
from ..geometry.surface import SurfaceSampler
from ..seeding import rng_for
from .metrics import (DEFAULT_THRESHOLDS, _check_convention, empty_scores, iou,
                      match_point_clouds, scores_from_matching, warn_empty)
from .volume import (OCCNET_CUBE_SIDE, PAPER_CUBE_SIDE, is_watertight,
                     occupancy, original_strata, sample_near_surface, sample_uniform_cube)

PRED_POINTS = 300_000
#: Occupancy Networks sample 100K points on the prediction (its eval's n_points).
OCCNET_PRED_POINTS = 100_000
GT_POINTS = 100_000
IOU_POINTS = 100_000


def pred_points_for(convention: str, pred_points: int | None = None) -> int:
    """Points sampled on the prediction: ``pred_points``, or the convention's (300K paper,
    100K occnet)."""
    _check_convention(convention)
    if pred_points is not None:
        return int(pred_points)
    return PRED_POINTS if convention == "paper" else OCCNET_PRED_POINTS


def cube_side(convention: str) -> float:
    """Side of the cube the uniform IoU points fill: 1.2 (paper) or 1.1 (occnet)."""
    _check_convention(convention)
    return PAPER_CUBE_SIDE if convention == "paper" else OCCNET_CUBE_SIDE


def _sampler(vertices: np.ndarray, faces: np.ndarray) -> SurfaceSampler | None:
    """The mesh's surface sampler, or None when it has no surface (no faces, an index out
    of range, a non-finite vertex in a face or zero area: volume.has_surface's test, made on
    the sampler's own areas, which a non-finite corner makes non-finite)."""
    v = np.asarray(vertices).reshape(-1, 3)
    f = np.asarray(faces).reshape(-1, 3)
    if len(f) == 0 or len(v) == 0 or f.min() < 0 or f.max() >= len(v):
        return None
    with np.errstate(invalid="ignore", over="ignore"):
        sampler = SurfaceSampler(v, f)
    return None if sampler.empty else sampler


def _iou_keys(out: dict, convention: str, uniform: float, near: float) -> None:
    out["iou_uniform"] = float(uniform)
    out["iou_near"] = float(near)
    out["iou"] = out["iou_near"] if convention == "paper" else out["iou_uniform"]


def _empty(thresholds, convention, with_iou: bool) -> dict:
    out = empty_scores(thresholds, convention)
    if with_iou:
        _iou_keys(out, convention, 0.0, 0.0)
    return out


def score_meshes(pred_vertices: np.ndarray, pred_faces: np.ndarray,
                 gt_vertices: np.ndarray, gt_faces: np.ndarray, *,
                 pred_points: int | None = None, gt_points: int = GT_POINTS,
                 thresholds=DEFAULT_THRESHOLDS, convention: str = "paper",
                 iou_points: int = IOU_POINTS, compute_iou: bool | None = None,
                 seed: int = 0, uid: str = "", workers: int = -1) -> dict:
    """All metrics of a predicted mesh against a ground-truth mesh in the same frame.

    pred_vertices (V, 3), pred_faces (F, 3), gt_vertices (V', 3), gt_faces (F', 3), units of
    the unit side. ``compute_iou=None`` computes IoU when both meshes are watertight (then
    the keys iou, iou_uniform, iou_near are present), True always, False never.
    ``iou_points``: the uniform IoU's points (the strata are always the original's 32,768).
    ``pred_points`` None: the convention's count. Sampling is seeded by (seed, uid). Raises
    MeshError when the ground truth has no surface.
    Returns a dict of floats (see :func:`.metrics.scores_from_matching` and the module doc).
    """
    pred_points = pred_points_for(convention, pred_points)
    gt_sampler = _sampler(gt_vertices, gt_faces)
    if gt_sampler is None:
        raise MeshError("ground-truth mesh has no surface (no faces, NaN vertices or zero area)")
    pred_sampler = _sampler(pred_vertices, pred_faces)
    pred_ok = pred_sampler is not None
    if compute_iou is None:
        compute_iou = is_watertight(gt_vertices, gt_faces) and (
            not pred_ok or is_watertight(pred_vertices, pred_faces))
    if not pred_ok:
        warn_empty("predicted mesh has no surface (no faces, NaN vertices or zero area)")
        return _empty(thresholds, convention, compute_iou)

    p, pn = pred_sampler.sample_unordered(pred_points,
                                          rng_for(seed, uid, "metrics", "pred_surface"))
    g, gn = gt_sampler.sample_unordered(gt_points, rng_for(seed, uid, "metrics", "gt_surface"))
    out = scores_from_matching(match_point_clouds(p, g, pn, gn, workers, caller_order=False),
                               thresholds,
                               convention)
    if compute_iou:
        uni = sample_uniform_cube(iou_points, rng_for(seed, uid, "metrics", "iou_uniform"),
                                  cube_side(convention))
        if convention == "paper":
            near, near_sdf = original_strata(gt_vertices, gt_faces,
                                             rng_for(seed, uid, "metrics", "iou_near"))
        else:  # OccNet's IoU is the uniform one alone
            near, near_sdf = np.zeros((0, 3)), np.zeros(0)
        occ_pred = occupancy(pred_vertices, pred_faces, np.concatenate([uni, near]))
        k = len(uni)
        _iou_keys(out, convention, iou(occ_pred[:k], occupancy(gt_vertices, gt_faces, uni)),
                  iou(occ_pred[k:], near_sdf <= 0) if len(near) else float("nan"))
    return out


def _transform(m: np.ndarray | None, points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return p if m is None else p @ m[:3, :3].T + m[:3, 3]


def score_against_object(pred_vertices: np.ndarray, pred_faces: np.ndarray,
                         geometry: Mapping, *, pred_points: int | None = None,
                         gt_points: int | None = None, thresholds=DEFAULT_THRESHOLDS,
                         convention: str = "paper", iou_points: int = IOU_POINTS,
                         compute_iou: bool | None = None,
                         object_to_pred: np.ndarray | None = None,
                         seed: int = 0, uid: str = "", workers: int = -1) -> dict:
    """All metrics of a predicted mesh against a dataset object's stored ground truth.

    ``geometry`` is ``open_dataset(OUT).geometry(uid)`` (or any mapping with the same
    arrays): surface_points (M, 3), surface_normals (M, 3), mesh_vertices (V, 3),
    mesh_faces (F, 3); sdf_points (S, 3) and sdf_values (S,) when present give ``iou_near``
    (else near-surface points are sampled on mesh_vertices/faces). ``gt_points`` limits the
    stored surface points used (None: all). ``object_to_pred`` (4, 4) maps the object's
    normalized frame to the prediction's frame (e.g. a 3-DOF view's rotation); None means the
    prediction is in the normalized frame. ``compute_iou=None`` computes IoU when the
    prediction is watertight (the stored mesh is). Returns the keys of :func:`score_meshes`.
    """
    pred_points = pred_points_for(convention, pred_points)
    m = None if object_to_pred is None else np.asarray(object_to_pred, dtype=np.float64)
    g = _transform(m, geometry["surface_points"])
    gn = np.asarray(geometry["surface_normals"], dtype=np.float64).reshape(-1, 3)
    if m is not None:
        gn = gn @ np.linalg.inv(m[:3, :3])  # normals take the inverse transpose
    if gt_points is not None and gt_points < len(g):
        pick = rng_for(seed, uid, "metrics", "gt_subset").choice(len(g), gt_points,
                                                                  replace=False)
        g, gn = g[pick], gn[pick]
    if len(g) == 0 or not np.isfinite(g).all():
        raise MeshError(f"object {uid!r}: stored surface points are empty or not finite")
    pred_sampler = _sampler(pred_vertices, pred_faces)
    pred_ok = pred_sampler is not None
    if compute_iou is None:
        compute_iou = not pred_ok or is_watertight(pred_vertices, pred_faces)
    if not pred_ok:
        warn_empty(f"object {uid!r}: predicted mesh has no surface")
        return _empty(thresholds, convention, compute_iou)

    p, pn = pred_sampler.sample_unordered(pred_points,
                                          rng_for(seed, uid, "metrics", "pred_surface"))
    out = scores_from_matching(match_point_clouds(p, g, pn, gn, workers, caller_order=False),
                               thresholds,
                               convention)
    if compute_iou:
        gt_v = _transform(m, geometry["mesh_vertices"])
        gt_f = np.asarray(geometry["mesh_faces"], dtype=np.int64)
        uni = _transform(m, sample_uniform_cube(
            iou_points, rng_for(seed, uid, "metrics", "iou_uniform"), cube_side(convention)))
        occ_uni_gt = occupancy(gt_v, gt_f, uni)
        if "sdf_points" in geometry and "sdf_values" in geometry:
            near = _transform(m, geometry["sdf_points"])
            occ_near_gt = np.asarray(geometry["sdf_values"]).reshape(-1) <= 0
            if iou_points < len(near):
                pick = rng_for(seed, uid, "metrics", "iou_subset").choice(
                    len(near), iou_points, replace=False)
                near, occ_near_gt = near[pick], occ_near_gt[pick]
        else:
            near = sample_near_surface(gt_v, gt_f, iou_points,
                                       rng_for(seed, uid, "metrics", "iou_near"))
            occ_near_gt = occupancy(gt_v, gt_f, near)
        occ_pred = occupancy(pred_vertices, pred_faces, np.concatenate([uni, near]))
        k = len(uni)
        _iou_keys(out, convention, iou(occ_pred[:k], occ_uni_gt),
                  iou(occ_pred[k:], occ_near_gt))
    return out


__all__ = ["PRED_POINTS", "OCCNET_PRED_POINTS", "GT_POINTS", "IOU_POINTS", "cube_side",
           "pred_points_for", "score_meshes",
           "score_against_object"]
