"""Point-cloud shape metrics: Chamfer distance, normal consistency, F-score, precision, recall.

Two conventions (``convention=``):

- ``"paper"`` (SDFNet, from the original code): CD = mean(pred -> gt) + mean(gt -> pred),
  Euclidean, not squared, no 0.5 factor; NC = 0.5 (mean |n . n_nn| both ways, the normal of
  the nearest neighbour); F-score at d = 2PR / (P + R) with P, R the fractions of predicted /
  ground-truth points whose nearest neighbour on the other cloud is strictly closer than d.
- ``"occnet"`` (Occupancy Networks): CD-L1 = 0.5 (mean(pred -> gt) + mean(gt -> pred)), also
  CD-L2 = 0.5 (mean squared both ways); NC and F-scores as above.

Thresholds are fractions of the unit side of the normalized frame (0.01 == 1 %); the keys are
in percent: ``fs@0.5``, ``fs@1``, ..., ``precision@1``, ``recall@1``.

Speed: one KD-tree per cloud (the tree of the GT cloud answers pred -> gt, the tree of the
prediction gt -> pred) and one query per direction, with every core (pykdtree when installed,
else scipy's cKDTree); the queries are made in Morton (Z-curve) order, so neighbouring queries
walk the same branches of the tree (about 2x faster on 300K surface samples, which arrive in
random order), and each tree is built on its cloud in that order (3x faster than on random
order). Each query's answer depends on that query alone, so the distances and indices are
exactly those of unordered float64 queries. Scores, which are means and counts, are taken in
that order (counts exact; a mean can differ from one summed in the caller's order by float64
rounding, about 1e-16); only :func:`match_point_clouds` and :func:`nearest` put the answers
back in the caller's order. The smaller cloud, then the larger one's tree and normals, are made
on a second thread while this one orders the larger cloud and asks the first query. All
thresholds are counted on the same distances (nothing is computed twice).
"""

from __future__ import annotations

import math
import os
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..geometry.morton import morton_order

try:  # optional: faster exact queries on every core (OpenMP)
    from pykdtree.kdtree import KDTree as _FastKDTree
except ImportError:  # pragma: no cover - scipy alone is enough
    _FastKDTree = None

#: The paper's F-score thresholds, fractions of the unit side (0.5, 1, 2, 5, 10, 20 %).
DEFAULT_THRESHOLDS: tuple[float, ...] = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2)

CONVENTIONS = ("paper", "occnet")

#: Farthest two points of the unit cube can be: the original's score for a missing mesh.
MAX_DISTANCE = math.sqrt(3.0)


EMPTY_NOTE = ("scored as an empty prediction, as the original did (CD 2*sqrt(3), or sqrt(3) "
              "as occnet's CD-L1; NC -1; F-scores and IoU 0)")

#: Normal consistency of an empty prediction: -1, as the original's and OccNet's eval_mesh.
EMPTY_NC = -1.0


class EmptyPredictionWarning(UserWarning):
    """A prediction with no usable surface was scored as the original did (worst scores)."""


def threshold_key(threshold: float, prefix: str = "fs") -> str:
    """'fs@0.5' for 0.005: the threshold in percent of the unit side, shortest form."""
    return f"{prefix}@{round(float(threshold) * 100.0, 6):g}"


def parse_thresholds(text: str | None) -> tuple[float, ...]:
    """'0.5,1,2' (percent of the unit side) -> (0.005, 0.01, 0.02); None or '' -> defaults.

    Raises ValueError on a value that is not a positive finite number.
    """
    if text is None or not str(text).strip():
        return DEFAULT_THRESHOLDS
    out = []
    for part in str(text).split(","):
        part = part.strip().rstrip("%")
        if not part:
            continue
        v = float(part)
        if not math.isfinite(v) or v <= 0:
            raise ValueError(f"threshold {part!r} is not a positive number of percent")
        out.append(v / 100.0)
    if not out:
        raise ValueError(f"no thresholds in {text!r}")
    return tuple(out)


def _check_convention(convention: str) -> None:
    if convention not in CONVENTIONS:
        raise ValueError(f"convention must be one of {CONVENTIONS}, not {convention!r}")


