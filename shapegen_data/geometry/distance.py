"""Fast exact distances and signs to one triangle mesh, for many queries.

A BVH (fcpw, float32, about six times faster than libigl's AABB tree here; libigl when fcpw is
missing) finds each query's nearest triangle; the distance to that triangle is then recomputed
in float64, so the values are exact to about 1e-7 whatever the BVH's precision. Negative
inside (CONTRACT.md). Signs are those of the generalized winding number wherever it is clear
(at least WINDING_CLEAR from 0.5), and never depend on how the vertices are indexed: the
connectivity they use is that of the vertices merged by position (a mesh split at texture
seams, as ShapeNet's are, is the mesh merged; pseudonormals over the split indices saw each
seam as a boundary, and beside a sharp edge a point came back inside with the right
magnitude).
- A mesh that is closed and consistently oriented once merged (every edge in exactly two
  faces, once each way: the geometry stage's watertight meshes, a closed mesh split at seams),
  or by its own indices where merging would join two sheets (a simplified watertight mesh
  pinched where thin walls meet: its pseudonormals are then over its own indices), takes the sign of the angle-weighted pseudonormal of the nearest feature (face, edge or
  vertex; Baerentzen and Aanaes 2005): on such a surface it is the winding number's sign
  wherever the surface does not pass through itself, at no cost beyond the nearest-triangle
  query.
- Any other mesh (open, non-manifold, inconsistently oriented) takes it from libigl's fast
  winding number (its hierarchy built once per mesh) where that is clear, and from the
  pseudonormals of the merged mesh near 0.5 (beside a hole). The winding number costs two to
  three times the distance query per point (car, 100K faces: 0.65 s per 100K near-surface
  points against 0.55 s; the original's strata of a 29K-face mesh as given 11x), which is why
  a closed mesh does without it.

Threads: every query is cut into fixed chunks of CHUNK points (the cut never depends on the
thread count) run on a thread pool of ``threads`` workers (default: SHAPEGEN_GEOMETRY_THREADS,
else every core). Each point's answer depends on that point alone, so the outputs are
bit-identical whatever the thread count (tests/test_geometry_threads.py). fcpw's batched
queries run on fcpw's own threads (about 2 CPU seconds per wall second on 2 cores) but hold
the GIL, so the chunks' float64 closest-point and sign work (numpy, which releases it) is what
runs beside them; libigl's calls are threaded inside libigl. Batches of SORT_MIN points or
more are queried in Morton order (geometry.morton), about 1.4x faster in fcpw, and answered in
the caller's order.
"""

from __future__ import annotations

import operator
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import igl
import numpy as np

from ..config import geometry_threads_default
from .morton import morton_order
from .surface import SurfaceSampler

try:  # optional accelerator; the fallback gives the same values, more slowly
    import fcpw as _fcpw
except ImportError:  # pragma: no cover - exercised only where fcpw is not installed
    _fcpw = None

#: fcpw aggregate of each MeshDistance ``build``.
BUILDS = {"sah": "bvh_surface_area", "fast": "bvh_longest_axis_center"}

#: Points per chunk of a threaded query (fixed, so results never depend on the thread count).
CHUNK = 16_384

#: A winding number at least this far from 0.5 gives the sign. Off a closed surface it is 0 or
#: 1 to within the fast evaluation's error (within 0.007 on the car's 100K SDF samples farther
#: than 1e-3 from its watertight surface); only near a hole does it take values between.
WINDING_CLEAR = 0.25

#: libigl's fast winding number: Taylor expansion order and accuracy (Barnes-Hut beta; its
#: recommended 2: the far-field error stays far below WINDING_CLEAR).
WINDING_ORDER, WINDING_ACCURACY = 2, 2.0

#: What a query reads from each of fcpw's interactions.
_PRIMITIVE, _DISTANCE = operator.attrgetter("primitive_index"), operator.attrgetter("d")

_POOLS: dict[int, ThreadPoolExecutor] = {}
_POOLS_LOCK = threading.Lock()


def _forget_pools() -> None:  # a forked child has none of its parent's threads
    global _POOLS_LOCK
    _POOLS.clear()
    _POOLS_LOCK = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pools)


def default_threads() -> int:
    """SHAPEGEN_GEOMETRY_THREADS if set (>= 1; read by config.geometry_threads_default, a
    ConfigError for a bad value), else the number of usable cores."""
    n = geometry_threads_default()
    if n:
        return n
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def _pool(threads: int) -> ThreadPoolExecutor:
    with _POOLS_LOCK:
        pool = _POOLS.get(threads)
        if pool is None:
            pool = _POOLS[threads] = ThreadPoolExecutor(threads,
                                                        thread_name_prefix="shapegen-geom")
        return pool


