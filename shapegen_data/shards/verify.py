"""`shapegen verify OUT`: integrity and consistency checks of a dataset.

Checksums and sizes of every listed shard, the schema (datasets, shapes, dtypes), NaNs,
unit normals, the mask against the depth, and depth back-projected onto the watertight mesh
for a sample of pixels. Each problem is one line naming the shard and the object.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from ..camera import back_project
from ..errors import ShardError
from ..fileio import file_sha256
from ..geometry.sdf import unsigned_distance
from .reader import read_index
from .schema import (GEOMETRY, GEOMETRY_ATTRS, RENDER_OTHER, RENDER_REQUIRED, RENDER_VIEWS,
                     SCHEMA, check_shape, object_group)

#: Back-projected depth may sit this far from the watertight surface (normalized units), on
#: top of the surface's own offset and grid spacing (it is an offset surface of the source,
#: which the renders show): at the paper's 256 grid, 0.01 + 0.003 + 0.0047.
DEPTH_TOLERANCE = 0.01
#: Share of sampled pixels allowed beyond it (narrow gaps the watertight surface closes).
DEPTH_OUTLIERS = 0.02


def _check_arrays(g: h5py.Group, specs: dict, required, where: str) -> list[str]:
    problems, dims = [], {}
    for name in required:
        if name not in g:
            problems.append(f"{where}: missing dataset '{name}'")
    for name in g.keys():
        spec = specs.get(name)
        if spec is None:
            continue
        d = g[name]
        why = check_shape(name, d.shape, d.dtype, spec, dims)
        if why:
            problems.append(f"{where}: {why}")
        elif d.dtype.kind == "f" and d.size and not np.isfinite(d[()]).all():
            problems.append(f"{where}: {name} holds NaN or infinite values")
    return problems


def _check_geometry(g: h5py.Group, where: str) -> list[str]:
    problems = _check_arrays(g, GEOMETRY, GEOMETRY, where)
    for a in GEOMETRY_ATTRS:
        if a not in g.attrs:
            problems.append(f"{where}: missing attribute '{a}'")
    if problems:
        return problems
    n = g["surface_normals"][()]
    if len(n) and np.abs(np.linalg.norm(n, axis=1) - 1).max() > 1e-3:
        problems.append(f"{where}: surface_normals are not unit vectors")
    f, v = g["mesh_faces"][()], g["mesh_vertices"][()]
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        problems.append(f"{where}: mesh_faces index outside mesh_vertices")
    if len(g["sdf_points"]) != len(g["sdf_values"]):
        problems.append(f"{where}: sdf_points and sdf_values differ in length")
    if len(g["iou_points"]) != len(g["iou_occupancy"]):
        problems.append(f"{where}: iou_points and iou_occupancy differ in length")
    return problems


def _check_render(g: h5py.Group, where: str, mesh: tuple | None, pixels: int,
                  rng: np.random.Generator) -> list[str]:
    specs = {**RENDER_VIEWS, **RENDER_OTHER}
    problems = _check_arrays(g, specs, RENDER_REQUIRED, where)
    if problems:
        return problems
    depth, mask = g["depth"][()], g["mask"][()]
    if not np.array_equal(mask, depth > 0):
        bad = int((mask != (depth > 0)).sum())
        problems.append(f"{where}: mask disagrees with depth > 0 at {bad} pixels")
    normal = g["normal"][()].astype(np.float32)
    on = mask.astype(bool)
    if on.any():
        norms = np.linalg.norm(normal[on], axis=-1)
        if np.abs(norms - 1).max() > 1e-2:
            problems.append(f"{where}: normals on the object are not unit vectors")
    if (np.abs(normal[~on]).max(initial=0) > 0) or (depth[~on].max(initial=0) > 0):
        problems.append(f"{where}: depth or normals nonzero off the object")
    if mesh is not None and pixels > 0 and on.any():
        K, w2c = g["K"][()].astype(np.float64), g["world_to_camera"][()].astype(np.float64)
        pts = []
        per_view = max(1, pixels // max(1, len(depth)))
        for i in range(len(depth)):
            p = back_project(depth[i], K, w2c[i], on[i])
            if len(p) > per_view:
                p = p[rng.choice(len(p), per_view, replace=False)]
            pts.append(p)
        pts = np.concatenate(pts)
        vertices, faces, tol = mesh
        d = unsigned_distance(vertices, faces, pts)
        far = float(np.mean(d > tol))
        if far > DEPTH_OUTLIERS:
            problems.append(f"{where}: {far:.1%} of back-projected depth pixels lie more "
                            f"than {tol:.3f} from the watertight mesh")
    return problems


def verify_dataset(out: str | Path, pixels: int = 2000, seed: int = 0) -> list[str]:
    """Every problem found in dataset ``out``, one line each (empty when consistent)."""
    out = Path(out)
    try:
        index = read_index(out)
    except ShardError as e:
        return [str(e)]
    problems: list[str] = []
    rng = np.random.default_rng(seed)
    if index.get("schema") != SCHEMA:
        problems.append(f"{out / 'index.json'}: schema {index.get('schema')!r}")
    listed = {s["path"]: s for s in index.get("shards", [])}
    by_shard: dict[str, list[str]] = {}
    for uid, o in index.get("objects", {}).items():
        for rel in [o.get("geometry")] + list(o.get("renders", {}).values()):
            if rel:
                by_shard.setdefault(rel, []).append(uid)
                if rel not in listed:
                    problems.append(f"{rel}: object {uid} points to a shard not listed in "
                                    f"index.json")
    good: set[str] = set()
    for rel, entry in sorted(listed.items()):
        path = out / rel
        if not path.is_file():
            problems.append(f"{rel}: shard missing")
            continue
        size = path.stat().st_size
        if size != entry.get("bytes"):
            problems.append(f"{rel}: {size} bytes, index.json says {entry.get('bytes')}")
        if file_sha256(path) != entry.get("sha256"):
            problems.append(f"{rel}: sha256 does not match index.json (corrupted or changed)")
            continue
        good.add(rel)
    meshes: dict[str, tuple] = {}
    # Geometry first, so renders can be checked against the watertight meshes.
    order = sorted(good, key=lambda r: (not r.startswith("geometry/"), r))
    for rel in order:
        try:
            f = h5py.File(out / rel, "r")
        except OSError as e:
            problems.append(f"{rel}: cannot open ({e})")
            continue
        with f:
            if f.attrs.get("schema") != SCHEMA:
                problems.append(f"{rel}: schema attribute {f.attrs.get('schema')!r}")
            in_file = set(json.loads(f.attrs.get("uids", "[]")))
            n_listed = listed[rel].get("objects")
            if n_listed is not None and n_listed != len(in_file):
                problems.append(f"{rel}: holds {len(in_file)} objects, index.json says "
                                f"{n_listed}")
            is_geometry = f.attrs.get("kind") == "geometry"
            for uid in sorted(by_shard.get(rel, [])):
                where = f"{rel}: object {uid}"
                grp = object_group(uid)
                if grp not in f:
                    problems.append(f"{where}: missing from the shard")
                    continue
                g = f[grp]
                if is_geometry:
                    ps = _check_geometry(g, where)
                    missing = [a for a in ("watertight_offset", "grid_spacing")
                               if a not in g.attrs]
                    if missing:  # the depth check's tolerance comes from the object itself
                        ps.append(f"{where}: attribute '{missing[0]}' missing (written by "
                                  f"the geometry stage; rebuild the object's geometry)")
                    if not ps:
                        tol = DEPTH_TOLERANCE + float(g.attrs["watertight_offset"]) \
                            + float(g.attrs["grid_spacing"])
                        meshes[uid] = (g["mesh_vertices"][()], g["mesh_faces"][()], tol)
                else:
                    ps = _check_render(g, where, meshes.get(uid), pixels, rng)
                problems.extend(ps)
    return problems


__all__ = ["verify_dataset", "DEPTH_TOLERANCE"]
