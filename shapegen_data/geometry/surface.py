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
        self._packed: np.ndarray | None = None  # (12, F) float32 for sample_unordered
        self._last = 0 if self.empty else int(np.flatnonzero(self.area2 > 0)[-1])

    def sample_unordered(self, n: int, rng: np.random.Generator
                         ) -> tuple[np.ndarray, np.ndarray]:
        """n area-uniform points (n, 3) float32 and their faces' unit normals (n, 3) float32,
        grouped by face (the points come in face order, not at random): for order-free uses
        such as the metrics. The same distribution as :meth:`sample` (other draws):

        - the faces: n sorted uniforms made directly as order statistics (normalized
          cumulative sums of n + 1 exponential draws, no sort), cut by each face's end on
          the area CDF (F binary searches into the sorted draws instead of n into the CDF),
          so each face's count is one slice and the gathers below are sequential repeats;
        - the barycentrics: float32 draws (the point moves by float32 rounding, about 6e-8
          in the unit frame, as storing it in float32 does); the corners, edges and unit
          normals packed per face in one float32 array.
        """
        if self.empty or n <= 0:
            z = np.zeros((max(n, 0), 3), dtype=np.float32)
            return z, z.copy()
        if self._packed is None:  # rows: corner a, edges b - a and c - a, unit normal
            normals = self.cross / np.where(self.area2 > 0, self.area2, 1.0)[:, None]
            self._packed = np.ascontiguousarray(np.concatenate(
                [self.a, self.b - self.a, self.c - self.a, normals], axis=1).T,
                dtype=np.float32)  # (12, F): every pass below runs along contiguous rows
        s = np.cumsum(rng.standard_exponential(n + 1))
        u = s[:n]
        u *= self.cdf[-1] / s[n]  # n sorted uniforms on [0, total area)
        ends = np.searchsorted(u, self.cdf, side="right")  # points drawn on faces 0..k
        ends[self._last:] = n  # rounding at the CDF's end: every point lands on a face
        per_point = np.repeat(self._packed, np.diff(ends, prepend=0), axis=1)  # (12, n)
        r1 = np.sqrt(rng.random(n, dtype=np.float32))
        w2 = rng.random(n, dtype=np.float32)
        w1 = r1 - r1 * w2  # r1 (1 - r2)
        w2 *= r1           # r1 r2
        points = np.empty((3, n), dtype=np.float32)
        for k in range(3):
            np.multiply(per_point[3 + k], w1, out=points[k])
            points[k] += per_point[k]
            points[k] += per_point[6 + k] * w2
        return np.ascontiguousarray(points.T), np.ascontiguousarray(per_point[9:].T)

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


def sample_surface_unordered(vertices: np.ndarray, faces: np.ndarray, n: int,
                             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n area-uniform points (n, 3) float32 on the triangles and their faces' unit normals
    (n, 3) float32, grouped by face: the distribution of :func:`sample_surface`, several
    times faster (see :meth:`SurfaceSampler.sample_unordered`), for uses that do not depend
    on the points' order (the metrics)."""
    return SurfaceSampler(vertices, faces).sample_unordered(n, rng)


__all__ = ["SurfaceSampler", "sample_surface", "sample_surface_unordered"]
