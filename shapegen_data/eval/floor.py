"""The sampling floor (paper, supplement): each surface scored against a second, independent
sampling of itself with N points.

Identical shapes should score CD 0, NC 1 and F-score 1; what they do score is the best any
comparison at that N and threshold can measure. Per N: the mean over objects (with its
standard deviation, the plot's error bars) and the worst object (lowest F-score and NC,
highest CD). It tells a user how many points their threshold needs.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..geometry.surface import sample_surface
from ..seeding import rng_for
from .metrics import DEFAULT_THRESHOLDS, fscore_curve, match_point_clouds, threshold_key
from .volume import has_surface

log = logging.getLogger(__name__)

DEFAULT_SAMPLES: tuple[int, ...] = (10_000, 100_000)

#: Thresholds the floor is computed at (fractions of the unit side): the paper's six and a
#: finer grid for the plot's F-score curves (reading them costs nothing once the distances
#: are known).
FLOOR_THRESHOLDS: tuple[float, ...] = tuple(sorted(set(DEFAULT_THRESHOLDS) | {
    p / 100.0 for p in (0.1, 0.2, 0.3, 0.4, 0.75, 1.25, 1.5, 1.75, 2.5, 3, 4, 7.5, 15)}))


@dataclass(frozen=True)
class FloorResult:
    """Per-object sampling-floor scores.

    uids: the O objects scored; samples (S,) point counts N; thresholds (T,) fractions of the
    unit side; fscore (O, S, T), cd (O, S) paper convention, nc (O, S) float64;
    seconds (O,) float64 time spent on each object (all N).
    """

    uids: list[str]
    samples: tuple[int, ...]
    thresholds: tuple[float, ...]
    fscore: np.ndarray
    cd: np.ndarray
    nc: np.ndarray
    seconds: np.ndarray


def floor_of_mesh(vertices: np.ndarray, faces: np.ndarray, n: int, rng_a: np.random.Generator,
                  rng_b: np.random.Generator, thresholds=FLOOR_THRESHOLDS,
                  workers: int = -1) -> tuple[np.ndarray, float, float]:
    """One object's floor at one N: (fscore (T,), cd, nc) of two independent samplings.

    vertices (V, 3), faces (F, 3) with a surface; rng_a, rng_b draw the two samplings.
    """
    a, an = sample_surface(vertices, faces, n, rng_a)
    b, bn = sample_surface(vertices, faces, n, rng_b)
    m = match_point_clouds(a, b, an, bn, workers, caller_order=False)
    fs, _, _ = fscore_curve(m.pred_to_gt, m.gt_to_pred, thresholds)
    cd = float(m.pred_to_gt.mean() + m.gt_to_pred.mean())
    nc = 0.5 * float(m.pred_normal_dot.mean() + m.gt_normal_dot.mean())
    return fs, cd, nc


def sampling_floor(meshes: Iterable[tuple[str, np.ndarray, np.ndarray]],
                   samples=DEFAULT_SAMPLES, thresholds=FLOOR_THRESHOLDS, seed: int = 0,
                   workers: int = -1,
                   progress: Callable[[str], None] | None = None) -> FloorResult:
    """The sampling floor of every mesh at every N in ``samples``.

    meshes: (uid, vertices (V, 3), faces (F, 3)) in the normalized frame; meshes with no
    surface are skipped with a log warning. The two samplings of an object at N are drawn
    from rng_for(seed, uid, "floor", N, 0) and (..., 1), so results do not depend on order.
    ``progress`` is called with each uid when it is done.
    """
    samples = tuple(int(n) for n in samples)
    thresholds = tuple(float(t) for t in thresholds)
    uids, fss, cds, ncs, secs = [], [], [], [], []
    for uid, v, f in meshes:
        if not has_surface(v, f):
            log.warning("floor: object %s has no surface; skipped", uid)
            continue
        t0 = time.perf_counter()
        per_n = [floor_of_mesh(v, f, n, rng_for(seed, uid, "floor", n, 0),
                               rng_for(seed, uid, "floor", n, 1), thresholds, workers)
                 for n in samples]
        secs.append(time.perf_counter() - t0)
        uids.append(uid)
        fss.append([x[0] for x in per_n])
        cds.append([x[1] for x in per_n])
        ncs.append([x[2] for x in per_n])
        if progress is not None:
            progress(uid)
    o, s, t = len(uids), len(samples), len(thresholds)
    return FloorResult(uids, samples, thresholds,
                       np.asarray(fss, dtype=np.float64).reshape(o, s, t),
                       np.asarray(cds, dtype=np.float64).reshape(o, s),
                       np.asarray(ncs, dtype=np.float64).reshape(o, s),
                       np.asarray(secs, dtype=np.float64))


def _threshold_index(result: FloorResult, t: float) -> int:
    hits = np.flatnonzero(np.isclose(result.thresholds, t, rtol=1e-9, atol=1e-12))
    if len(hits) == 0:
        raise ValueError(f"the floor was not computed at threshold {t}")
    return int(hits[0])


def floor_summary(result: FloorResult, thresholds=DEFAULT_THRESHOLDS) -> dict:
    """The JSON form of CONTRACT.md's ``floor --json``.

    {"floor": {"<N>": {"mean": {"fs@0.5": ..., ..., "cd": ..., "nc": ...},
                        "worst": {...}}}}; worst is the lowest F-score and NC and the highest
    CD over the objects. Raises ValueError when no object was scored.
    """
    if len(result.uids) == 0:
        raise ValueError("no object was scored")
    idx = [_threshold_index(result, t) for t in thresholds]
    out = {}
    for j, n in enumerate(result.samples):
        mean, worst = {}, {}
        for t, k in zip(thresholds, idx):
            col = result.fscore[:, j, k]
            mean[threshold_key(t)] = float(col.mean())
            worst[threshold_key(t)] = float(col.min())
        mean["cd"], worst["cd"] = float(result.cd[:, j].mean()), float(result.cd[:, j].max())
        mean["nc"], worst["nc"] = float(result.nc[:, j].mean()), float(result.nc[:, j].min())
        out[str(n)] = {"mean": mean, "worst": worst}
    return {"floor": out}


def _label(n: int) -> str:
    if n >= 1_000_000 and n % 1_000_000 == 0:
        return f"{n // 1_000_000}M"
    if n >= 1000 and n % 1000 == 0:
        return f"{n // 1000}K"
    return str(n)


def plot_floor(result: FloorResult, path: str | Path) -> Path:
    """Write the supplement's figure to ``path`` (PNG, Agg; no display needed).

    Left: F-score against the threshold (% of the unit side, log axis), one colour per N,
    the mean with standard-deviation error bars (solid) and the worst object (dashed).
    Middle and right: CD and NC against N, mean with error bars and the worst object (CD and
    NC do not depend on the threshold).
    """

    if len(result.uids) == 0:
        raise ValueError("no object was scored")
    path = Path(path)
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415 - plots only
    from matplotlib.figure import Figure  # noqa: PLC0415

    fig = Figure(figsize=(15, 4.5), dpi=100)
    FigureCanvasAgg(fig)
    ax_fs, ax_cd, ax_nc = fig.subplots(1, 3)
    pct = np.asarray(result.thresholds) * 100.0
    colors = [f"C{i % 10}" for i in range(len(result.samples))]
    for j, (n, col) in enumerate(zip(result.samples, colors)):
        fs = result.fscore[:, j, :]
        ax_fs.errorbar(pct, fs.mean(0), yerr=fs.std(0), color=col, marker="o", ms=3,
                       capsize=2, label=f"N={_label(n)} mean")
        ax_fs.plot(pct, fs.min(0), color=col, ls="--", label=f"N={_label(n)} worst")
    ax_fs.set_xscale("log")
    ax_fs.set_xlabel("threshold d (% of the unit side)")
    ax_fs.set_ylabel("F-score@d")
    ax_fs.set_ylim(-0.02, 1.02)
    ax_fs.set_title("Sampling floor: F-score (higher is better)")
    ax_fs.grid(True, which="both", alpha=0.3)
    ax_fs.legend(fontsize=7)
    ns = np.asarray(result.samples)
    for ax, values, worst, name, better in (
            (ax_cd, result.cd, result.cd.max(0), "CD", "lower"),
            (ax_nc, result.nc, result.nc.min(0), "NC", "higher")):
        ax.errorbar(ns, values.mean(0), yerr=values.std(0), color="C0", marker="o",
                    capsize=3, label="mean")
        ax.plot(ns, worst, color="C3", ls="--", marker="x", label="worst")
        ax.set_xscale("log")
        ax.set_xticks(ns, [_label(int(n)) for n in ns])
        ax.set_xlabel("points per sampling N")
        ax.set_ylabel(name)
        ax.set_title(f"Sampling floor: {name} ({better} is better)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"Sampling floor over {len(result.uids)} object(s)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


__all__ = ["DEFAULT_SAMPLES", "FLOOR_THRESHOLDS", "FloorResult", "floor_of_mesh",
           "sampling_floor", "floor_summary", "plot_floor"]
