"""Area-uniform surface samples with their normals."""

from __future__ import annotations

import numpy as np


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n area-uniform points on the triangles and the unit normals of their faces.

    vertices (V, 3), faces (F, 3) -> points (n, 3) float64, normals (n, 3) float64. Normals
    follow the faces' winding (outward on an outward-oriented mesh); zero-area faces are never
    drawn.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(b - a, c - a)
    area2 = np.linalg.norm(cross, axis=1)
    total = area2.sum()
    if not np.isfinite(total) or total <= 0 or n <= 0:
        return np.zeros((max(n, 0), 3)), np.zeros((max(n, 0), 3))
    cdf = np.cumsum(area2)
    idx = np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right")
    idx = np.minimum(idx, len(f) - 1)
    r1 = np.sqrt(rng.random(n))[:, None]
    r2 = rng.random(n)[:, None]
    points = (1 - r1) * a[idx] + r1 * (1 - r2) * b[idx] + r1 * r2 * c[idx]
    normals = cross[idx] / area2[idx, None]
    return points, normals


__all__ = ["sample_surface"]
