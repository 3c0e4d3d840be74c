"""A closed, outward-oriented 2-manifold that follows the outer surface of a polygon soup.

The watertight surface is the boundary of the region reachable from outside at distance
greater than ``offset`` from the soup (the ``offset`` level set of the unsigned distance, as the
original SDFNet/DISN pipeline, minus the inner shells): inner faces and closed interiors
vanish, open sheets become thin closed shells, gaps narrower than about twice the offset close.

Cost follows surface area, not volume: exact distances are evaluated only at grid nodes within
a narrow band of the soup, found from a dense lattice of points on its triangles; the rest of
the grid is only a boolean flood fill over the band's bounding box.

All coordinates are in the normalized object frame (normalize.py). The grid covers the cube
[-GRID_HALF, GRID_HALF]^3 (side 1.2, as the original's 256^3 grid) with ``resolution`` cells
per side, so the node spacing is h = 1.2 / resolution (0.0047 at 256). A sheet survives only
if grid nodes on it lie within the offset (any plane has a node within h / 2), so the offset
used is ``effective_offset(offset, resolution)`` = max(offset, 0.6 h): the configured 0.003 at
resolution >= 240, thicker shells on coarser grids (0.0056 at 128), never sheets with holes.
"""

from __future__ import annotations

import numpy as np
import scipy.ndimage as ndi
from skimage.measure import marching_cubes

from .distance import MeshDistance
from .sampling import CUBE_HALF

#: Half side of the grid cube (normalized units): the paper's cube of side 1.2, defined once
#: in sampling.py (the original's 256^3 grid and its uniform samples share it).
GRID_HALF = CUBE_HALF
MIN_OFFSET_CELLS = 0.6  # offset >= 0.6 h: every sheet has grid nodes within the offset


class WatertightError(ValueError):
    """No closed surface can be extracted (the message says why)."""


def grid_spacing(resolution: int) -> float:
    """Node spacing h of the grid over [-GRID_HALF, GRID_HALF]^3 with ``resolution`` cells."""
    return 2 * GRID_HALF / resolution


def effective_offset(offset: float, resolution: int) -> float:
    """The offset the grid can resolve: max(offset, 0.6 h)."""
    return max(float(offset), MIN_OFFSET_CELLS * grid_spacing(resolution))


def surface_lattice(vertices: np.ndarray, faces: np.ndarray, spacing: float) -> np.ndarray:
    """Points on every triangle such that each point of the triangle lies within ``spacing``.

    vertices (V, 3), faces (F, 3) -> (P, 3) float64, P about area / spacing^2 + 3 F. Each
    triangle is swept in rows from the vertex opposite its shortest edge; rows and the points
    on a row are at most ``spacing`` apart, so slivers cost their length, not length squared.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    tri = v[f]
    lengths = np.stack([np.linalg.norm(tri[:, (k + 2) % 3] - tri[:, (k + 1) % 3], axis=1)
                        for k in range(3)], axis=1)  # length of the edge opposite vertex k
    apex = np.argmin(lengths, axis=1)  # sweep from the vertex opposite the shortest edge
    rows = np.arange(len(f))
    a = tri[rows, apex]
    b = tri[rows, (apex + 1) % 3]
    c = tri[rows, (apex + 2) % 3]
    long_side = np.maximum(np.linalg.norm(b - a, axis=1), np.linalg.norm(c - a, axis=1))
    short_side = np.linalg.norm(c - b, axis=1)
    ns = np.maximum(1, np.ceil(long_side / spacing)).astype(np.int64)

    row_face = np.repeat(np.arange(len(f)), ns + 1)
    row_start = np.repeat(np.cumsum(ns + 1) - (ns + 1), ns + 1)
    s = (np.arange(len(row_face)) - row_start) / ns[row_face]
    nt = np.maximum(1, np.ceil(s * short_side[row_face] / spacing)).astype(np.int64)

    pt_row = np.repeat(np.arange(len(row_face)), nt + 1)
    pt_start = np.repeat(np.cumsum(nt + 1) - (nt + 1), nt + 1)
    t = (np.arange(len(pt_row)) - pt_start) / nt[pt_row]
    fi = row_face[pt_row]
    sr = s[pt_row][:, None]
    return a[fi] + sr * (b[fi] - a[fi]) + (sr * t[:, None]) * (c[fi] - b[fi])


def _dilate_box(mask: np.ndarray, m: int) -> np.ndarray:
    """Chebyshev dilation of a boolean volume by m nodes (separable, so cheap)."""
    out = mask
    for axis in range(3):
        out = ndi.maximum_filter1d(out.view(np.uint8), size=2 * m + 1, axis=axis,
                                   mode="constant").view(bool)
    return out


def outside_neighbours(inside: np.ndarray, cand: np.ndarray, inside_idx: np.ndarray
                       ) -> np.ndarray:
    """The 6-neighbours of the ``inside`` nodes that are not in ``cand`` (boolean volumes of
    one shape; inside_idx: np.flatnonzero(inside)) -> boolean volume: what
    ``binary_dilation(inside) & ~cand`` gives, from the inside nodes' flat indices instead of
    a pass over the whole box (the offset surface's box keeps free layers all round its
    band); an inside node on the box's faces falls back to the dilation."""
    shape = inside.shape
    ijk = np.unravel_index(inside_idx, shape)
    if len(inside_idx) == 0 or not all(int(c.min()) > 0 and int(c.max()) < n - 1
                                       for c, n in zip(ijk, shape)):
        ring = ndi.binary_dilation(inside, structure=ndi.generate_binary_structure(3, 1))
        return ring & ~cand
    ring = np.zeros(shape, dtype=bool)
    ring_flat, cand_flat = ring.reshape(-1), np.ascontiguousarray(cand).reshape(-1)
    for step in (shape[1] * shape[2], shape[2], 1):
        for nb in (inside_idx - step, inside_idx + step):
            ring_flat[nb[~cand_flat[nb]]] = True
    return ring


