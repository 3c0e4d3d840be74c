"""`shapegen verify OUT`: integrity and consistency checks of a dataset.

Checksums and sizes of every listed shard, the schema (datasets, shapes, dtypes), NaNs,
unit normals, the mask against the depth, and depth back-projected onto the watertight mesh
for a sample of pixels, shard by shard over a pool of processes. Each problem is one line
naming the shard and the object. The report also gives each render set's views, resolution
and scene, warns when render sets differ in view count or poses, and counts what it
checked.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import zlib
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import h5py
import numpy as np

from ..camera import back_project
from ..errors import ShardError
from ..fileio import file_sha256
from ..geometry.sdf import unsigned_distance
from .reader import open_dataset
from .schema import (GEOMETRY, GEOMETRY_ATTRS, GEOMETRY_DIR, RENDER_OTHER, RENDER_REQUIRED, RENDER_VIEWS,
                     VIEW_META, VIEW_META_PER_OBJECT,
                     SHARD_SCHEMA, check_shape, object_group)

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
    if VIEW_META in g:  # the packed copy a reader uses must say what the datasets say
        packed = g[VIEW_META][()]
        names = packed.dtype.names or ()
        for k in names:
            want = g[k][()] if k in g else None
            if k in VIEW_META_PER_OBJECT and want is not None:
                want = np.broadcast_to(want, (len(packed),) + want.shape)
            if want is None or not np.array_equal(packed[k], want):
                problems.append(f"{where}: {VIEW_META} field {k} disagrees with dataset {k}")
        if "world_to_camera" in g and len(packed) != len(g["world_to_camera"]):
            problems.append(f"{where}: {VIEW_META} has {len(packed)} rows for "
                            f"{len(g['world_to_camera'])} views")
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


@dataclass
class VerifyReport:
    """What ``verify`` found: ``problems`` (each one line naming the shard and the object;
    empty when consistent), ``warnings`` (render sets of the dataset that differ in view
    count or poses), per render set its ``render_sets[name]`` = {"scene", "views",
    "resolution", "objects"} (views and resolutions as found in the shards: sorted lists of
    the distinct values), and the counts checked: ``objects``, ``shards``, ``bytes``."""

    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    render_sets: dict[str, dict] = field(default_factory=dict)
    objects: int = 0
    shards: int = 0
    bytes: int = 0


def _check_shard(out: str, rel: str, entry: dict, uids: list[str], pixels: int, seed: int,
                 meshes_from: dict[str, str] | None) -> dict:
    """Check one listed shard: its size and checksum against the index, its schema, and
    each object the index places there. ``meshes_from``: for a render shard, uid -> the
    geometry shard of the objects whose geometry passed (their meshes check the depth).
    -> {"problems", "bytes", "good" (uids whose group passed), "views": uid -> (V, H, W,
    pose digest)}. Runs in a worker process; its random pixels depend on (seed, shard)."""
    root = Path(out)
    path = root / rel
    res: dict = {"problems": [], "bytes": 0, "good": [], "views": {}}
    problems = res["problems"]
    if not path.is_file():
        problems.append(f"{rel}: shard missing")
        return res
    size = path.stat().st_size
    res["bytes"] = size
    if size != entry.get("bytes"):
        problems.append(f"{rel}: {size} bytes, the index says {entry.get('bytes')}")
    if file_sha256(path) != entry.get("sha256"):
        problems.append(f"{rel}: sha256 does not match the index (corrupted or changed)")
        return res
    rng = np.random.default_rng([seed, zlib.crc32(rel.encode())])
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        problems.append(f"{rel}: cannot open ({e})")
        return res
    geometry_files: dict[str, h5py.File] = {}
    try:
        if f.attrs.get("schema") != SHARD_SCHEMA:
            problems.append(f"{rel}: schema attribute {f.attrs.get('schema')!r}")
        in_file = set(json.loads(f.attrs.get("uids", "[]")))
        n_listed = entry.get("objects")
        if n_listed is not None and n_listed != len(in_file):
            problems.append(f"{rel}: holds {len(in_file)} objects, the index says {n_listed}")
        is_geometry = f.attrs.get("kind") == "geometry"
        for uid in sorted(uids):
            where = f"{rel}: object {uid}"
            grp = object_group(uid)
            if grp not in f:
                problems.append(f"{where}: missing from the shard")
                continue
            g = f[grp]
            if is_geometry:
                ps = _check_geometry(g, where)
                missing = [a for a in ("watertight_offset", "grid_spacing") if a not in g.attrs]
                if missing:  # the depth check's tolerance comes from the object itself
                    ps.append(f"{where}: attribute '{missing[0]}' missing (written by the "
                              f"geometry stage; rebuild the object's geometry)")
            else:
                mesh = None
                geo = (meshes_from or {}).get(uid)
                if geo is not None:
                    if geo not in geometry_files:
                        geometry_files[geo] = h5py.File(root / geo, "r")
                    gg = geometry_files[geo][grp]
                    tol = DEPTH_TOLERANCE + float(gg.attrs["watertight_offset"]) \
                        + float(gg.attrs["grid_spacing"])
                    mesh = (gg["mesh_vertices"][()], gg["mesh_faces"][()], tol)
                ps = _check_render(g, where, mesh, pixels, rng)
                if "rgb" in g and "world_to_camera" in g:
                    v, h, w = g["rgb"].shape[:3]
                    digest = hashlib.sha1(np.ascontiguousarray(
                        g["world_to_camera"][()], np.float32).tobytes()).hexdigest()
                    res["views"][uid] = (int(v), int(h), int(w), digest)
            if not ps:
                res["good"].append(uid)
            problems.extend(ps)
    finally:
        f.close()
        for gf in geometry_files.values():
            gf.close()
    return res


def _run_checks(tasks: list[tuple], workers: int) -> list[dict]:
    if workers <= 1 or len(tasks) <= 1:
        return [_check_shard(*t) for t in tasks]
    with ProcessPoolExecutor(min(workers, len(tasks)),
                             mp_context=mp.get_context("spawn")) as pool:
        return list(pool.map(_check_shard, *zip(*tasks), chunksize=1))


def verify_report(out: str | Path, pixels: int = 2000, seed: int = 0, workers: int = 1
                  ) -> VerifyReport:
    """Check dataset ``out``: every listed shard (size, sha256, schema, each object's
    arrays; depth back-projected onto the watertight mesh), spread over ``workers``
    processes (geometry shards first, then render shards against their meshes), and the
    render sets against each other. The index is read through the database: objects per
    shard by an indexed query, never the whole index at once."""
    out = Path(out)
    rep = VerifyReport()
    try:
        ds = open_dataset(out)
    except ShardError as e:
        rep.problems.append(str(e))
        return rep
    with ds:
        listed = {s["path"]: s for s in ds.shards()}
        for uid, rel in ds._query(
                "SELECT o.uid, o.shard FROM object_shards o LEFT JOIN shards s "
                "ON s.path = o.shard WHERE s.path IS NULL ORDER BY o.uid, o.shard"):
            rep.problems.append(f"{rel}: object {uid} points to a shard not listed in the "
                                f"index")
        rep.objects = len(ds.objects)
        geo = sorted(r for r in listed if r.startswith(f"{GEOMETRY_DIR}/"))
        ren = sorted(r for r in listed if not r.startswith(f"{GEOMETRY_DIR}/"))
        members = {r: ds.shard_objects(r) for r in listed}
        results = _run_checks([(str(out), r, listed[r], members[r], pixels, seed, None)
                               for r in geo], workers)
        good_geometry: dict[str, str] = {}
        for r, res in zip(geo, results):
            good_geometry.update({u: r for u in res["good"]})
        tasks = [(str(out), r, listed[r], members[r], pixels, seed,
                  {u: good_geometry[u] for u in members[r] if u in good_geometry})
                 for r in ren]
        results += _run_checks(tasks, workers)
        views_by_set: dict[str, dict[str, tuple]] = {}
        for r, res in zip(geo + ren, results):
            rep.problems.extend(res["problems"])
            rep.bytes += res["bytes"]
            rep.shards += 1
            if res["views"]:
                name = listed[r].get("scene") or r.split("/")[1]
                views_by_set.setdefault(name, {}).update(res["views"])
        for name in ds.scenes:
            got = views_by_set.get(name, {})
            scene = ds.render_sets.get(name, {}).get("scene", {}).get("name", name)
            rep.render_sets[name] = {
                "scene": scene, "objects": len(got),
                "views": sorted({v[0] for v in got.values()}),
                "resolution": sorted({f"{v[2]}x{v[1]}" for v in got.values()})}
        rep.warnings = _compare_sets(views_by_set)
    return rep


def _compare_sets(views_by_set: dict[str, dict[str, tuple]]) -> list[str]:
    """One warning per pair of render sets whose shared objects differ in view count, and
    one per pair whose views were taken from other poses (paired sets share their poses)."""
    warnings = []
    names = sorted(views_by_set)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            shared = sorted(set(views_by_set[a]) & set(views_by_set[b]))
            va, vb = views_by_set[a], views_by_set[b]
            count = [u for u in shared if va[u][0] != vb[u][0]]
            poses = [u for u in shared if va[u][0] == vb[u][0] and va[u][3] != vb[u][3]]
            if count:
                u = count[0]
                warnings.append(f"render sets {a} and {b} differ in view count for "
                                f"{len(count)} of {len(shared)} objects (e.g. {u}: "
                                f"{va[u][0]} vs {vb[u][0]} views)")
            if poses:
                warnings.append(f"render sets {a} and {b} differ in poses for {len(poses)} "
                                f"of {len(shared)} objects (e.g. {poses[0]})")
    return warnings


def print_report(out: str | Path, rep: VerifyReport, echo: Callable[[str], None]) -> int:
    """Print ``rep`` (problems, then each render set, warnings and the counts); -> the
    exit status (1 if a problem was found)."""
    for p in rep.problems:
        echo(p)
    for name, r in sorted(rep.render_sets.items()):
        views = "/".join(map(str, r["views"])) or "no"
        res = "/".join(r["resolution"]) or "-"
        echo(f"render set {name}: scene {r['scene']}, {views} views, {res} px, "
             f"{r['objects']} objects")
    for w in rep.warnings:
        echo(f"warning: {w}")
    counts = (f"{rep.objects} objects, {rep.shards} shards, {rep.bytes / 1e6:.1f} MB "
              f"checked")
    if rep.problems:
        echo(f"verify: {len(rep.problems)} problem(s) in {out}; {counts}")
        return 1
    echo(f"verify: {out} is consistent; {counts}")
    return 0


def verify_dataset(out: str | Path, pixels: int = 2000, seed: int = 0, workers: int = 1
                   ) -> list[str]:
    """Every problem found in dataset ``out``, one line each (empty when consistent)."""
    return verify_report(out, pixels=pixels, seed=seed, workers=workers).problems


__all__ = ["verify_dataset", "verify_report", "print_report", "VerifyReport",
           "DEPTH_TOLERANCE"]
