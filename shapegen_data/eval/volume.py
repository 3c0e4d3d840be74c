"""Volumetric IoU: the points it is measured on and the inside tests (numpy, libigl).

Two sets of points, both in the normalized object frame (units of the unit side):

- uniform: uniform in the axis-aligned cube of side 1.2 centred at the origin (the paper's
  volume; Occupancy Networks use side 1.1, the unit box padded by 0.1);
- near-surface: the training layout the original scored IoU on ("the same density as
  training"): 50 % within 0.03 of the ground-truth surface, 30 % more within 0.1, 20 %
  uniform in the cube of side 1.2.

Occupancy comes from the winding-number inside test of ``geometry.sdf.contains``.

The paper convention's IoU (the original ``utils.py``) is measured on the original's strata:
the "sdfnet-code" layout of :mod:`shapegen_data.geometry.sampling` (32,768 nodes of the 256^3
grid over the cube of side 1.2, drawn by bins of the signed distance to the watertight mesh),
inside where the signed distance is <= 0 (the original's <= 0.003 on its unshifted values).
:func:`object_strata` reads them from a dataset built with ``--sdf-layout sdfnet-code`` and
otherwise draws them once per object from the stored watertight mesh and caches them beside
the dataset, in ``OUT/eval_cache/sdfnet-code/<uid>.npz``.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from ..geometry.distance import MeshDistance, weld_by_position
from ..geometry.sampling import (CUBE_HALF, FAR_BAND, NEAR_BAND, PAPER_FRACTIONS,
                                 SDFNET_POINTS, sample_sdf_sdfnet_code)
from ..geometry.sdf import contains
from ..geometry.surface import sample_surface
from ..seeding import rng_for

#: (fraction of the points, largest offset from the surface or None for uniform in the cube).
#: The training layout of geometry/sampling.py (defined there once): 50 % within NEAR_BAND,
#: 30 % more within FAR_BAND, 20 % uniform in the cube.
NEAR_SURFACE_LAYOUT: tuple[tuple[float, float | None], ...] = (
    (PAPER_FRACTIONS[0], NEAR_BAND), (PAPER_FRACTIONS[1], FAR_BAND), (PAPER_FRACTIONS[2], None))

PAPER_CUBE_SIDE = 2 * CUBE_HALF  # the paper's cube of side 1.2 (geometry/sampling.py)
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
    f = weld_by_position(v, f)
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


STRATA_CACHE = Path("eval_cache") / "sdfnet-code"


def original_strata(vertices: np.ndarray, faces: np.ndarray, rng: np.random.Generator,
                    n: int = SDFNET_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """The original's IoU points of a watertight mesh (V, 3), (F, 3): ``n`` nodes of the
    256^3 grid over the cube of side 1.2 drawn by signed-distance bins ("sdfnet-code") ->
    (points (n, 3) float32, signed distances (n,) float32, negative inside)."""
    sdf = MeshDistance(np.asarray(vertices, np.float64), np.asarray(faces, np.int64))
    p, v, _ = sample_sdf_sdfnet_code(sdf, int(n), rng)
    return p, v


def _mesh_key(vertices: np.ndarray, faces: np.ndarray) -> str:
    h = hashlib.sha256(np.ascontiguousarray(vertices, np.float32).tobytes())
    h.update(np.ascontiguousarray(faces, np.int32).tobytes())
    return h.hexdigest()


def object_strata(geometry, uid: str, root: str | Path | None = None, seed: int = 0
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The original's IoU points of a dataset object, in its normalized frame ->
    (points (n, 3) float32, signed distances (n,) float32).

    ``geometry``: the object's geometry dict (``open_dataset(OUT).geometry(uid)``). Its stored
    SDF samples when the dataset was built with the "sdfnet-code" layout (all of them);
    otherwise drawn from its watertight mesh with ``rng_for(seed, uid, "eval", "strata")``
    and cached in ``root/eval_cache/sdfnet-code/<uid>.npz`` (``root`` None: not cached; a
    cache whose mesh differs, or an unwritable folder, is recomputed / skipped).
    """
    attrs = geometry.get("attrs", {}) or {}
    if attrs.get("sdf_layout") == "sdfnet-code" and "sdf_points" in geometry:
        return (np.asarray(geometry["sdf_points"], np.float32),
                np.asarray(geometry["sdf_values"], np.float32))
    v, f = geometry["mesh_vertices"], geometry["mesh_faces"]
    key = _mesh_key(v, f)
    path = None if root is None else Path(root) / STRATA_CACHE / f"{uid}.npz"
    if path is not None and path.is_file():
        try:
            with np.load(path) as z:
                if str(z["mesh_key"]) == key and int(z["seed"]) == int(seed):
                    return z["points"], z["values"]
        except (OSError, KeyError, ValueError):
            pass  # an unreadable cache file is recomputed
    p, val = original_strata(v, f, rng_for(seed, uid, "eval", "strata"))
    if path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.stem}.{os.getpid()}.npz")
            np.savez(tmp, points=p, values=val, mesh_key=key, seed=int(seed))
            os.replace(tmp, path)
        except OSError:
            pass  # a read-only dataset: no cache
    return p, val


def iou_from_values(pred_inside: np.ndarray, gt_values: np.ndarray, iso: float = 0.0
                    ) -> float:
    """The original's IoU on a set of samples: predicted inside (K,) bool against the
    samples' signed distances (K,) <= ``iso``; 0 when the union is empty (as the original)."""
    a = np.asarray(pred_inside, dtype=bool).reshape(-1)
    b = np.asarray(gt_values).reshape(-1) <= iso
    if a.shape != b.shape:
        raise ValueError(f"inside tests differ in length: {a.shape} vs {b.shape}")
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else 0.0


__all__ = ["STRATA_CACHE", "original_strata", "object_strata", "iou_from_values",
           "NEAR_SURFACE_LAYOUT", "PAPER_CUBE_SIDE", "OCCNET_CUBE_SIDE", "sample_uniform_cube",
           "sample_near_surface", "is_watertight", "has_surface", "occupancy"]
