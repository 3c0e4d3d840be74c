"""Normalize, watertight, SDF samples, surface and IoU points (numpy only).

``compute_geometry`` is the geometry stage for one object (issue 3): source mesh ->
the CONTRACT geometry datasets. Steps, one module each:

- normalize.py: load the soup, centre and scale it into the normalized frame
- watertight.py: narrow-band offset surface of the unsigned distance (marching cubes)
- validate.py: closed 2-manifold with positive volume (manifold3d), else MeshError
- simplify.py: quadric simplification to the face budget where fidelity holds
- sampling.py: SDF samples ("paper" or "sdfnet-code" layout) and IoU points
- surface.py: area-uniform surface points with unit outward normals
- distance.py, sdf.py: exact distances and signs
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
FIDELITY_DISTANCE = 0.01  # issue 3: >= 97 % of the watertight surface within this of the source


def _compact(vertices, faces):
    """Drop unreferenced vertices; faces reindexed."""
    used, inverse = np.unique(np.asarray(faces).reshape(-1), return_inverse=True)
    return np.asarray(vertices)[used], inverse.reshape(-1, 3)


def compute_geometry(path: str | Path, cfg: GeometryConfig, *, seed: int, uid: str,
                     timings: dict | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """The geometry group of one object (CONTRACT.md) -> (arrays, attrs).

    arrays: sdf_points (N, 3) f32, sdf_values (N,) f32 (exact signed distance to the
    watertight mesh, negative inside), surface_points (M, 3) f32, surface_normals (M, 3) f32
    (unit, outward), iou_points (K, 3) f32, iou_occupancy (K,) bool, mesh_vertices (V, 3) f32,
    mesh_faces (F, 3) int32, all in the normalized object frame. N = cfg.sdf_points for the
    "paper" layout and 32,768 for "sdfnet-code" (the original's count).
    attrs: norm_center (3,) f64, norm_scale float, source_sha256 str, and deterministic
    diagnostics (JSON-able scalars). ``timings`` (if given) receives seconds per step: load,
    watertight, simplify, validate, sdf, surface, iou, fidelity, total.
    Randomness comes from rng_for(seed, uid, "geometry", step) only. Raises MeshError naming
    the file and the cause (unreadable, no faces, NaN, zero area, invalid watertight result).
    """
    # The stage's libraries (igl, trimesh, manifold3d, skimage, fast_simplification) load
    # here, not with the package: `shapegen metrics` and the readers use a few of its
    # modules and would otherwise pay for all of them at start.
    from .distance import MeshDistance
    from .gltf import is_gltf
    from .normalize import file_sha256, load_normalized
    from .sampling import SDFNET_POINTS, sample_iou_points, sample_sdf
    from .simplify import simplify_source, simplify_to_budget
    from .validate import InvalidMesh, validate_closed_manifold
    from .watertight import (WatertightError, alpha_wrap, effective_offset, grid_spacing,
                             merge_by_position, offset_surface)

    path = Path(path)
    t = timings if timings is not None else {}
    t_start = clock = time.perf_counter()

    def lap(name):
        nonlocal clock
        now = time.perf_counter()
        t[name] = now - clock
        clock = now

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
    lap("load")

    # The offset each method actually used is what attrs records (verify's tolerance and
    # the report read it): udf thickens it on coarse grids, alpha wrap takes it as given,
    # "none" keeps the source surface itself.
    if cfg.watertight == "udf":
        offset = effective_offset(cfg.offset, cfg.grid_resolution)
    elif cfg.watertight == "alpha_wrap":
        offset = float(cfg.offset)
    elif cfg.watertight == "none":
        offset = 0.0
    else:
        raise MeshError(f"{path}: unknown watertight method {cfg.watertight!r}")
    attrs: dict = {"norm_center": np.asarray(center, dtype=np.float64),
                   "norm_scale": float(scale), "source_sha256": sha,
                   "source_faces": int(len(src_f)), "watertight_method": cfg.watertight,
                   "watertight_offset": offset, "grid_resolution": int(cfg.grid_resolution),
                   "grid_spacing": grid_spacing(cfg.grid_resolution)}
    if scene_faces != len(src_f):  # glTF only: ShapeNet's and ABC's attrs stay as they were
        attrs["source_faces"] = int(scene_faces)
        attrs["source_faces_simplified"] = int(len(src_f))
    stats: dict = {}
    src_distance = None
    try:
        if cfg.watertight == "udf":
            src_distance = MeshDistance(src_v, src_f)  # asked again for the fidelity below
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
    attrs.update({k: v for k, v in stats.items()})
    lap("watertight")

    # Simplify first: an accepted simplification is validated inside simplify_to_budget, so
    # the marching-cubes mesh needs its own check only when it is what gets stored.
    h = grid_spacing(cfg.grid_resolution)
    wv, wf, info = simplify_to_budget(wv, wf, cfg.face_budget, tolerance=h,
                                      rng=rng_for(seed, uid, STAGE, "simplify"))
    rep = info.pop("report", None)
    sdf = info.pop("distance", None)  # the simplified mesh's BVH, on exactly what is stored
    attrs.update(info)
    lap("simplify")
    if rep is None:
        try:
            wv, wf, rep = validate_closed_manifold(wv, wf)
        except InvalidMesh as e:
            raise MeshError(f"{path}: watertight mesh fails validation: {e}") from e
    # manifold3d works in float32, so its verdict holds for the stored float32 mesh.
    mesh_vertices = np.ascontiguousarray(wv, dtype=np.float32)
    mesh_faces = np.ascontiguousarray(wf, dtype=np.int32)
    lap("validate")
    attrs.update(mesh_faces=int(len(mesh_faces)), mesh_volume=rep["volume"],
                 mesh_area=rep["area"], mesh_genus=rep["genus"])

    v64 = mesh_vertices.astype(np.float64)
    f64 = mesh_faces.astype(np.int64)
    if sdf is None:
        sdf = MeshDistance(v64, f64)
    # (sdf.vertices, sdf.faces) are v64, f64: the samplers below draw from sdf's own sampler
    n_sdf = cfg.sdf_points if cfg.sdf_layout == "paper" else SDFNET_POINTS
    try:
        sdf_points, sdf_values, sinfo = sample_sdf(cfg.sdf_layout, sdf, sdf.vertices,
                                                   sdf.faces, n_sdf,
                                                   rng_for(seed, uid, STAGE, "sdf"))
    except RuntimeError as e:
        raise MeshError(f"{path}: SDF sampling failed ({e})") from e
    attrs["sdf_layout"] = cfg.sdf_layout
    attrs.update(sinfo)
    lap("sdf")

    sp, sn = sdf.sample_surface(cfg.surface_points, rng_for(seed, uid, STAGE, "surface"))
    lap("surface")

    iou_points, iou_occupancy = sample_iou_points(cfg.sdf_layout, sdf, sdf.vertices, sdf.faces,
                                                  cfg.iou_points,
                                                  rng_for(seed, uid, STAGE, "iou"))
    lap("iou")

    # Fidelity: how far the watertight surface strays from the source soup.
    fp, _ = sdf.sample_surface(FIDELITY_SAMPLES, rng_for(seed, uid, STAGE, "fidelity"))
    if src_distance is None:
        src_distance = MeshDistance(src_v, src_f, build="fast")  # 10K queries only
    fd = src_distance.approx_unsigned(fp)  # float32 BVH: ample at 0.01
    attrs.update(fidelity_within_0_01=float(np.mean(fd <= FIDELITY_DISTANCE)),
                 fidelity_mean=float(fd.mean()), fidelity_p99=float(np.percentile(fd, 99)))
    lap("fidelity")
    t["total"] = time.perf_counter() - t_start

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


__all__ = ["compute_geometry"]
