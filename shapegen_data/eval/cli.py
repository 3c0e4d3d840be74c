"""The `shapegen metrics` and `shapegen floor` commands: parse, call the library, print.

`floor` alone reads shards and plots, so h5py and matplotlib load in its body: `metrics`
loads only what scoring two meshes needs (numpy, trimesh, scipy, igl).
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np

from ..errors import InputError, MeshError
from ..geometry.normalize import load_mesh, normalization
from .metrics import (DEFAULT_THRESHOLDS, EMPTY_NOTE, EmptyPredictionWarning,
                      parse_thresholds, threshold_key)
from .score import pred_points_for, score_meshes
from .volume import is_watertight


def _clean(obj):
    """JSON-safe: NaN and infinities become null, numpy scalars plain numbers."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def _dump(obj) -> str:
    return json.dumps(_clean(obj), sort_keys=True, allow_nan=False)


def _positive(name: str, value: int) -> int:
    if value is None or int(value) <= 0:
        raise InputError(f"{name} must be a positive number of points, not {value}")
    return int(value)


def _order(keys, thresholds) -> list[str]:
    """Keys in reading order: cd, nc, iou..., then per threshold fs, precision, recall."""
    head = [k for k in ("cd", "cd_l2", "nc", "iou", "iou_near", "iou_uniform", "accuracy",
                        "completeness", "normals_accuracy", "normals_completeness")
            if k in keys]
    per_t = [threshold_key(t, p) for p in ("fs", "precision", "recall") for t in thresholds]
    rest = sorted(k for k in keys if k not in head and k not in per_t)
    return head + [k for k in per_t if k in keys] + rest


def metrics_command(pred_mesh, gt_mesh, *, as_json: bool = False, echo=print,
                    pred_points: int | None = None, gt_points: int = 100_000,
                    thresholds: str | None = None, convention: str = "paper", seed: int = 0,
                    normalize: bool = False, iou_points: int = 100_000, **_ignored) -> int:
    """Score PRED_MESH against GT_MESH and print the metrics (one JSON object with --json).

    A missing file is an InputError (exit 2), as is an unreadable ground truth; an unreadable
    or empty prediction scores as empty (CD 2 sqrt(3), F-scores 0, NC -1, IoU 0) with a
    warning. ``normalize`` puts both meshes in the ground truth's normalized frame first.
    ``pred_points`` None: the convention's (300K paper, 100K occnet). The paper IoU is on
    the original's strata of the ground truth's signed distances (:mod:`.score`).
    """
    pred_mesh, gt_mesh = Path(pred_mesh), Path(gt_mesh)
    for label, p in (("predicted mesh", pred_mesh), ("ground-truth mesh", gt_mesh)):
        if not p.is_file():
            raise InputError(f"{p}: {label} not found")
    pred_points = _positive("--pred-points", pred_points_for(convention, pred_points))
    gt_points = _positive("--gt-points", gt_points)
    iou_points = _positive("--iou-points", iou_points)
    try:
        ts = parse_thresholds(thresholds)
    except ValueError as e:
        raise InputError(f"--thresholds: {e}") from e
    try:
        gt = load_mesh(gt_mesh)
    except MeshError as e:
        raise InputError(f"ground truth: {e}") from e
    gt_v, gt_f = np.asarray(gt.vertices), np.asarray(gt.faces)
    unreadable = None
    try:
        pred = load_mesh(pred_mesh)
        pred_v, pred_f = np.asarray(pred.vertices), np.asarray(pred.faces)
    except MeshError as e:
        unreadable = e
        warnings.warn(f"prediction {e}: {EMPTY_NOTE}", EmptyPredictionWarning, stacklevel=2)
        pred_v, pred_f = np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    if normalize:
        center, scale = normalization(gt_v, gt_f)
        gt_v = (gt_v - center) / scale
        pred_v = (pred_v - center) / scale

    watertight = {"pred": is_watertight(pred_v, pred_f), "gt": is_watertight(gt_v, gt_f)}
    with warnings.catch_warnings():
        if unreadable is not None:  # warned once above, with the cause
            warnings.simplefilter("ignore", EmptyPredictionWarning)
        try:
            scores = score_meshes(pred_v, pred_f, gt_v, gt_f, pred_points=pred_points,
                                  gt_points=gt_points, thresholds=ts, convention=convention,
                                  compute_iou=watertight["gt"] and (
                                      watertight["pred"] or len(pred_f) == 0),
                                  iou_points=iou_points, seed=seed, uid=pred_mesh.name)
        except MeshError as e:
            raise InputError(f"{gt_mesh}: {e}") from e
    scores.setdefault("iou", None)
    if as_json:
        echo(_dump(scores | {"convention": convention, "pred_points": pred_points,
                             "gt_points": gt_points, "watertight": watertight}))
        return 0
    echo(f"metrics: {pred_mesh} against {gt_mesh} ({convention} convention, "
         f"{pred_points} / {gt_points} points)")
    for k in _order(scores, ts):
        v = scores[k]
        echo(f"  {k:<22} {'n/a (a mesh is not watertight)' if v is None else f'{v:.6f}'}")
    return 0


def _parse_samples(text) -> tuple[int, ...]:
    if isinstance(text, (list, tuple)):
        parts = list(text)
    else:
        parts = [p for p in str(text).split(",") if p.strip()]
    try:
        ns = tuple(int(float(p)) for p in parts)
    except ValueError as e:
        raise InputError(f"--samples: {text!r} is not a comma-separated list of counts") from e
    if not ns or min(ns) <= 0:
        raise InputError(f"--samples: counts must be positive, not {text!r}")
    return ns


def floor_command(out, *, as_json: bool = False, echo=print, samples="10000,100000",
                  plot=None, limit: int | None = None, seed: int = 0, **_ignored) -> int:
    """The sampling floor of a dataset's watertight meshes; JSON as CONTRACT.md, a plot."""
    from ..shards import open_dataset
    from .floor import FLOOR_THRESHOLDS, floor_summary, plot_floor, sampling_floor

    out = Path(out)
    if not out.exists():
        raise InputError(f"{out}: dataset not found")
    ns = _parse_samples(samples)

    with open_dataset(out) as ds:
        uids = [u for u in ds.uids if ds.info(u).get("geometry")]  # not render-only ones
        if limit is not None:
            uids = uids[:max(int(limit), 0)]

        def meshes():
            for uid in uids:
                g = ds.geometry(uid, names=("mesh_vertices", "mesh_faces"))
                yield uid, g["mesh_vertices"], g["mesh_faces"]

        result = sampling_floor(meshes(), samples=ns, thresholds=FLOOR_THRESHOLDS, seed=seed)
    if not result.uids:
        raise InputError(f"{out}: no object with a watertight mesh to measure")
    summary = floor_summary(result, DEFAULT_THRESHOLDS)
    if plot is not None:
        plot_floor(result, plot)
    if as_json:
        echo(_dump(summary))
        return 0
    keys = [threshold_key(t) for t in DEFAULT_THRESHOLDS] + ["cd", "nc"]
    echo(f"floor: {len(result.uids)} object(s) in {out}, "
         f"{result.seconds.mean():.2f} s per object")
    echo(f"  {'N':>8} {'':6}" + "".join(f"{k:>9}" for k in keys))
    for n, s in summary["floor"].items():
        for which in ("mean", "worst"):
            echo(f"  {n:>8} {which:6}" + "".join(f"{s[which][k]:9.4f}" for k in keys))
    if plot is not None:
        echo(f"floor: wrote {plot}")
    return 0


__all__ = ["metrics_command", "floor_command"]
