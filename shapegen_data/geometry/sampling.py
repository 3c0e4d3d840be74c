"""SDF samples and IoU points, with exact signed distances to the watertight mesh.

All positions are in the normalized object frame, float32 as stored; every value is the exact
(float64, error ~1e-7) signed distance of the stored float32 position to the stored mesh,
negative inside, then rounded to float32.

Layouts:
- "paper": 50 % with |sdf| < 0.03, 30 % with 0.03 <= |sdf| < 0.1, 20 % uniform in the cube
  [-0.6, 0.6]^3. Near points are surface samples moved along the outward or inward normal
  (even odds) by a distance uniform in [0, 0.03) (always |sdf| < 0.03) or [0.03, 0.1) (kept
  when 0.03 <= |sdf| < 0.1), so |sdf| is about uniform in each band; counts are exact.
- "sdfnet-code": the original code's scheme: the nodes of a 256^3 grid over the cube of side
  1.2, binned by the signed distance to the watertight mesh (the original's sdf - 0.003) into
  SDFNET_BINS with SDFNET_FRACTIONS, drawn uniformly without replacement inside each bin,
  shortfalls rolled into the next bin. Bins are found by interval bounds on octree blocks
  (sdf is 1-Lipschitz), so only nodes near a bin edge are evaluated one by one.

Both layouts return their rows in one uniformly random order (:func:`shuffle_rows`, the last
draw of the object's "sdf" stream), so any n consecutive stored rows, taken at a uniform
offset, are a uniform random n-subset: a reader draws a training sample's points with one
short contiguous read instead of reading all N (``Dataset.sdf``). ``sample_sdf``'s info says
so with ``sdf_order = "shuffled"``, which the geometry stage stores as a group attribute.
"""

from __future__ import annotations

import numpy as np

from .distance import MeshDistance
from .surface import sample_surface

CUBE_HALF = 0.6  # half side of the cube of uniform samples (side 1.2)
NEAR_BAND = 0.03
FAR_BAND = 0.1
PAPER_FRACTIONS = (0.5, 0.3, 0.2)  # |sdf| < 0.03, 0.03 <= |sdf| < 0.1, uniform
#: The geometry group attribute recording the stored order of the SDF samples, and its value
#: for rows in uniformly random order. Groups without it (none are known to differ, but
#: nothing promised it) are read as if in any order: a reader then draws from all rows.
SDF_ORDER_ATTR = "sdf_order"
SDF_ORDER_SHUFFLED = "shuffled"

SDFNET_GRID_NODES = 256
SDFNET_POINTS = 32_768
SDFNET_BINS = (-1.1, -0.1, -0.03, 0.0, 0.03, 0.1, 1.1)  # [lo, hi) except the last, [0.1, 1.1]
SDFNET_FRACTIONS = (0.10, 0.15, 0.25, 0.25, 0.15, 0.10)


def split_counts(n: int, fractions) -> list[int]:
    """n split by fractions into integers that sum to n (largest remainders last-first)."""
    raw = np.asarray(fractions, dtype=np.float64) * n
    counts = np.floor(raw).astype(np.int64)
    short = n - int(counts.sum())
    order = np.argsort(-(raw - counts), kind="stable")
    counts[order[:short]] += 1
    return [int(c) for c in counts]


