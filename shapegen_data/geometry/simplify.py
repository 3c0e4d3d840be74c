"""Simplify a watertight mesh to a face budget where fidelity holds.

Quadric edge collapse (fast-simplification, the Fast-Quadric-Mesh-Simplification library).
A result is kept only if it is still a closed 2-manifold (manifold3d) and its surface stays
within ``tolerance`` of the input both ways (on samples); otherwise the budget is doubled and
the input is returned when no budget below its own size holds.
"""

from __future__ import annotations

import fast_simplification
import numpy as np

from .distance import MeshDistance
from .validate import InvalidMesh, validate_closed_manifold


def two_sided_distance(v1, f1, v2, f2, n: int, rng: np.random.Generator, *,
                       d1: MeshDistance | None = None, d2: MeshDistance | None = None
                       ) -> tuple[float, float]:
    """(max, mean) over n area-uniform samples of each mesh of the distance to the other.
    d1, d2: the meshes' MeshDistance when already built, on the same arrays (the values are
    the same)."""
    d1 = MeshDistance(v1, f1, build="fast") if d1 is None else d1
    d2 = MeshDistance(v2, f2, build="fast") if d2 is None else d2
    # drawn from the meshes' kept samplers (the draws of sample_surface): a caller that
    # keeps d1 or d2 draws from that mesh again without making its sampler twice
    p1, _ = d1.sample_surface(n, rng)
    p2, _ = d2.sample_surface(n, rng)
    d = np.concatenate([d2.approx_unsigned(p1), d1.approx_unsigned(p2)])
    return float(d.max()), float(d.mean())


def simplify_to_budget(vertices: np.ndarray, faces: np.ndarray, budget: int, tolerance: float,
                       rng: np.random.Generator, *, samples: int = 10_000,
                       threads: int | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """(vertices (V', 3) float64, faces (F', 3) int64, info) with F' <= budget where fidelity
    holds: a closed 2-manifold whose sampled two-sided distance to the input is at most
    ``tolerance`` (max) and ``tolerance / 10`` (mean). Otherwise the budget doubles; the input
    comes back unchanged when no smaller budget holds. info: simplified (bool), faces_before,
    simplify_max_error, simplify_mean_error (of the accepted result), report (the
    manifold_report of the accepted result) and distance (its MeshDistance, a "sah" BVH on
    exactly the returned arrays, for the caller to query on). ``threads``: its distance
    queries' threads (None: distance.default_threads())."""

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    info = {"simplified": False, "faces_before": int(len(f))}
    target = int(budget)
    d_input = None  # the input's BVH: built once, only asked a few thousand times
    while target < len(f):
        sv, sf = fast_simplification.simplify(v.astype(np.float32), f.astype(np.int32),
                                              target_count=target)
        sv = np.asarray(sv, dtype=np.float64)
        sf = np.asarray(sf, dtype=np.int64)
        try:
            sv, sf, report = validate_closed_manifold(sv, sf)
            sv = sv.astype(np.float64)
            if d_input is None:
                d_input = MeshDistance(v, f, build="fast", threads=threads)
            d_result = MeshDistance(sv, sf, threads=threads)  # kept for the caller's SDF queries
            err_max, err_mean = two_sided_distance(v, f, sv, sf, samples, rng, d1=d_input,
                                                   d2=d_result)
        except InvalidMesh:
            err_max = err_mean = np.inf
        if err_max <= tolerance and err_mean <= tolerance / 10:
            info.update(simplified=True, simplify_max_error=err_max,
                        simplify_mean_error=err_mean, report=report, distance=d_result)
            return sv, sf, info
        target *= 2
    return v, f, info


def simplify_source(vertices: np.ndarray, faces: np.ndarray, limit: int
                    ) -> tuple[np.ndarray, np.ndarray]:
    """A source soup of more than ``limit`` faces simplified to about ``limit`` (quadric edge
    collapse) -> (vertices (V', 3) float64, faces (F', 3) int64); returned as is when it has
    at most ``limit``. For the watertight step only: the soup need not be manifold, and the
    offset surface's own grid (about 1/256 of the box) is coarser than what is collapsed."""
    f = np.asarray(faces, dtype=np.int64)
    if len(f) <= limit:
        return np.asarray(vertices, dtype=np.float64), f
    sv, sf = fast_simplification.simplify(np.asarray(vertices, dtype=np.float32),
                                          f.astype(np.int32), target_count=int(limit))
    return np.asarray(sv, dtype=np.float64), np.asarray(sf, dtype=np.int64)


__all__ = ["two_sided_distance", "simplify_to_budget", "simplify_source"]
