"""Signed distances and inside tests against a mesh (libigl). Negative inside (CONTRACT.md).

On a watertight, outward-oriented mesh every sign method agrees; these functions take the
sign from the fast winding number, which also behaves on meshes that are not quite closed
(generalized winding number > 0.5 means inside).
"""

from __future__ import annotations

import igl
import numpy as np


def _arrays(vertices, faces, points):
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    return v, f, p


def winding_number(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) float64 generalized winding number of (N, 3) points (about 1 inside, 0 outside)."""
    v, f, p = _arrays(vertices, faces, points)
    if len(p) == 0:
        return np.zeros(0)
    return np.asarray(igl.fast_winding_number(v, f, p), dtype=np.float64)


def contains(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) bool: whether each of the (N, 3) points lies inside the mesh."""
    return winding_number(vertices, faces, points) > 0.5


def unsigned_distance(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray
                      ) -> np.ndarray:
    """(N,) float64 exact Euclidean distance from each point to the nearest triangle."""
    v, f, p = _arrays(vertices, faces, points)
    if len(p) == 0:
        return np.zeros(0)
    d2, _, _ = igl.point_mesh_squared_distance(p, v, f)
    return np.sqrt(np.maximum(np.asarray(d2), 0.0))


def signed_distance(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray
                    ) -> np.ndarray:
    """(N,) float64 exact distance to the surface, negative inside (winding-number sign)."""
    d = unsigned_distance(vertices, faces, points)
    inside = contains(vertices, faces, points)
    return np.where(inside, -d, d)


__all__ = ["winding_number", "contains", "unsigned_distance", "signed_distance"]