def shuffle_rows(rng: np.random.Generator, points: np.ndarray, values: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(points, values) with their rows in one uniformly random order (rng.permutation):
    the stored order of SDF samples (SDF_ORDER_SHUFFLED), pairs kept together."""
    order = rng.permutation(len(points))
    return points[order], values[order]


def _draw_surface(sdf: MeshDistance, vertices: np.ndarray, faces: np.ndarray, k: int,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """sample_surface(vertices, faces, k, rng), from sdf's kept sampler when they are sdf's
    own mesh (the same draws)."""
    if vertices is sdf.vertices and faces is sdf.faces:
        return sdf.sample_surface(k, rng)
    return sample_surface(vertices, faces, k, rng)


def _f32_signed(sdf: MeshDistance, points: np.ndarray, max_distance: float = np.inf
                ) -> tuple[np.ndarray, np.ndarray]:
    """(points rounded to float32, their exact signed distances float64; +inf beyond
    max_distance)."""
    p32 = np.asarray(points, dtype=np.float32)
    return p32, sdf.signed(p32.astype(np.float64), max_distance)


def sample_band(sdf: MeshDistance, vertices: np.ndarray, faces: np.ndarray, n: int,
                lo: float, hi: float, rng: np.random.Generator, *, max_rounds: int = 64
                ) -> tuple[np.ndarray, np.ndarray]:
    """n points with lo <= |sdf| < hi: surface samples moved along +-normal by a distance in
    [lo, hi), kept by their exact |sdf|. -> (points (n, 3) f32, values (n,) f64).

    Raises RuntimeError if max_rounds of candidates do not fill the band (it cannot happen
    for a closed mesh inside the unit cube and hi <= 0.1).
    """
    got_p, got_v, have = [], [], 0
    batch = n if lo == 0 else int(1.3 * n) + 16
    for _ in range(max_rounds):
        if have >= n:
            break
        k = max(batch, 256)
        base, normal = _draw_surface(sdf, vertices, faces, k, rng)
        r = (lo + (hi - lo) * rng.random(k)) * np.where(rng.random(k) < 0.5, -1.0, 1.0)
        # only |sdf| < hi is kept: the BVH may stop looking a little beyond hi (the margin
        # covers its float32 radius); the values kept are those of an unbounded query
        p32, val = _f32_signed(sdf, base + r[:, None] * normal, hi * (1 + 1e-3) + 1e-6)
        keep = (np.abs(val) >= lo) & (np.abs(val) < hi)
        got_p.append(p32[keep])
        got_v.append(val[keep])
        have += int(keep.sum())
        rate = max(keep.mean(), 0.05)
        batch = int((n - have) / rate * 1.2) + 16
    if have < n:
        raise RuntimeError(f"could not fill the band {lo} <= |sdf| < {hi}")
    return np.concatenate(got_p)[:n], np.concatenate(got_v)[:n]


def sample_uniform(sdf: MeshDistance, n: int, rng: np.random.Generator
                   ) -> tuple[np.ndarray, np.ndarray]:
    """n points uniform in [-0.6, 0.6]^3 -> (points (n, 3) f32, values (n,) f64)."""
    return _f32_signed(sdf, rng.uniform(-CUBE_HALF, CUBE_HALF, size=(n, 3)))


def sample_sdf_paper(sdf: MeshDistance, vertices: np.ndarray, faces: np.ndarray, n: int,
                     rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The paper's layout, shuffled -> (points (n, 3) float32, values (n,) float32)."""
    n_near, n_mid, n_uni = split_counts(n, PAPER_FRACTIONS)
    parts = [sample_band(sdf, vertices, faces, n_near, 0.0, NEAR_BAND, rng),
             sample_band(sdf, vertices, faces, n_mid, NEAR_BAND, FAR_BAND, rng),
             sample_uniform(sdf, n_uni, rng)]
    p = np.concatenate([x[0] for x in parts])
    v = np.concatenate([x[1] for x in parts])
    p, v = shuffle_rows(rng, p, v)
    return p, v.astype(np.float32)


def _bin_of(values: np.ndarray) -> np.ndarray:
    edges = np.asarray(SDFNET_BINS)
    b = np.searchsorted(edges, values, side="right") - 1
    return np.clip(b, 0, len(SDFNET_FRACTIONS) - 1)  # the last bin is closed at 1.1


def grid_bin_blocks(sdf: MeshDistance, nodes: int = SDFNET_GRID_NODES, half: float = CUBE_HALF,
                    top: int = 32) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Partition the nodes**3 grid over [-half, half]^3 into cubic blocks that each lie in one
    SDFNET bin. -> (origins (B, 3) int64 node index, sizes (B,) int64 nodes per side,
    bins (B,) int64). nodes must be a multiple of top, top a power of two."""
    spacing = 2 * half / (nodes - 1)
    k = nodes // top
    g = np.stack(np.meshgrid(*[np.arange(k)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    origins, size = g * top, top
    out_o, out_s, out_b = [], [], []
    while len(origins):
        centre = -half + (origins + (size - 1) / 2.0) * spacing
        val = sdf.signed(centre)
        rho = spacing * (size - 1) * np.sqrt(3) / 2
        b_lo, b_hi = _bin_of(val - rho), _bin_of(val + rho)
        done = b_lo == b_hi
        out_o.append(origins[done])
        out_s.append(np.full(int(done.sum()), size, dtype=np.int64))
        out_b.append(b_lo[done])
        if size == 1:
            break
        size //= 2
        rest = origins[~done]
        offs = np.stack(np.meshgrid(*[np.arange(2)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
        origins = (rest[:, None, :] + offs[None] * size).reshape(-1, 3)
    return np.concatenate(out_o), np.concatenate(out_s), np.concatenate(out_b)


def sample_sdf_sdfnet_code(sdf: MeshDistance, n: int, rng: np.random.Generator,
                           nodes: int = SDFNET_GRID_NODES
                           ) -> tuple[np.ndarray, np.ndarray, dict]:
    """The original code's grid-node bins, shuffled -> (points (n', 3) f32, values (n',) f32,
    info with the node count of each bin). n' = n unless the grid has fewer than n nodes."""
    origins, sizes, bins = grid_bin_blocks(sdf, nodes)
    cells = sizes ** 3
    nbins = len(SDFNET_FRACTIONS)
    counts = np.array([int(cells[bins == b].sum()) for b in range(nbins)])
    quota = split_counts(n, SDFNET_FRACTIONS)
    take, carry = [], 0
    for b in range(nbins):  # shortfalls roll into the next bin
        want = quota[b] + carry
        t = min(want, int(counts[b]))
        take.append(t)
        carry = want - t
    for b in range(nbins):  # a shortfall of the last bin goes to the first bins with room
        extra = min(carry, int(counts[b]) - take[b])
        take[b] += extra
        carry -= extra
    spacing = 2 * CUBE_HALF / (nodes - 1)
    idx = []
    for b in range(nbins):
        if take[b] == 0:
            continue
        sel = np.flatnonzero(bins == b)
        cum = np.cumsum(cells[sel])
        ranks = np.sort(rng.choice(int(cum[-1]), size=take[b], replace=False))
        blk = np.searchsorted(cum, ranks, side="right")
        within = ranks - (cum[blk] - cells[sel][blk])
        s = sizes[sel][blk]
        off = np.stack([within // (s * s), (within // s) % s, within % s], axis=1)
        idx.append(origins[sel][blk] + off)
    ijk = np.concatenate(idx)
    p32, val = _f32_signed(sdf, -CUBE_HALF + ijk * spacing)
    p32, val = shuffle_rows(rng, p32, val)
    info = {f"sdfnet_bin{b}_nodes": int(counts[b]) for b in range(nbins)}
    return p32, val.astype(np.float32), info


def sample_sdf(layout: str, sdf: MeshDistance, vertices: np.ndarray, faces: np.ndarray, n: int,
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, dict]:
    """SDF samples in the given layout ("paper" or "sdfnet-code") -> (points (n, 3) f32,
    values (n,) f32, info), rows in uniformly random order; info (stored as group
    attributes) has ``sdf_order = "shuffled"`` and the layout's own entries."""
    order = {SDF_ORDER_ATTR: SDF_ORDER_SHUFFLED}
    if layout == "paper":
        p, v = sample_sdf_paper(sdf, vertices, faces, n, rng)
        return p, v, order
    if layout == "sdfnet-code":
        p, v, info = sample_sdf_sdfnet_code(sdf, n, rng)
        return p, v, {**info, **order}
    raise ValueError(f"unknown sdf layout {layout!r}")


def sample_iou_points(layout: str, sdf: MeshDistance, vertices: np.ndarray, faces: np.ndarray,
                      n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Half uniform in the cube of side 1.2, half near the surface in the training layout.
    -> (points (n, 3) float32, occupancy (n,) bool: inside the watertight mesh)."""
    n_uni = n // 2
    # uniform points need only their sign: the winding number (sdf.inside), not a distance
    pu = _uniform_cube(n_uni, rng)
    if layout == "paper":  # sample_sdf_paper's draws, its uniform part by sign alone
        n_near, n_mid, n_u2 = split_counts(n - n_uni, PAPER_FRACTIONS)
        bands = [sample_band(sdf, vertices, faces, n_near, 0.0, NEAR_BAND, rng),
                 sample_band(sdf, vertices, faces, n_mid, NEAR_BAND, FAR_BAND, rng)]
        pu2 = _uniform_cube(n_u2, rng)
        # one winding-number call for both uniform sets: its set-up (about 0.15 s on 100K
        # faces) costs more than the queries; each point's answer is its own
        inside_both = sdf.inside(np.concatenate([pu, pu2]).astype(np.float64))
        inside_u, inside_u2 = inside_both[:n_uni], inside_both[n_uni:]
        pn = np.concatenate([x[0] for x in bands] + [pu2])
        inside_n = np.concatenate([x[1].astype(np.float32) < 0 for x in bands] + [inside_u2])
        order = rng.permutation(len(pn))
        pn, inside_n = pn[order], inside_n[order]
    else:
        inside_u = sdf.inside(pu.astype(np.float64))
        pn, vn, _ = sample_sdf(layout, sdf, vertices, faces, n - n_uni, rng)
        inside_n = vn < 0
    return np.concatenate([pu, pn]), np.concatenate([inside_u, inside_n])


def _uniform_cube(n: int, rng: np.random.Generator) -> np.ndarray:
    """n points uniform in the cube, as sample_uniform draws them -> (n, 3) float32."""
    return np.asarray(rng.uniform(-CUBE_HALF, CUBE_HALF, size=(n, 3)), dtype=np.float32)


__all__ = ["CUBE_HALF", "NEAR_BAND", "FAR_BAND", "PAPER_FRACTIONS", "SDFNET_BINS",
           "SDFNET_FRACTIONS", "SDFNET_GRID_NODES", "SDFNET_POINTS", "SDF_ORDER_ATTR",
           "SDF_ORDER_SHUFFLED", "shuffle_rows", "split_counts",
           "sample_band", "sample_uniform", "sample_sdf_paper", "grid_bin_blocks",
           "sample_sdf_sdfnet_code", "sample_sdf", "sample_iou_points"]