#: Fewer points than this are queried in the caller's order (sorting would cost more).
SORT_MIN = 2_048


def in_space_order(fn, points: np.ndarray, *per_point: np.ndarray):
    """fn(points', *per_point') with the points (and each (N, ...) per-point array) in Morton
    order, its (N, ...) outputs (an array or a tuple of arrays) put back in the caller's
    order: BVH queries walk the tree about 1.4x faster when neighbouring queries come one
    after another, and each answer is its own, so the values are those of fn in any order."""
    if len(points) < SORT_MIN:
        return fn(points, *per_point)
    order = morton_order(points)
    out = fn(points[order], *(x[order] for x in per_point))

    def back(x):
        y = np.empty_like(x)
        y[order] = x
        return y

    return tuple(back(x) for x in out) if isinstance(out, tuple) else back(out)


def map_chunks(fn, n: int, threads: int) -> list:
    """[fn(start, stop) for each chunk of CHUNK items of range(n)], in order, on ``threads``
    workers (threads <= 1, or one chunk: in this thread)."""
    bounds = [(a, min(a + CHUNK, n)) for a in range(0, n, CHUNK)]
    if threads <= 1 or len(bounds) <= 1:
        return [fn(a, b) for a, b in bounds]
    return list(_pool(threads).map(lambda ab: fn(*ab), bounds))


# Regions of a triangle that hold the closest point (closest_point_on_triangles).
FACE, VERTEX_A, VERTEX_B, VERTEX_C, EDGE_AB, EDGE_BC, EDGE_CA = range(7)


def closest_point_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
                               ) -> tuple[np.ndarray, np.ndarray]:
    """Closest point of each triangle (a, b, c) to p, all (N, 3) float64 -> (q (N, 3), region (N,)).

    region is FACE, VERTEX_A/B/C or EDGE_AB/BC/CA (Ericson, Real-Time Collision Detection 5.1.5).
    Degenerate triangles fall into a vertex or edge region, never divide by zero.
    """
    p, a, b, c = (np.asarray(x, dtype=np.float64) for x in (p, a, b, c))
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2

    n = len(p)
    region = np.full(n, -1, dtype=np.int8)
    q = np.empty_like(p)

    def take(mask, reg, value):
        m = mask & (region < 0)
        region[m] = reg
        q[m] = value(m)

    take((d1 <= 0) & (d2 <= 0), VERTEX_A, lambda m: a[m])
    take((d3 >= 0) & (d4 <= d3), VERTEX_B, lambda m: b[m])
    take((d6 >= 0) & (d5 <= d6), VERTEX_C, lambda m: c[m])
    with np.errstate(divide="ignore", invalid="ignore"):
        take((vc <= 0) & (d1 >= 0) & (d3 <= 0), EDGE_AB,
             lambda m: a[m] + (d1[m] / (d1[m] - d3[m]))[:, None] * ab[m])
        take((vb <= 0) & (d2 >= 0) & (d6 <= 0), EDGE_CA,
             lambda m: a[m] + (d2[m] / (d2[m] - d6[m]))[:, None] * ac[m])
        take((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), EDGE_BC,
             lambda m: b[m] + ((d4[m] - d3[m]) / ((d4[m] - d3[m]) + (d5[m] - d6[m])))[:, None]
             * (c[m] - b[m]))
        rest = region < 0
        denom = va[rest] + vb[rest] + vc[rest]
        ok = denom > 0
        v = np.where(ok, vb[rest] / np.where(ok, denom, 1.0), 0.0)
        w = np.where(ok, vc[rest] / np.where(ok, denom, 1.0), 0.0)
    q[rest] = a[rest] + v[:, None] * ab[rest] + w[:, None] * ac[rest]
    region[rest] = FACE
    return q, region


