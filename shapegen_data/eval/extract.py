"""Surfaces from implicit functions: the evaluation grid, dense or coarse-to-fine sampling,
marching cubes (numpy only; the function is any callable on points, a network or an exact SDF).

The grid is the original's (SDFNet ``config.py`` ``box_size``, ``utils.generate_mesh_sdf``):
``resolution`` cells, ``resolution + 1`` points a side, over the axis-aligned cube of side
BOX = 1.7 centred on the origin, large enough for a normalized object (corners up to 0.87
from the centre) turned into a viewer-centred frame.

Dense (the default for SDF, as the original's ``generate_mesh_sdf``): the function at every
node. Coarse to fine (an option): the function is sampled on a grid of ``resolution / 2^k``
cells (at least ``coarse`` cells), then k times the grid is halved in spacing and the
function is evaluated only at the new points of the cells chosen by a refinement rule;
elsewhere values are linear interpolations of the coarser grid. Two rules, chosen by what the
values are, never by where they come from (a network and the oracle take the same path):

- ``rule="lipschitz"`` (SDF): refine every cell some corner of which lies within
  ``lipschitz * sqrt(3) * h`` of the level (h the cell's side). If the function is
  ``lipschitz``-Lipschitz (an exact signed distance is 1-Lipschitz), a cell that the level set
  crosses has every corner within that bound, so every crossed cell is refined, and the
  mesh is the dense grid's exactly, however thin the part (see :func:`sample_grid`).
- ``rule="straddle"`` (occupancy, the original's MISE): refine cells whose corner values
  straddle the level, dilated by one cell; a part thinner than a coarse cell that no coarse
  node sees is lost.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from scipy.ndimage import binary_dilation
from skimage.measure import marching_cubes

#: The original's evaluation box side and grid (64 cells, 65 points a side).
BOX = 1.7
RESOLUTION = 64
#: The coarsest grid of the original's MISE (occupancy; cells a side).
COARSE = 16
#: Refinement rules of the coarse-to-fine sampling (see the module docstring).
RULES = ("lipschitz", "straddle")


def grid_axis(resolution: int, box: float = BOX) -> np.ndarray:
    """(resolution + 1,) float32 point coordinates of a grid of ``resolution`` cells."""
    return np.linspace(-box / 2, box / 2, int(resolution) + 1, dtype=np.float32)


def grid_points(resolution: int, box: float = BOX) -> tuple[np.ndarray, np.ndarray]:
    """Axis samples (R + 1,) and the grid's points ((R + 1)^3, 3) float32, x slowest
    (volume[i, j, k] sits at (axis[i], axis[j], axis[k]))."""
    axis = grid_axis(resolution, box)
    return axis, _points_of(axis)


def _points_of(axis: np.ndarray) -> np.ndarray:
    x, y, z = np.meshgrid(axis, axis, axis, indexing="ij")
    return np.stack([x, y, z], -1).reshape(-1, 3)


def _corners(vol: np.ndarray) -> list[np.ndarray]:
    """The 8 corner values of every cell of a (n+1)^3 volume, each (n, n, n)."""
    n = vol.shape[0] - 1
    return [vol[i:i + n, j:j + n, k:k + n] for i in (0, 1) for j in (0, 1) for k in (0, 1)]


def active_cells(vol: np.ndarray, level: float, spacing: float, rule: str = "lipschitz",
                 lipschitz: float = 1.0) -> np.ndarray:
    """(n, n, n) bool: the cells of a (n+1)^3 volume (cells of side ``spacing``) to refine.

    ``rule="straddle"``: corner values on both sides of ``level`` (MISE). ``"lipschitz"``:
    that, or some corner within ``lipschitz * sqrt(3) * spacing`` of the level; a
    ``lipschitz``-Lipschitz function's level set meets no other cell (every point of a cell
    is within its diagonal, sqrt(3) * spacing, of every corner).
    """
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, not {rule!r}")
    c = _corners(vol)
    out = (np.minimum.reduce(c) <= level) & (np.maximum.reduce(c) >= level)
    if rule == "lipschitz":
        bound = float(lipschitz) * float(spacing) * np.sqrt(3.0)
        out |= np.minimum.reduce([np.abs(x - level) for x in c]) <= bound
    return out


def _upsample(vol: np.ndarray) -> np.ndarray:
    """(n+1)^3 -> (2n+1)^3 by linear interpolation along each axis."""
    for ax in range(3):
        shape = list(vol.shape)
        shape[ax] = 2 * shape[ax] - 1
        out = np.empty(shape, dtype=vol.dtype)
        even = [slice(None)] * 3
        odd = [slice(None)] * 3
        even[ax] = slice(0, None, 2)
        odd[ax] = slice(1, None, 2)
        a = [slice(None)] * 3
        b = [slice(None)] * 3
        a[ax] = slice(0, -1)
        b[ax] = slice(1, None)
        out[tuple(even)] = vol
        out[tuple(odd)] = 0.5 * (vol[tuple(a)] + vol[tuple(b)])
        vol = out
    return vol


def _cell_points(cells: np.ndarray) -> np.ndarray:
    """(n, n, n) bool cells -> (n+1)^3 bool: the points that are a corner of such a cell."""
    n = cells.shape[0]
    out = np.zeros((n + 1,) * 3, dtype=bool)
    for i in (0, 1):
        for j in (0, 1):
            for k in (0, 1):
                out[i:i + n, j:j + n, k:k + n] |= cells
    return out


def levels_of(resolution: int, coarse: int = COARSE) -> tuple[int, int]:
    """(starting cells, halvings): resolution = start * 2^halvings, start >= coarse (or the
    resolution itself when it is odd or small)."""
    start, k = int(resolution), 0
    while start % 2 == 0 and start // 2 >= coarse:
        start //= 2
        k += 1
    return start, k


def sample_grid(fn: Callable[[np.ndarray], np.ndarray], resolution: int = RESOLUTION,
                box: float = BOX, *, level: float = 0.0, coarse: int | None = None,
                rule: str = "lipschitz", lipschitz: float = 1.0, sdf: bool | None = None
                ) -> tuple[np.ndarray, np.ndarray, int]:
    """The function on the grid of ``resolution`` cells over the cube of side ``box``.

    fn: (N, 3) float32 points -> (N,) values (called once per level with the points still
    needed; it batches them to its device itself). ``coarse`` None or 0: every node
    evaluated (dense, the original's SDF extraction). ``coarse`` N > 0: from a grid of at
    least N cells (:func:`levels_of`), refined by ``rule`` (the module docstring);
    ``lipschitz`` is the slope bound of the "lipschitz" rule. ``sdf`` (older callers): True
    for the "lipschitz" rule, False for "straddle".

    What is guaranteed: with ``rule="lipschitz"`` and a function that is
    ``lipschitz``-Lipschitz (an exact signed distance, the oracle, with 1), every node of a
    cell the level set crosses is evaluated and every other node has the sign of the dense
    value, so marching cubes gives the dense grid's mesh exactly, thin parts included. A
    network trained to a signed distance is close to 1-Lipschitz where it fits its data but
    is not bound to it: a dip to the level steeper than ``lipschitz`` inside a cell whose
    corners all lie beyond the bound is missed (the dense grid, the default, misses nothing
    at its nodes). With ``"straddle"`` only parts seen by a coarse node survive.

    Returns (axis (R+1,) float32, volume (R+1)^3 float32, number of points evaluated).
    """
    if sdf is not None:
        rule = "lipschitz" if sdf else "straddle"
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, not {rule!r}")
    resolution = int(resolution)
    final = grid_axis(resolution, box)
    if not coarse:
        vol = np.asarray(fn(_points_of(final)), dtype=np.float32)
        return final, vol.reshape((resolution + 1,) * 3), vol.size
    start, k = levels_of(resolution, int(coarse))
    # every level's nodes are nodes of the final grid, at the same float32 coordinates, so
    # a value evaluated at any level is the dense grid's value there
    axis = final[::2 ** k]
    vol = np.asarray(fn(_points_of(axis)), dtype=np.float32).reshape((start + 1,) * 3)
    known = np.ones(vol.shape, dtype=bool)
    n_eval = vol.size
    cells = start
    for _ in range(k):
        act = active_cells(vol, level, box / cells, rule, lipschitz)
        if rule == "straddle":  # MISE's one-cell margin
            act = binary_dilation(act, structure=np.ones((3, 3, 3), bool))
        vol = _upsample(vol)
        was = known
        known = np.zeros(vol.shape, dtype=bool)
        known[::2, ::2, ::2] = was
        cells *= 2
        fine = np.repeat(np.repeat(np.repeat(act, 2, 0), 2, 1), 2, 2)
        need = _cell_points(fine) & ~known
        idx = np.nonzero(need)
        if len(idx[0]):
            axis = final[::resolution // cells]
            p = np.stack([axis[idx[0]], axis[idx[1]], axis[idx[2]]], -1)
            vol[idx] = np.asarray(fn(p), dtype=np.float32).reshape(-1)
            known[idx] = True
            n_eval += len(idx[0])
    return final, vol, n_eval


def extract_mesh(volume: np.ndarray, axis: np.ndarray, level: float, inside_low: bool
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes of a (R, R, R) volume sampled at ``axis`` per dimension at ``level`` ->
    vertices (V, 3) float32 and faces (F, 3) int32, wound outward (empty when the level is
    not crossed). ``inside_low``: True for SDF (inside below the level), False for occupancy.
    The volume is padded with outside values so surfaces reaching the box still close."""
    fill = np.float32(level + 1.0) if inside_low else np.float32(level - 1.0)
    vol = np.pad(volume.astype(np.float32), 1, constant_values=fill)
    if not (vol.min() < level < vol.max()):
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32)
    step = float(axis[1] - axis[0])
    verts, faces, _, _ = marching_cubes(vol, level=level, spacing=(step, step, step),
                                        gradient_direction="descent" if inside_low
                                        else "ascent")
    verts = verts + (axis[0] - step)
    return verts.astype(np.float32), faces.astype(np.int32)


__all__ = ["BOX", "RESOLUTION", "COARSE", "RULES", "grid_axis", "grid_points", "active_cells",
           "levels_of", "sample_grid", "extract_mesh"]
