"""Area-uniform surface samples with their normals."""

from __future__ import annotations

import numpy as np


class SurfaceSampler:
    """Area-uniform surface samples of one mesh, drawn many times: the triangles' corners,
    cross products and area CDF are computed once (draws are those of :func:`sample_surface`,
    bit for bit)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(faces, dtype=np.int64)
        self.a, self.b, self.c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        self.cross = np.cross(self.b - self.a, self.c - self.a)
        self.area2 = np.linalg.norm(self.cross, axis=1)
        total = self.area2.sum()
        self.empty = not np.isfinite(total) or total <= 0
        self.cdf = None if self.empty else np.cumsum(self.area2)

    def sample(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """n area-uniform points and their faces' unit normals (see :func:`sample_surface`)."""
        if self.empty or n <= 0:
            return np.zeros((max(n, 0), 3)), np.zeros((max(n, 0), 3))
        cdf = self.cdf
        idx = np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right")
        idx = np.minimum(idx, len(cdf) - 1)
        r1 = np.sqrt(rng.random(n))[:, None]
        r2 = rng.random(n)[:, None]
        points = (1 - r1) * self.a[idx] + r1 * (1 - r2) * self.b[idx] + r1 * r2 * self.c[idx]
        normals = self.cross[idx] / self.area2[idx, None]
        return points, normals


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n area-uniform points on the triangles and the unit normals of their faces.

    vertices (V, 3), faces (F, 3) -> points (n, 3) float64, normals (n, 3) float64. Normals
    follow the faces' winding (outward on an outward-oriented mesh); zero-area faces are never
    drawn. For many draws from one mesh, keep a :class:`SurfaceSampler`.
    """
    return SurfaceSampler(vertices, faces).sample(n, rng)


__all__ = ["SurfaceSampler", "sample_surface"]
