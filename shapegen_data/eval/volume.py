"""Volumetric IoU: the points it is measured on and the inside tests (numpy, libigl).

Two sets of points, both in the normalized object frame (units of the unit side):

- uniform: uniform in the axis-aligned cube of side 1.2 centred at the origin (the paper's
  volume; Occupancy Networks use side 1.1, the unit box padded by 0.1);
- near-surface: the training layout the original scored IoU on ("the same density as
  training"): 50 % within 0.03 of the ground-truth surface, 30 % more within 0.1, 20 %
  uniform in the cube of side 1.2.

Occupancy comes from the winding-number inside test of ``geometry.sdf.contains``.
"""

from __future__ import annotations

import numpy as np

from ..geometry.sdf import contains
from ..geometry.surface import sample_surface

#: (fraction of the points, largest offset from the surface or None for uniform in the cube).
NEAR_SURFACE_LAYOUT: tuple[tuple[float, float | None], ...] = (
    (0.5, 0.03), (0.3, 0.1), (0.2, None))

PAPER_CUBE_SIDE = 1.2
OCCNET_CUBE_SIDE = 1.1


def sample_uniform_cube(n: int, rng: np.random.Generator,
                        side: float = PAPER_CUBE_SIDE) -> np.ndarray:
    """(n, 3) float64 points uniform in the cube [-side/2, side/2]^3."""
    return (rng.random((int(n), 3)) - 0.5) * float(side)


def sample_near_surface(vertices: np.ndarray, faces: np.ndarray, n: int,
                        rng: np.random.Generator,
                        layout=NEAR_SURFACE_LAYOUT,
                        side: float = PAPER_CUBE_SIDE) -> np.ndarray:
    """(n, 3) float64 IoU points near the surface of a mesh in the training layout.

    vertices (V, 3), faces (F, 3). For each (fraction, offset) of ``layout`` a surface point
    is moved along its face normal by a signed distance uniform in [-offset, offset], so it
    lies within ``offset`` of the surface; ``offset=None`` means uniform in the cube of side
    ``side``. The last entry takes the rounding remainder.
    """
    n = int(n)
    counts = [int(round(frac * n)) for frac, _ in layout[:-1]]
    counts.append(max(n - sum(counts), 0))
    parts = []
    for (_, offset), k in zip(layout, counts):
        if k == 0:
            continue
        if offset is None:
            parts.append(sample_uniform_cube(k, rng, side))
            continue
        p, nrm = sample_surface(vertices, faces, k, rng)
        parts.append(p + nrm * rng.uniform(-offset, offset, size=(k, 1)))
    return np.concatenate(parts) if parts else np.zeros((0, 3))


def is_watertight(vertices: np.ndarray, faces: np.ndarray) -> bool:
    """Whether every edge of the mesh is shared by exactly two faces.

    vertices (V, 3), faces (F, 3). Vertices at the same position count as one (meshes split
    at UV seams are closed); a mesh with no faces is not watertight.
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(f) == 0 or len(v) == 0:
        return False
    _, inverse = np.unique(v, axis=0, return_inverse=True)
    f = np.asarray(inverse).reshape(-1)[f]
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool(np.all(counts == 2))


def has_surface(vertices: np.ndarray, faces: np.ndarray) -> bool:
    """Whether a mesh can be sampled: faces, finite vertices where used, positive area."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces).reshape(-1, 3)
    if len(f) == 0 or len(v) == 0:
        return False
    if f.min() < 0 or f.max() >= len(v):
        return False
    used = v[np.unique(f)]
    if not np.isfinite(used).all():
        return False
    f = f.astype(np.int64)
    area = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    return bool(np.isfinite(area.sum()) and area.sum() > 0)


def occupancy(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(K,) bool: whether each of the (K, 3) points is inside the mesh (winding number)."""
    return contains(vertices, faces, points)


__all__ = ["NEAR_SURFACE_LAYOUT", "PAPER_CUBE_SIDE", "OCCNET_CUBE_SIDE", "sample_uniform_cube",
           "sample_near_surface", "is_watertight", "has_surface", "occupancy"]
