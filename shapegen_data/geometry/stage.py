"""The geometry stage for one object: source mesh -> the CONTRACT geometry datasets.

``compute_geometry`` runs the stage as named steps, each a function of this module over
plain arrays (the modules they call do the work):

1. ``load_source``: read the soup, centre and scale it into the normalized frame (glTF
   scenes above the face limit simplified for the watertight step only);
2. ``make_watertight``: the closed outer surface (udf offset, alpha wrap, or the source
   merged by position);
3. ``simplify_and_validate``: quadric simplification to the face budget where fidelity
   holds, and the closed-2-manifold check of what is stored;
4. ``sample_sdf`` (sampling.py), the surface draws and ``sample_iou_points``: the samples,
   with exact signed distances to the stored mesh;
5. ``measure_fidelity``: how far the stored surface strays from the source;
6. the arrays packed as the shards store them.

Randomness comes from rng_for(seed, uid, STAGE, step) only, so each step's draws are its own.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..config import GeometryConfig
from ..errors import MeshError
from ..seeding import rng_for

STAGE = "geometry"
FIDELITY_SAMPLES = 20_000
#: The fidelity bar: >= 97 % of the watertight surface within this of the source.
FIDELITY_DISTANCE = 0.01


def _compact(vertices, faces):
    """Drop unreferenced vertices; faces reindexed (int64), the kept vertices in their order.
    O(V + F): a mask and a running count, not a sort (marching cubes references every
    vertex, and then the arrays come back as they are)."""
    v = np.asarray(vertices)
    f = np.asarray(faces).reshape(-1, 3).astype(np.int64, copy=False)
    used = np.zeros(len(v), dtype=bool)
    used[f.reshape(-1)] = True
    if used.all():
        return v, f
    new_index = np.cumsum(used) - 1
    return v[used], new_index[f]


class _StepTimer:
    """Seconds per step into ``timings`` (a dict): ``lap(name)`` closes the step begun at the
    previous lap (or at construction)."""

    def __init__(self, timings: dict | None):
        self.t = timings if timings is not None else {}
        self.start = self.clock = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.t[name] = now - self.clock
        self.clock = now

    def total(self) -> None:
        self.t["total"] = time.perf_counter() - self.start


def load_source(path: Path, cfg: GeometryConfig) -> tuple[np.ndarray, np.ndarray, dict]:
    """The source soup in the normalized frame -> (vertices (V, 3) float64, faces (F, 3)
    int64, attrs: norm_center (3,) f64, norm_scale, source_sha256, source_faces, and for a
    glTF scene simplified to cfg.gltf_face_limit source_faces_simplified). Raises MeshError
    naming the file and the cause."""
    from .gltf import is_gltf
    from .normalize import file_sha256, load_normalized
    from .simplify import simplify_source

    gltf = is_gltf(path)
    mesh, center, scale = load_normalized(path, max_faces=cfg.gltf_max_faces if gltf else None)
    sha = file_sha256(path)
    src_v = np.asarray(mesh.vertices, dtype=np.float64)
    src_f = np.asarray(mesh.faces, dtype=np.int64)
    scene_faces = len(src_f)
    if gltf and len(src_f) > cfg.gltf_face_limit:
        # the normalization above is the whole scene's (the renders show all of it); only
        # the watertight step works on fewer faces
        try:
            src_v, src_f = simplify_source(src_v, src_f, cfg.gltf_face_limit)
        except MemoryError as e:
            raise MeshError(f"{path}: out of memory simplifying {scene_faces} faces") from e
        if len(src_f) == 0:
            raise MeshError(f"{path}: simplifying {scene_faces} faces left none")
    attrs = {"norm_center": np.asarray(center, dtype=np.float64),
             "norm_scale": float(scale), "source_sha256": sha,
             "source_faces": int(len(src_f))}
    if scene_faces != len(src_f):  # glTF only: ShapeNet's and ABC's attrs stay as they were
        attrs["source_faces"] = int(scene_faces)
        attrs["source_faces_simplified"] = int(len(src_f))
    return src_v, src_f, attrs


def watertight_offset(path: Path, cfg: GeometryConfig) -> float:
    """The offset the watertight method actually uses (normalized units), which attrs
    record (verify's tolerance and the report read it): udf thickens it on coarse grids,
    alpha wrap takes it as given, "none" keeps the source surface itself."""
    from .watertight import effective_offset

    if cfg.watertight == "udf":
        return effective_offset(cfg.offset, cfg.grid_resolution)
    if cfg.watertight == "alpha_wrap":
        return float(cfg.offset)
    if cfg.watertight == "none":
        return 0.0
    raise MeshError(f"{path}: unknown watertight method {cfg.watertight!r}")


def make_watertight(path: Path, cfg: GeometryConfig, src_v: np.ndarray, src_f: np.ndarray,
                    offset: float, stats: dict, threads: int | None = None):
    """The closed outer surface of the soup (src_v (V, 3) f64, src_f (F, 3) int64) by
    cfg.watertight -> (vertices (V', 3) f64, faces (F', 3) int64, unreferenced vertices
    dropped; the soup's MeshDistance when the method built one, else None). ``stats``
    receives the method's diagnostics (band and grid sizes). Raises MeshError."""
    from .distance import MeshDistance
    from .watertight import WatertightError, alpha_wrap, merge_by_position, offset_surface

    src_distance = None
    try:
        if cfg.watertight == "udf":
            src_distance = MeshDistance(src_v, src_f, threads=threads)  # asked again later
            wv, wf = offset_surface(src_v, src_f, offset, cfg.grid_resolution, stats=stats,
                                    distance=src_distance)
        elif cfg.watertight == "alpha_wrap":
            wv, wf = alpha_wrap(src_v, src_f, offset, cfg.grid_resolution)
        else:
            wv, wf = merge_by_position(src_v, src_f)
    except MemoryError as e:
        raise MeshError(f"{path}: out of memory making the mesh watertight") from e
    except (WatertightError, ValueError, RuntimeError) as e:  # incl. skimage, pymeshlab
        raise MeshError(f"{path}: no watertight surface ({type(e).__name__}: {e})") from e
    if len(wf) == 0:
        raise MeshError(f"{path}: watertight surface is empty")
    wv, wf = _compact(wv, wf)
    return wv, wf, src_distance


def simplify_and_validate(path: Path, cfg: GeometryConfig, wv: np.ndarray, wf: np.ndarray,
                          rng: np.random.Generator, attrs: dict, laps: _StepTimer,
                          threads: int | None = None):
    """The watertight mesh at most cfg.face_budget faces where fidelity holds, checked a
    closed 2-manifold -> (mesh_vertices (V, 3) float32, mesh_faces (F, 3) int32, report
    (manifold_report), the stored mesh's MeshDistance when simplification built one, else
    None). attrs receives the simplification's diagnostics; laps "simplify" and "validate".
    Raises MeshError when the stored mesh fails validation."""
    from .simplify import simplify_to_budget
    from .validate import InvalidMesh, validate_closed_manifold
    from .watertight import grid_spacing

    # Simplify first: an accepted simplification is validated inside simplify_to_budget, so
    # the marching-cubes mesh needs its own check only when it is what gets stored.
    h = grid_spacing(cfg.grid_resolution)
    wv, wf, info = simplify_to_budget(wv, wf, cfg.face_budget, tolerance=h, rng=rng,
                                      threads=threads)
    rep = info.pop("report", None)
    sdf = info.pop("distance", None)  # the simplified mesh's BVH, on exactly what is stored
    attrs.update(info)
    laps.lap("simplify")
    if rep is None:
        try:
            wv, wf, rep = validate_closed_manifold(wv, wf)
        except InvalidMesh as e:
            raise MeshError(f"{path}: watertight mesh fails validation: {e}") from e
    # manifold3d works in float32, so its verdict holds for the stored float32 mesh.
    mesh_vertices = np.ascontiguousarray(wv, dtype=np.float32)
    mesh_faces = np.ascontiguousarray(wf, dtype=np.int32)
    laps.lap("validate")
    return mesh_vertices, mesh_faces, rep, sdf


def measure_fidelity(sdf, src_v: np.ndarray, src_f: np.ndarray, src_distance,
                     rng: np.random.Generator, threads: int | None = None) -> dict:
    """How far the stored surface (sdf: its MeshDistance) strays from the source soup, over
    FIDELITY_SAMPLES surface draws -> {fidelity_within_0_01, fidelity_mean, fidelity_p99}
    (normalized units). src_distance: the soup's MeshDistance if built, else None."""
    from .distance import MeshDistance

    fp, _ = sdf.sample_surface(FIDELITY_SAMPLES, rng)
    if src_distance is None:
        src_distance = MeshDistance(src_v, src_f, build="fast",  # 10K queries only
                                    threads=threads)
    fd = src_distance.approx_unsigned(fp)  # float32 BVH: ample at 0.01
    return {"fidelity_within_0_01": float(np.mean(fd <= FIDELITY_DISTANCE)),
            "fidelity_mean": float(fd.mean()), "fidelity_p99": float(np.percentile(fd, 99))}


def compute_geometry(path: str | Path, cfg: GeometryConfig, *, seed: int, uid: str,
                     timings: dict | None = None, threads: int | None = None
                     ) -> tuple[dict[str, np.ndarray], dict]:
    """The geometry group of one object (CONTRACT.md) -> (arrays, attrs).

    arrays: sdf_points (N, 3) f32, sdf_values (N,) f32 (exact signed distance to the
    watertight mesh, negative inside), surface_points (M, 3) f32, surface_normals (M, 3) f32
    (unit, outward), iou_points (K, 3) f32, iou_occupancy (K,) bool, mesh_vertices (V, 3) f32,
    mesh_faces (F, 3) int32, all in the normalized object frame. N = cfg.sdf_points for the
    "paper" layout and 32,768 for "sdfnet-code" (the original's count).
    attrs: norm_center (3,) f64, norm_scale float, source_sha256 str, and deterministic
    diagnostics (JSON-able scalars). ``timings`` (if given) receives seconds per step: load,
    watertight, simplify, validate, sdf, surface, iou, fidelity, total. ``threads``: the
    distance queries' threads (None: distance.default_threads(); the values are the same for
    any count). Randomness comes from rng_for(seed, uid, "geometry", step) only. Raises
    MeshError naming the file and the cause (unreadable, no faces, NaN, zero area, invalid
    watertight result).
    """
    # The stage's libraries (igl, trimesh, manifold3d, skimage, fast_simplification) load
    # here, not with the package: `shapegen metrics` and the readers use a few of its
    # modules and would otherwise pay for all of them at start.
    from .distance import MeshDistance
    from .sampling import SDFNET_POINTS, sample_iou_points, sample_sdf
    from .watertight import grid_spacing

    path = Path(path)
    laps = _StepTimer(timings)

    src_v, src_f, source = load_source(path, cfg)
    laps.lap("load")

    offset = watertight_offset(path, cfg)
    attrs: dict = {"norm_center": source["norm_center"], "norm_scale": source["norm_scale"],
                   "source_sha256": source["source_sha256"],
                   "source_faces": int(len(src_f)), "watertight_method": cfg.watertight,
                   "watertight_offset": offset, "grid_resolution": int(cfg.grid_resolution),
                   "grid_spacing": grid_spacing(cfg.grid_resolution)}
    if "source_faces_simplified" in source:
        attrs["source_faces"] = source["source_faces"]
        attrs["source_faces_simplified"] = source["source_faces_simplified"]
    stats: dict = {}
    wv, wf, src_distance = make_watertight(path, cfg, src_v, src_f, offset, stats, threads)
    attrs.update({k: v for k, v in stats.items()})
    laps.lap("watertight")

    mesh_vertices, mesh_faces, rep, sdf = simplify_and_validate(
        path, cfg, wv, wf, rng_for(seed, uid, STAGE, "simplify"), attrs, laps, threads)
    attrs.update(mesh_faces=int(len(mesh_faces)), mesh_volume=rep["volume"],
                 mesh_area=rep["area"], mesh_genus=rep["genus"])

    if sdf is None:
        sdf = MeshDistance(mesh_vertices.astype(np.float64), mesh_faces.astype(np.int64),
                           threads=threads)
    # (sdf.vertices, sdf.faces) are the stored mesh in f64, int64: the samplers below draw
    # from sdf's own sampler
    n_sdf = cfg.sdf_points if cfg.sdf_layout == "paper" else SDFNET_POINTS
    try:
        sdf_points, sdf_values, sinfo = sample_sdf(cfg.sdf_layout, sdf, sdf.vertices,
                                                   sdf.faces, n_sdf,
                                                   rng_for(seed, uid, STAGE, "sdf"))
    except RuntimeError as e:
        raise MeshError(f"{path}: SDF sampling failed ({e})") from e
    attrs["sdf_layout"] = cfg.sdf_layout
    attrs.update(sinfo)
    laps.lap("sdf")

    sp, sn = sdf.sample_surface(cfg.surface_points, rng_for(seed, uid, STAGE, "surface"))
    laps.lap("surface")

    iou_points, iou_occupancy = sample_iou_points(cfg.sdf_layout, sdf, sdf.vertices, sdf.faces,
                                                  cfg.iou_points,
                                                  rng_for(seed, uid, STAGE, "iou"))
    laps.lap("iou")

    attrs.update(measure_fidelity(sdf, src_v, src_f, src_distance,
                                  rng_for(seed, uid, STAGE, "fidelity"), threads))
    laps.lap("fidelity")
    laps.total()

    arrays = {
        "sdf_points": np.ascontiguousarray(sdf_points, dtype=np.float32),
        "sdf_values": np.ascontiguousarray(sdf_values, dtype=np.float32),
        "surface_points": np.ascontiguousarray(sp, dtype=np.float32),
        "surface_normals": np.ascontiguousarray(sn, dtype=np.float32),
        "iou_points": np.ascontiguousarray(iou_points, dtype=np.float32),
        "iou_occupancy": np.ascontiguousarray(iou_occupancy, dtype=bool),
        "mesh_vertices": mesh_vertices,
        "mesh_faces": mesh_faces,
    }
    return arrays, attrs


__all__ = ["STAGE", "FIDELITY_SAMPLES", "FIDELITY_DISTANCE", "load_source",
           "watertight_offset", "make_watertight", "simplify_and_validate",
           "measure_fidelity", "compute_geometry"]