class MeshDistance:
    """Nearest-triangle queries against one mesh: vertices (V, 3), faces (F, 3).

    Build once, query many times. ``unsigned`` works on any triangle soup; ``signed`` assumes
    a closed, outward-oriented 2-manifold (the watertight mesh).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, *, backend: str = "auto",
                 threads: int | None = None, build: str = "sah"):
        """build (fcpw): "sah", a surface-area-heuristic BVH, for many queries; "fast", split
        at the longest axis's centre, half the build time for queries a few percent slower:
        for a mesh asked a few thousand times. approx_unsigned answers the same with either;
        where two faces tie in float32 the BVHs may pick different ones, so nearest_face,
        closest and signed can differ there (signed by about 1e-9)."""
        self.threads = default_threads() if threads is None else max(1, int(threads))
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
        if backend == "auto":
            backend = "fcpw" if _fcpw is not None else "igl"
        if build not in BUILDS:
            raise ValueError(f"unknown BVH build {build!r} (one of {sorted(BUILDS)})")
        self.backend = backend
        self._pseudo = None
        self._closed = False  # closed and oriented once merged: set with the pseudonormals
        self._winding = None
        self._sampler: SurfaceSampler | None = None
        if backend == "fcpw":
            scene = _fcpw.scene_3D()
            scene.set_object_count(1)
            scene.set_object_vertices(np.asfortranarray(self.vertices, dtype=np.float32), 0)
            scene.set_object_triangles(np.asfortranarray(self.faces, dtype=np.int32), 0)
            scene.build(getattr(_fcpw.aggregate_type, BUILDS[build]), True)
            self._scene = scene
        elif backend != "igl":
            raise ValueError(f"unknown distance backend {backend!r}")

    def sample_surface(self, n: int, rng: np.random.Generator
                       ) -> tuple[np.ndarray, np.ndarray]:
        """:func:`.surface.sample_surface` of this mesh (its sampler kept for the next draw)."""
        if self._sampler is None:
            self._sampler = SurfaceSampler(self.vertices, self.faces)
        return self._sampler.sample(n, rng)

    # -- nearest triangle ----------------------------------------------------------------
    def _query(self, points: np.ndarray, max_distance, what: str) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(p) == 0:
            return np.zeros(0, dtype=np.int64 if what == "face" else np.float64)
        if self.backend == "fcpw":
            r2 = np.broadcast_to(np.asarray(max_distance, dtype=np.float64) ** 2, (len(p),))
            r2 = np.ascontiguousarray(np.minimum(r2, np.finfo(np.float32).max), dtype=np.float32)
            p32 = np.asfortranarray(p, dtype=np.float32)
            out = np.empty(len(p), dtype=np.int64 if what == "face" else np.float64)

            def run(a, b):
                inter = _fcpw.interaction_3D_list()
                self._scene.find_closest_points(p32[a:b], r2[a:b], inter)
                # fromiter over an attrgetter: a third of a list comprehension's time, and
                # this runs under the GIL, beside no other work
                out[a:b] = np.fromiter(map(_PRIMITIVE if what == "face" else _DISTANCE, inter),
                                       dtype=out.dtype, count=b - a)

            # fcpw holds the GIL: chunks in this thread (the pool gains nothing here)
            map_chunks(run, len(p), 1)
            if what != "face":
                out[out >= np.finfo(np.float32).max] = np.inf
            return out

        d2, idx, _ = igl.point_mesh_squared_distance(np.ascontiguousarray(p), self.vertices,
                                                      self.faces)
        if what == "face":
            return np.asarray(idx, dtype=np.int64)
        d = np.sqrt(np.maximum(np.asarray(d2, dtype=np.float64), 0.0))
        return np.where(d <= max_distance, d, np.inf)

    def _sorted_query(self, points, max_distance, what: str, coherent: bool = False
                      ) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if coherent:  # already in a walkable order: sorting would cost more than it saves
            return self._query(p, max_distance, what)
        md = np.broadcast_to(np.asarray(max_distance, dtype=np.float64), (len(p),))
        return in_space_order(lambda q, r: self._query(q, r, what), p, md)

    def nearest_face(self, points: np.ndarray, max_distance: float | np.ndarray = np.inf
                     ) -> np.ndarray:
        """(N,) int64 index of a nearest face to each (N, 3) point; -1 where none lies within
        max_distance (only the fcpw backend prunes; igl answers every query)."""
        return self._sorted_query(points, max_distance, "face")

    def approx_unsigned(self, points: np.ndarray, max_distance: float | np.ndarray = np.inf,
                        *, coherent: bool = False) -> np.ndarray:
        """(N,) float64 distance to the nearest triangle as the BVH computes it (float32 with
        fcpw: error up to about 1e-4 on slivers; exact with igl); inf beyond max_distance.
        coherent: the points already come in a spatially coherent order (grid nodes in
        raster order, which fcpw walks as fast as Morton order) and are queried as given;
        each answer is its own, so the values are the same either way."""
        return self._sorted_query(points, max_distance, "distance", coherent)

    def closest(self, points: np.ndarray, max_distance: float | np.ndarray = np.inf
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Exact float64 closest points: (distance (N,), face (N,), point (N, 3), region (N,)).

        Where no face lies within max_distance: distance inf, face -1, point NaN, region -1.
        Chunked over the thread pool (see the module docstring).
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        md = np.broadcast_to(np.asarray(max_distance, dtype=np.float64), (len(p),))
        return in_space_order(self._closest_sorted, p, md)

    def _closest_sorted(self, p, md):
        dist = np.full(len(p), np.inf)
        face = np.full(len(p), -1, dtype=np.int64)
        q = np.full((len(p), 3), np.nan)
        region = np.full(len(p), -1, dtype=np.int8)

        def run(a, b):
            dist[a:b], face[a:b], q[a:b], region[a:b] = self._closest_chunk(p[a:b], md[a:b])

        map_chunks(run, len(p), self.threads)
        return dist, face, q, region

    def _closest_chunk(self, p, max_distance):
        face = self._query(p, max_distance, "face")
        hit = face >= 0
        dist = np.full(len(p), np.inf)
        q = np.full((len(p), 3), np.nan)
        region = np.full(len(p), -1, dtype=np.int8)
        if hit.any():
            tri = self.vertices[self.faces[face[hit]]]
            qh, rh = closest_point_on_triangles(p[hit], tri[:, 0], tri[:, 1], tri[:, 2])
            q[hit], region[hit] = qh, rh
            dist[hit] = np.linalg.norm(p[hit] - qh, axis=1)
        return dist, face, q, region

    def unsigned(self, points: np.ndarray, max_distance: float | np.ndarray = np.inf
                 ) -> np.ndarray:
        """(N,) float64 exact distance to the nearest triangle (inf beyond max_distance)."""
        return self.closest(points, max_distance)[0]

    # -- signs ---------------------------------------------------------------------------
    def _winding_tree(self):
        """libigl's fast-winding-number hierarchy of this mesh (built once; its queries are
        per point, so any chunking gives the same values)."""
        if self._winding is None:
            tree = igl.FastWindingNumberBVH()
            tree.init(self.vertices, self.faces, WINDING_ORDER)
            self._winding = tree
        return self._winding

    def winding_number(self, points: np.ndarray) -> np.ndarray:
        """(N,) float64 generalized winding number of each (N, 3) point (libigl's fast
        winding number): 1 inside a closed outward mesh, 0 outside, between near holes."""
        p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        if len(p) == 0:
            return np.zeros(0)
        return np.asarray(self._winding_tree().winding_number(p, WINDING_ACCURACY),
                          dtype=np.float64)

    def _pseudonormals(self):
        """(face normals (F, 3), vertex pseudonormals (V, 3) by merged vertex, edge
        pseudonormals (F, 3, 3), faces (F, 3) onto the vertices merged by position): the
        connectivity is that of the positions, not of the indices, so splitting a vertex at a
        seam changes nothing."""
        if self._pseudo is None:
            v, f = self.vertices, weld_by_position(self.vertices, self.faces)
            closed = is_closed_oriented(f, len(v))
            if not closed and is_closed_oriented(self.faces, len(v)):
                # Closed by its own indices, not once merged: distinct vertices share a
                # position (quadric simplification pinches a surface where two sheets
                # meet, at the 0.003 offset's thin walls). Its own connectivity is then the
                # surface's, and merging would make its edges non-manifold.
                f, closed = self.faces, True
            tri = v[self.faces]
            n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            ln = np.linalg.norm(n, axis=1, keepdims=True)
            n = np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)
            # angle-weighted vertex pseudonormals
            vn = np.zeros_like(v)
            for k in range(3):
                e1 = tri[:, (k + 1) % 3] - tri[:, k]
                e2 = tri[:, (k + 2) % 3] - tri[:, k]
                cosang = np.einsum("ij,ij->i", e1, e2) / np.maximum(
                    np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1), 1e-300)
                ang = np.arccos(np.clip(cosang, -1.0, 1.0))
                for j in range(3):  # bincount: np.add.at is ten times slower
                    vn[:, j] += np.bincount(f[:, k], weights=n[:, j] * ang, minlength=len(v))
            # edge pseudonormals: sum of the normals of the faces that share the edge
            edges = np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1).reshape(-1, 2)
            edges.sort(axis=1)
            _, inverse = np.unique(edges[:, 0] * len(v) + edges[:, 1], return_inverse=True)
            rep = np.repeat(n, 3, axis=0)
            en = np.stack([np.bincount(inverse, weights=rep[:, j]) for j in range(3)], axis=1)
            self._pseudo = (n, vn, en[inverse].reshape(-1, 3, 3), f)
            self._closed = closed
        return self._pseudo

    def inside(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: inside the closed, outward mesh, as ``signed(points) < 0`` says.

        The sign alone, from libigl's fast winding number (threaded inside libigl, several
        times cheaper than a nearest-triangle query far from the surface); where the winding
        number is not clearly 0 or 1 (|w - 0.5| < 0.25: only on a mesh that is not closed),
        from the exact signed distance instead."""

        p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        if len(p) == 0:
            return np.zeros(0, dtype=bool)
        w = self.winding_number(p)
        out = w > 0.5
        unsure = np.abs(w - 0.5) < WINDING_CLEAR
        if unsure.any():
            # signed() would take the winding number of these points again, only to find it
            # unclear and fall back to the pseudonormals: go to them directly
            out[unsure] = self._signed(p[unsure], np.inf, winding=False) < 0
        return out

    def signed(self, points: np.ndarray, max_distance: float = np.inf) -> np.ndarray:
        """(N,) float64 exact signed distance, negative inside (the winding number's sign
        where it is clear, whatever the vertex indexing: see the module docstring); +inf
        where no face lies within max_distance (a bound the BVH prunes with: the values
        within it are those of an unbounded query). Chunked over the thread pool (see the
        module docstring)."""
        return self._signed(points, max_distance, winding=True)

    def _signed(self, points, max_distance, *, winding: bool) -> np.ndarray:
        """signed(); winding=False: the pseudonormal sign everywhere (what signed gives
        where the winding number is not clear)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        pseudo = self._pseudonormals()  # once, before the threads
        winding = winding and not self._closed
        if winding:
            self._winding_tree()
        bound = np.full(min(len(p), CHUNK), float(max_distance))

        def run_all(q):
            out = np.empty(len(q))

            def run(a, b):
                out[a:b] = self._signed_chunk(q[a:b], bound[:b - a], pseudo, winding)

            map_chunks(run, len(q), self.threads)
            return out

        return in_space_order(run_all, p)

    def _signed_chunk(self, p, max_distance, pseudo, winding):
        dist, face, q, region = self._closest_chunk(p, max_distance)
        fn, vn, en, welded = pseudo
        pn = np.empty((len(p), 3))
        r = region.astype(np.int64)
        m = r == FACE
        pn[m] = fn[face[m]]
        for k, reg in enumerate((VERTEX_A, VERTEX_B, VERTEX_C)):
            m = r == reg
            pn[m] = vn[welded[face[m], k]]
        for k, reg in enumerate((EDGE_AB, EDGE_BC, EDGE_CA)):
            m = r == reg
            pn[m] = en[face[m], k]
        miss = face < 0
        pn[miss] = 0.0
        outside = np.einsum("ij,ij->i", p - q, pn) >= 0
        hit = ~miss
        if winding and hit.any():  # the winding number decides wherever it is clear
            w = self.winding_number(p[hit])
            clear = np.abs(w - 0.5) >= WINDING_CLEAR
            outside[np.flatnonzero(hit)[clear]] = w[clear] < 0.5
        return np.where(miss, np.inf, np.where(outside, dist, -dist))


def is_closed_oriented(faces: np.ndarray, n_vertices: int) -> bool:
    """Whether faces (F, 3) form a closed, consistently oriented 2-manifold by their indices:
    every directed edge once, and its reverse once (each edge in two faces, once each way),
    no face with a repeated index."""
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(f) == 0 or np.any((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])):
        return False
    a = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    b = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    fwd, bwd = np.sort(a * n_vertices + b), np.sort(b * n_vertices + a)
    return bool(np.all(fwd[1:] != fwd[:-1]) and np.array_equal(fwd, bwd))


def weld_by_position(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """faces (F, 3) re-indexed onto the distinct positions of vertices (V, 3) -> (F, 3) int64
    indices into the V' <= V distinct positions (numbered in sorted order of their bytes;
    -0.0 and 0.0 are one position). Vertices split at a seam become one vertex again."""
    v = np.ascontiguousarray(np.asarray(vertices, dtype=np.float64) + 0.0)
    key = v.view(np.dtype((np.void, v.dtype.itemsize * 3))).ravel()
    _, inverse = np.unique(key, return_inverse=True)
    return inverse.reshape(-1)[np.asarray(faces, dtype=np.int64)]


__all__ = ["MeshDistance", "CHUNK", "WINDING_CLEAR", "default_threads", "map_chunks",
           "is_closed_oriented", "weld_by_position",
           "closest_point_on_triangles", "FACE", "VERTEX_A", "VERTEX_B",
           "VERTEX_C", "EDGE_AB", "EDGE_BC", "EDGE_CA"]