def offset_surface(vertices: np.ndarray, faces: np.ndarray, offset: float, resolution: int,
                   *, stats: dict | None = None, distance: MeshDistance | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The outer ``offset`` level set of the unsigned distance to a soup, by marching cubes.

    ``offset`` is used as given (callers pass effective_offset(...)). vertices (V, 3) float, faces (F, 3) int in the normalized frame (inside the unit cube) ->
    (vertices (V', 3) float64, faces (F', 3) int64), outward-oriented (positive volume), not
    yet validated. ``stats`` (optional dict) receives band and grid sizes; ``distance``: the
    soup's MeshDistance when the caller has one (else one is built here). Raises
    WatertightError when no grid node lies within the offset.
    """

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    h = grid_spacing(resolution)
    origin = -GRID_HALF

    # 1. Lattice on the soup: every surface point lies within `spacing` of a lattice point.
    #    A node within `offset` of the surface is then within offset + spacing of a lattice
    #    point, hence within m nodes (Chebyshev) of the lattice point's nearest node, as long
    #    as offset + spacing + h / 2 < (m + 1) h; take the widest spacing that keeps m least.
    m = max(1, int(np.ceil(offset / h)))
    spacing = 0.95 * ((m + 0.5) * h - offset)
    lattice = surface_lattice(v, f, spacing)
    node = np.rint((lattice - origin) / h).astype(np.int64)
    np.clip(node, 0, resolution, out=node)

    # 2. Candidate nodes: the box dilation of the lattice's nodes by m.
    pad = m + 2  # keep free layers all round the band, for the flood fill
    lo = np.maximum(node.min(axis=0) - pad, 0)
    hi = np.minimum(node.max(axis=0) + pad, resolution)
    shape = tuple(int(x) for x in hi - lo + 1)
    seed = np.zeros(shape, dtype=bool)
    local = node - lo
    seed[local[:, 0], local[:, 1], local[:, 2]] = True
    n_lattice = len(lattice)
    del lattice, node, local
    cand = _dilate_box(seed, m)
    del seed

    if distance is not None and (distance.vertices.shape != v.shape
                                 or distance.faces.shape != f.shape):
        raise ValueError("offset_surface: the MeshDistance given is of another mesh")
    dist = MeshDistance(v, f) if distance is None else distance

    def evaluate(mask, radius):
        # The BVH's distance (float32 with fcpw, error ~1e-5) is ample for the level set.
        # The nodes come in raster order, which the BVH walks as fast as a Morton sort.
        idx = np.flatnonzero(mask)
        ijk = np.stack(np.unravel_index(idx, shape), axis=1)
        return idx, dist.approx_unsigned(origin + (ijk + lo) * h, radius, coherent=True)

    # Distances up to offset + h: the inside nodes and the outside ends of their crossing
    # edges (6-neighbours, within offset + h of the surface) get exact values in one pass.
    udf = np.full(shape, np.inf, dtype=np.float32)
    radius = offset + 1.01 * h
    idx_a, d_a = evaluate(cand, radius)
    udf.flat[idx_a] = d_a
    inside = udf <= offset
    if not inside.any():
        raise WatertightError(f"no grid node within {offset:g} of the surface")
    # 3. Crossing-edge ends outside the candidate box (rare: the box holds most of them).
    #    Every inside node is a candidate (the rest of udf is inf): its flat indices are
    #    those of idx_a where inside.
    ring = outside_neighbours(inside, cand, idx_a[inside.reshape(-1)[idx_a]])
    idx_b, d_b = evaluate(ring, radius)
    udf.flat[idx_b] = d_b
    n_eval = len(idx_a) + len(idx_b)
    del cand, ring

    # 4. Flood fill the free space (distance > offset) from the box boundary.
    free = ~inside
    labels, _ = ndi.label(free)  # 6-connectivity
    outside_label = labels[0, 0, 0]
    outside = labels == outside_label
    del labels

    # 5. Field for marching cubes: negative inside the solid, zero on the offset surface.
    field = udf - np.float32(offset)
    np.minimum(field, np.float32(h), out=field)  # unevaluated far nodes: a placeholder > 0
    field[~outside & free] = -np.float32(h)  # enclosed free space is solid
    # A node exactly on the level set would give zero-length edges: push it inside.
    field[field == 0] = -np.float32(1e-6 * h)
    del udf, free, outside

    mv, mf, _, _ = marching_cubes(field, level=0.0, spacing=(h, h, h),
                                  allow_degenerate=False, method="lewiner")
    mv = mv.astype(np.float64) + (origin + lo * h)
    mf = mf.astype(np.int64)
    # Orientation: make the enclosed volume positive (outward normals).
    tri = mv[mf]
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    if volume < 0:
        mf = mf[:, ::-1].copy()
    if stats is not None:
        stats.update(grid_spacing=float(h), band_nodes=int(n_eval), lattice_points=int(n_lattice),
                     grid_box_nodes=int(np.prod(shape)), mc_faces=int(len(mf)))
    return mv, mf


def merge_by_position(vertices: np.ndarray, faces: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Watertight method "none": the source as it is, with vertices that share a position
    made one (OBJ splits them at UV and normal seams) and collapsed faces dropped."""
    uniq, inverse = np.unique(np.asarray(vertices, dtype=np.float64), axis=0,
                              return_inverse=True)
    f = inverse.reshape(-1)[np.asarray(faces, dtype=np.int64)]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])
    return uniq, f[keep]


def alpha_wrap(vertices: np.ndarray, faces: np.ndarray, offset: float, resolution: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """Watertight method "alpha_wrap": pymeshlab's alpha wrap (CGAL 3D Alpha Wrapping) at
    ``offset``, alpha about two grid cells -> (vertices (V, 3) f64, faces (F, 3) int64)."""
    # pymeshlab costs 0.9 s to import and only this option uses it: imported when used.
    import pymeshlab  # noqa: PLC0415

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.asarray(vertices, dtype=np.float64),
                               np.asarray(faces, dtype=np.int32)))
    alpha = 2 * grid_spacing(resolution)
    ms.generate_alpha_wrap(alpha=pymeshlab.PureValue(alpha), offset=pymeshlab.PureValue(offset))
    m = ms.current_mesh()
    return np.asarray(m.vertex_matrix(), dtype=np.float64), np.asarray(m.face_matrix(),
                                                                        dtype=np.int64)


__all__ = ["GRID_HALF", "WatertightError", "grid_spacing", "effective_offset",
           "surface_lattice", "outside_neighbours", "offset_surface", "merge_by_position",
           "alpha_wrap"]