def _unit(normals: np.ndarray) -> np.ndarray:
    """Unit normals, float32 for float32 normals (as stored surface samples are: |n . n_nn|
    then moves by about 1e-7, NC by less; half the memory traffic of the gathers) and float64
    otherwise; zero and non-finite normals become zero (they count as |n . n| = 0, never
    NaN). n * (1 / |n|): 5x faster than a broadcast divide with where=, and within 1 ulp of
    n / |n|."""
    src = np.asarray(normals)
    n = np.array(src, dtype=np.float32 if src.dtype == np.float32 else np.float64)  # a copy
    length = np.sqrt(np.einsum("ij,ij->i", n, n))
    ok = np.isfinite(length) & (length > 0)
    inv = np.zeros_like(length)
    np.divide(1.0, length, out=inv, where=ok)
    with np.errstate(invalid="ignore"):  # a non-finite normal, zeroed below
        n *= inv[:, None]
    if not ok.all():
        n[~ok] = 0.0  # NaN * 0 is NaN: set, not scaled
    return n


class _Cloud:
    """A cloud in Morton order with its KD-tree (and unit normals, in the same order): built
    once, used for both directions."""

    def __init__(self, points: np.ndarray, workers: int, unit_normals: np.ndarray | None = None,
                 tree: bool = True, leafsize: int = 16):
        pts = np.asarray(points).reshape(-1, 3)
        self.order = morton_order(pts)  # on the caller's dtype: it only orders
        self.sorted = np.take(pts, self.order, axis=0).astype(np.float64, copy=False)
        self.normals: np.ndarray | None = None
        self.set_normals(unit_normals)
        self.workers = workers
        self.squared = workers == -1 and _FastKDTree is not None
        self._query = None
        self._pending = None  # a Future of the tree and normals, made on another thread
        self.leafsize = leafsize  # pykdtree's default 16; _clouds gives the larger cloud 32
        if tree:
            self.build_tree()

    def build_tree(self) -> "_Cloud":
        """The KD-tree of the sorted points (3x faster to build than on random order)."""
        if self.squared:  # squared distances: the root taken once, in numpy, below
            tree = _FastKDTree(self.sorted, leafsize=self.leafsize)
            self._query = lambda q: tree.query(q, k=1, sqr_dists=True)
        else:
            tree = cKDTree(self.sorted)
            self._query = lambda q: tree.query(q, k=1, workers=self.workers)
        return self

    def set_normals(self, unit_normals: np.ndarray | None) -> "_Cloud":
        """Take (N, 3) unit normals in the caller's order (see _unit), or None."""
        if unit_normals is not None:
            self.normals = np.take(unit_normals, self.order, axis=0)
        return self

    def ready(self) -> "_Cloud":
        """Wait for the tree and normals still being made on another thread (_clouds)."""
        if self._pending is not None:
            self._pending.result()
            self._pending = None
        return self

    def nearest_sorted(self, queries: "_Cloud"
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """For each point of ``queries``, in ``queries``' sorted order: the float64 distance to
        and index (into this cloud's sorted order) of its nearest point here, and |n . n_nn|
        (float64) when both have normals, else None."""
        self.ready()  # this tree
        d, i = self._query(queries.sorted)  # the queries' sorted points are there already
        i = np.asarray(i, dtype=np.intp)
        d = np.sqrt(d) if self.squared else np.asarray(d, dtype=np.float64)
        dot = None
        queries.ready()  # their normals (made beside this query)
        if self.normals is not None and queries.normals is not None:
            # in the sorted order: the gathered normals lie close together in memory
            dot = np.abs(np.einsum("ij,ij->i", queries.normals,
                                   np.take(self.normals, i, axis=0))).astype(np.float64,
                                                                             copy=False)
        return d, i, dot

    def nearest_of(self, queries: "_Cloud") -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """:meth:`nearest_sorted` put back in the caller's order: distance (float64), index
        (int64, into this cloud's caller's order) and |n . n_nn| (float64) or None."""
        d_sorted, i_sorted, dot_sorted = self.nearest_sorted(queries)
        n = len(d_sorted)
        d = np.empty(n, dtype=np.float64)
        i = np.empty(n, dtype=np.int64)
        d[queries.order] = d_sorted
        i[queries.order] = np.take(self.order, i_sorted)
        dot = None
        if dot_sorted is not None:
            dot = np.empty(n, dtype=np.float64)
            dot[queries.order] = dot_sorted
        return d, i, dot


_BUILD_POOL: ThreadPoolExecutor | None = None


def _forget_pool() -> None:  # a forked child has none of its parent's threads
    global _BUILD_POOL
    _BUILD_POOL = None


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def _clouds(a: np.ndarray, b: np.ndarray, workers: int, a_normals=None, b_normals=None
            ) -> tuple[_Cloud, _Cloud]:
    """Both clouds ordered, their normals made unit and their trees built, on two threads:
    the smaller cloud whole and then the larger's tree on a second thread, the larger's order
    and normals here (numpy, the sort and the tree builds release the GIL). The larger
    cloud's tree may still be building when this returns (its first query waits for it)."""
    global _BUILD_POOL
    units = lambda n: None if n is None else _unit(np.asarray(n).reshape(-1, 3))  # noqa: E731
    if workers == 1:
        return _Cloud(a, workers, units(a_normals)), _Cloud(b, workers, units(b_normals))
    if _BUILD_POOL is None:
        _BUILD_POOL = ThreadPoolExecutor(1, thread_name_prefix="shapegen-kdtree")
    a_first = len(np.asarray(a).reshape(-1, 3)) >= len(np.asarray(b).reshape(-1, 3))
    big, small, big_n, small_n = (a, b, a_normals, b_normals) if a_first else (
        b, a, b_normals, a_normals)
    f_small = _BUILD_POOL.submit(lambda: _Cloud(small, workers, units(small_n)))
    # leaf size 32: a quarter faster to build, its (fewer) queries as fast (measured)
    c_big = _Cloud(big, workers, tree=False, leafsize=32)
    # the larger cloud's tree and normals: after the small cloud, on that thread; the first
    # query (into the small cloud's tree) need not wait for them
    c_big._pending = _BUILD_POOL.submit(lambda: c_big.build_tree().set_normals(units(big_n)))
    c_small = f_small.result()
    return (c_big, c_small) if a_first else (c_small, c_big)


def nearest(source: np.ndarray, target: np.ndarray, workers: int = -1
            ) -> tuple[np.ndarray, np.ndarray]:
    """Nearest target point of every source point (exact, float64).

    source (N, 3), target (M, 3) float -> distances (N,) float64 Euclidean, indices (N,) int64
    into target. ``workers=-1`` uses every core: pykdtree's OpenMP queries when it is
    installed (about 1.5x scipy's), else scipy's cKDTree; other values use cKDTree with that
    many threads. Queries run in Morton order (module docstring); the answers are the same.
    """
    src = _Cloud(source, workers, tree=False)  # only the target's tree is asked
    return _Cloud(target, workers).nearest_of(src)[:2]


@dataclass(frozen=True)
class Matching:
    """Nearest-neighbour correspondences between a predicted and a ground-truth cloud.

    pred_to_gt (N,) float64: distance of each predicted point to the nearest GT point
    (the original's 'accuracy' terms); pred_nearest (N,) int64: that GT point's index.
    gt_to_pred (M,) float64, gt_nearest (M,) int64: the same from GT to prediction
    ('completeness'). pred_normal_dot (N,), gt_normal_dot (M,) float64: |n . n_nn| in [0, 1]
    (to float32 rounding for float32 normals),
    or None when normals were not given. With ``caller_order=False`` (see
    :func:`match_point_clouds`) each cloud's arrays are in an order of its own and the indices
    point into the other cloud's: fit only for order-free statistics (means, counts).
    """

    pred_to_gt: np.ndarray
    pred_nearest: np.ndarray
    gt_to_pred: np.ndarray
    gt_nearest: np.ndarray
    pred_normal_dot: np.ndarray | None = None
    gt_normal_dot: np.ndarray | None = None


def match_point_clouds(pred_points: np.ndarray, gt_points: np.ndarray,
                       pred_normals: np.ndarray | None = None,
                       gt_normals: np.ndarray | None = None,
                       workers: int = -1, caller_order: bool = True) -> Matching:
    """Both directions' nearest neighbours, one tree and one query each.

    pred_points (N, 3), gt_points (M, 3) float; pred_normals (N, 3), gt_normals (M, 3) float
    or None (any length: they are normalized here; a zero normal scores 0). N, M >= 1.

    Distances exact in float64; |n . n_nn| from normals made unit in their own precision
    (float32 normals in float32: NC within about 1e-7). ``caller_order=False`` skips putting
    the answers back in the callers' orders (see :class:`Matching`); the scores are the same
    up to the rounding of sums taken in another order (about 1e-16).
    """
    p = np.asarray(pred_points).reshape(-1, 3)  # ordered and typed in _Cloud
    g = np.asarray(gt_points).reshape(-1, 3)
    if len(p) == 0 or len(g) == 0:
        raise ValueError("match_point_clouds needs at least one point on each side")
    with_normals = pred_normals is not None and gt_normals is not None
    cp, cg = _clouds(p, g, workers, *((pred_normals, gt_normals) if with_normals else ()))
    ask = (lambda tree, q: tree.nearest_of(q)) if caller_order else (  # noqa: E731
        lambda tree, q: tree.nearest_sorted(q))
    # one tree per cloud, for both directions; first the query into the tree that is ready
    # (the smaller cloud's: the larger one's may still be building, see _clouds)
    if cp._pending is not None:
        d_pg, i_pg, dot_p = ask(cg, cp)
        d_gp, i_gp, dot_g = ask(cp, cg)
    else:
        d_gp, i_gp, dot_g = ask(cp, cg)
        d_pg, i_pg, dot_p = ask(cg, cp)
    return Matching(d_pg, i_pg, d_gp, i_gp, dot_p, dot_g)


def _fraction_below(distances: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """(T,) fraction of distances strictly below each threshold (a count per threshold: for
    the few thresholds used, cheaper than one sort)."""
    if len(distances) == 0:
        return np.zeros(len(thresholds))
    if len(thresholds) > 16:
        s = np.sort(distances)
        return np.searchsorted(s, thresholds, side="left") / len(s)
    return np.array([np.count_nonzero(distances < t) for t in thresholds],
                    dtype=np.float64) / len(distances)


def fscore_curve(pred_to_gt: np.ndarray, gt_to_pred: np.ndarray,
                 thresholds) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """F-score, precision and recall (each (T,) float64) at each threshold, strict '<'.

    pred_to_gt (N,), gt_to_pred (M,) float: nearest-neighbour distances each way.
    Where precision + recall is 0 the F-score is 0.
    """
    t = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    precision = _fraction_below(np.asarray(pred_to_gt, dtype=np.float64), t)
    recall = _fraction_below(np.asarray(gt_to_pred, dtype=np.float64), t)
    denom = precision + recall
    fs = np.divide(2 * precision * recall, denom, out=np.zeros_like(denom), where=denom > 0)
    return fs, precision, recall


def empty_scores(thresholds=DEFAULT_THRESHOLDS, convention: str = "paper") -> dict:
    """The scores of a prediction with no surface, as the original gave them.

    CD 2 sqrt(3) (paper) or sqrt(3) (occnet CD-L1; CD-L2 3), accuracy and completeness
    sqrt(3), NC (and both normal terms) -1 as both peers, every F-score, precision and
    recall 0.
    """
    _check_convention(convention)
    out = {"accuracy": MAX_DISTANCE, "completeness": MAX_DISTANCE,
           "normals_accuracy": EMPTY_NC, "normals_completeness": EMPTY_NC, "nc": EMPTY_NC}
    if convention == "paper":
        out["cd"] = 2 * MAX_DISTANCE
    else:
        out["cd"] = MAX_DISTANCE
        out["cd_l2"] = 3.0
    for t in thresholds:
        out[threshold_key(t)] = 0.0
        out[threshold_key(t, "precision")] = 0.0
        out[threshold_key(t, "recall")] = 0.0
    return out


def warn_empty(what: str) -> None:
    """Warn (EmptyPredictionWarning) that ``what`` is scored as an empty prediction."""
    warnings.warn(f"{what}: {EMPTY_NOTE}", EmptyPredictionWarning, stacklevel=3)


def scores_from_matching(m: Matching, thresholds=DEFAULT_THRESHOLDS,
                         convention: str = "paper", pred_mask: np.ndarray | None = None,
                         gt_mask: np.ndarray | None = None) -> dict:
    """Metrics from precomputed correspondences, optionally over a part of each cloud.

    pred_mask (N,) bool, gt_mask (M,) bool select the points that count (e.g. the visible
    part); a predicted point keeps its distance to the whole GT cloud, which for a point whose
    nearest GT point lies in the part equals its distance to the part. A part with no
    predicted points scores as empty (no warning); one with no GT points gives NaN.
    Returns a dict of floats: cd, nc, accuracy, completeness, normals_accuracy,
    normals_completeness, fs@..., precision@..., recall@... (and cd_l2 for occnet).
    """
    _check_convention(convention)
    d_pg, d_gp = m.pred_to_gt, m.gt_to_pred
    dot_p, dot_g = m.pred_normal_dot, m.gt_normal_dot
    if pred_mask is not None:
        d_pg = d_pg[pred_mask]
        dot_p = None if dot_p is None else dot_p[pred_mask]
    if gt_mask is not None:
        d_gp = d_gp[gt_mask]
        dot_g = None if dot_g is None else dot_g[gt_mask]
    if len(d_gp) == 0:
        return {k: float("nan") for k in empty_scores(thresholds, convention)}
    if len(d_pg) == 0:
        return empty_scores(thresholds, convention)

    acc, comp = float(d_pg.mean()), float(d_gp.mean())
    out = {"accuracy": acc, "completeness": comp}
    if convention == "paper":
        out["cd"] = acc + comp
    else:
        out["cd"] = 0.5 * (acc + comp)
        out["cd_l2"] = 0.5 * (float(np.mean(d_pg ** 2)) + float(np.mean(d_gp ** 2)))
    if dot_p is not None and dot_g is not None:
        out["normals_accuracy"] = float(dot_p.mean())
        out["normals_completeness"] = float(dot_g.mean())
        out["nc"] = 0.5 * (out["normals_accuracy"] + out["normals_completeness"])
    fs, precision, recall = fscore_curve(d_pg, d_gp, thresholds)
    for t, f, p, r in zip(thresholds, fs, precision, recall):
        out[threshold_key(t)] = float(f)
        out[threshold_key(t, "precision")] = float(p)
        out[threshold_key(t, "recall")] = float(r)
    return out


def _all_finite(x: np.ndarray) -> bool:
    """Every value finite: a sum first (one pass, no mask; NaN or inf make it non-finite),
    the full test only where the sum is not finite (it may also overflow)."""
    with np.errstate(invalid="ignore", over="ignore"):
        if np.isfinite(x.sum()):
            return True
    return bool(np.isfinite(x).all())


def score_point_clouds(pred_points: np.ndarray, gt_points: np.ndarray,
                       pred_normals: np.ndarray | None = None,
                       gt_normals: np.ndarray | None = None, *,
                       thresholds=DEFAULT_THRESHOLDS, convention: str = "paper",
                       workers: int = -1) -> dict:
    """CD, NC, F-scores, precision and recall of a predicted cloud against a GT cloud.

    pred_points (N, 3), gt_points (M, 3) float in the same frame (units of the unit side);
    normals (N, 3) / (M, 3) or None (then no nc keys). An empty or non-finite prediction
    scores as :func:`empty_scores` with an EmptyPredictionWarning. See
    :func:`scores_from_matching` for the keys.
    """
    _check_convention(convention)
    p = np.asarray(pred_points).reshape(-1, 3)
    g = np.asarray(gt_points).reshape(-1, 3)
    if not (np.issubdtype(p.dtype, np.floating) and np.issubdtype(g.dtype, np.floating)):
        p, g = p.astype(np.float64), g.astype(np.float64)
    if len(g) == 0 or not _all_finite(g):
        raise ValueError("ground-truth points are empty or not finite")
    if len(p) == 0 or not _all_finite(p):
        warn_empty("prediction point cloud is empty or not finite")
        return empty_scores(thresholds, convention)
    m = match_point_clouds(p, g, pred_normals, gt_normals, workers, caller_order=False)
    return scores_from_matching(m, thresholds, convention)


def iou(occupancy_pred: np.ndarray, occupancy_gt: np.ndarray) -> float:
    """|A and B| / |A or B| of two (K,) bool occupancies (0 where the union is empty, as the
    original did)."""
    a = np.asarray(occupancy_pred, dtype=bool).reshape(-1)
    b = np.asarray(occupancy_gt, dtype=bool).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"occupancies differ in length: {a.shape} vs {b.shape}")
    union = np.count_nonzero(a | b)
    if union == 0:
        return 0.0
    return float(np.count_nonzero(a & b) / union)


__all__ = ["DEFAULT_THRESHOLDS", "CONVENTIONS", "MAX_DISTANCE", "EMPTY_NC",
           "EmptyPredictionWarning", "threshold_key", "parse_thresholds", "morton_order",
           "nearest", "Matching", "match_point_clouds",
           "fscore_curve", "empty_scores", "warn_empty", "scores_from_matching",
           "score_point_clouds", "iou"]
