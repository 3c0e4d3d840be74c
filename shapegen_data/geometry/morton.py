"""Morton (Z-order) permutations of 3D points: neighbouring points end up close in the
order, so a batch of nearest-neighbour or nearest-triangle queries made in that order walks the
same branches of its tree one after another (about 1.5x to 2x faster on randomly ordered
surface samples). Used by the BVH queries (geometry.distance) and the point-cloud metrics
(eval.metrics); each query's answer is its own, so the order never changes a value."""

from __future__ import annotations

import numpy as np

MORTON_BITS = 10  # cells per axis 2**10: far finer than any tree leaf at 100K+ points


def _spread_bits(x: np.ndarray) -> np.ndarray:
    """Interleave two zero bits after each of the low 10 bits of x (uint32)."""
    x = (x | (x << np.uint32(16))) & np.uint32(0x030000FF)
    x = (x | (x << np.uint32(8))) & np.uint32(0x0300F00F)
    x = (x | (x << np.uint32(4))) & np.uint32(0x030C30C3)
    x = (x | (x << np.uint32(2))) & np.uint32(0x09249249)
    return x


_SPREAD = _spread_bits(np.arange(1 << MORTON_BITS, dtype=np.uint32))  # one gather per axis


def morton_order(points: np.ndarray) -> np.ndarray:
    """(N,) int64 permutation that visits the (N, 3) points along a Z-order curve over their
    bounding box (the order among points of one cell is unspecified; a non-finite point goes
    to some cell)."""
    p = np.asarray(points).reshape(-1, 3)
    if len(p) < 2:
        return np.arange(len(p), dtype=np.int64)
    cols = np.ascontiguousarray(p.T)  # one transpose: every pass below on contiguous rows
    lo = [float(c.min()) for c in cols]  # per row: a strided axis-0 reduce is 10x slower
    side = max(float(c.max()) - m for c, m in zip(cols, lo))
    scale = ((1 << MORTON_BITS) - 1) / side if side > 0 else 0.0
    code = np.zeros(len(p), dtype=np.uint32)
    for k in range(3):
        cell = ((cols[k] - lo[k]) * scale).astype(np.intp)
        np.clip(cell, 0, (1 << MORTON_BITS) - 1, out=cell)  # NaN or inf: some cell, no error
        code |= np.take(_SPREAD, cell) << np.uint32(k)  # take: 3x faster than a[idx]
    return np.argsort(code)


__all__ = ["MORTON_BITS", "morton_order"]
