"""How long `shapegen report` takes on a large dataset: a synthetic index of N objects (10,000
by default; boxes ray-cast without Blender, written through the shard writer) in shards of
128, two render sets, some failures; then the report of it, timed twice: with one object
page (the overview's pass over every object: counts, the shards' attributes, failures) and
with --pages object pages, so the cost of each part and the default sample's cost at a
million objects can be told apart.

    .venv/bin/python benchmarks/report.py [--objects 10000] [--pages 1000] [--views 6]
                                          [--resolution 128] [--workers 2]
                                          [--dir /tmp/report-bench] [--keep]

To keep generation and disk small, one template shard of 128 distinct objects is written per
kind and copied for the other shards with its groups renamed, so every object is a real,
separately stored group that the report reads and decodes in full.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from shapegen_data.camera import sample_views
from shapegen_data.config import CameraConfig, PoseConfig
from shapegen_data.report import ReportOptions, write_report
from synthetic import ray_cast_box
from shapegen_data.shards.index import write_index
from shapegen_data.shards.schema import SCHEMA, shard_name
from shapegen_data.shards.writer import ShardWriter

SHARD = 128
CATEGORIES = ("02691156", "02828884", "02933112", "02958343", "03001627", "03211117",
              "03636649", "03691459", "04090263", "04256520", "04379243", "04401088",
              "04530566")
SCENES = ("basic", "lrbg")


def _mesh(rng):
    import trimesh
    m = trimesh.creation.icosphere(subdivisions=4)  # 5,120 faces
    v = m.vertices * rng.uniform(0.2, 0.5, size=3)
    return v.astype(np.float32), m.faces.astype(np.int32)


def template(tmp: Path, views: int, resolution: int, surface: int) -> dict[str, Path]:
    """One geometry shard and one shard per scene, SHARD objects named t000..t127."""
    cam = CameraConfig(resolution=resolution)
    poses = PoseConfig(views=views, dof=3)
    paths = {"geometry": tmp / "geometry.h5", **{s: tmp / f"{s}.h5" for s in SCENES}}
    writers = {"geometry": ShardWriter(paths["geometry"], kind="geometry", key="bench")}
    for s in SCENES:
        writers[s] = ShardWriter(paths[s], kind="render", key="bench", scene=s, per_view=True)
    for j in range(SHARD):
        uid = f"t{j:03d}"
        rng = np.random.default_rng(j)
        mv, mf = _mesh(rng)
        sp = rng.normal(size=(surface, 3))
        sp = (sp / np.linalg.norm(sp, axis=1, keepdims=True) * 0.4).astype(np.float32)
        small = rng.uniform(-0.5, 0.5, size=(1000, 3)).astype(np.float32)
        writers["geometry"].add(uid, {
            "sdf_points": small, "sdf_values": small[:, 0].copy(), "surface_points": sp,
            "surface_normals": sp / 0.4, "iou_points": small, "iou_occupancy": small[:, 0] > 0,
            "mesh_vertices": mv, "mesh_faces": mf},
            {"dataset": "synthetic", "category": CATEGORIES[j % 13], "source_path": "",
             "source_sha256": "", "norm_center": [0.0, 0.0, 0.0], "norm_scale": 1.0,
             "fidelity_within_0_01": float(rng.uniform(0.8, 1.0)),
             "fidelity_mean": float(rng.uniform(0.001, 0.006)),
             "watertight_offset": 0.003, "mesh_faces": int(len(mf)),
             "source_faces": int(rng.integers(500, 200_000))})
        half = rng.uniform(0.15, 0.5, size=3)
        half = 0.5 * half / half.max()
        v = sample_views(0, uid, poses, cam)
        rgb, depth, normal, mask = [], [], [], []
        for w2c in v.world_to_camera:
            d, n, m = ray_cast_box(half, v.K, w2c, resolution)
            shade = 0.3 + 0.7 * np.clip(-n[..., 2], 0, 1)
            rgb.append(np.where(m[..., None], shade[..., None] * [200, 120, 80], 255)
                       .astype(np.uint8))
            depth.append(d), normal.append(n.astype(np.float16)), mask.append(m)
        arrays = {"rgb": np.stack(rgb), "depth": np.stack(depth), "normal": np.stack(normal),
                  "mask": np.stack(mask), "K": v.K.astype(np.float32),
                  "world_to_camera": v.world_to_camera.astype(np.float32),
                  "azimuth": v.azimuth.astype(np.float32),
                  "elevation": v.elevation.astype(np.float32),
                  "object_rotation": v.object_rotation.astype(np.float32)}
        for s in SCENES:
            writers[s].add(uid, arrays, {
                "lights": [{"type": "AREA", "location": [0, 0, 3.5], "strength": 400.0}] * views})
    for w in writers.values():
        w.close()
    return paths


def build(dest: Path, n: int, views: int, resolution: int, surface: int, failed: int) -> Path:
    import h5py as _h5  # only to rename the groups of the copied template shards
    t0 = time.perf_counter()
    tpl = template(dest / "tpl", views, resolution, surface)
    print(f"template shards: {time.perf_counter() - t0:.1f} s", flush=True)
    objects, shards, failures = {}, [], {}
    for k in range((n + SHARD - 1) // SHARD):
        count = min(SHARD, n - k * SHARD)
        uids = [f"obj{k * SHARD + j:06d}" for j in range(count)]
        for kind, src in tpl.items():
            rel = f"geometry/{shard_name(k)}" if kind == "geometry" else \
                f"renders/{kind}/{shard_name(k)}"
            p = dest / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, p)
            with _h5.File(p, "r+") as f:
                for j in range(SHARD):
                    if j < count:
                        f.move(f"objects/t{j:03d}", f"objects/{uids[j]}")
                    else:
                        del f[f"objects/t{j:03d}"]
                f.attrs["uids"] = json.dumps(uids)
            shards.append({"path": rel, "sha256": "", "bytes": p.stat().st_size,
                           "objects": count, "kind": "geometry" if kind == "geometry"
                           else "render"})
        for j, u in enumerate(uids):
            t = [float(x) for x in np.random.default_rng((k, j)).uniform(5, 40, len(SCENES))]
            # render timings where a build keeps them: the index entry (run-specific)
            objects[u] = {"dataset": "synthetic", "category": CATEGORIES[j % 13],
                          "model_id": u, "split": ("train", "train", "val", "test")[j % 4],
                          "geometry": f"geometry/{shard_name(k)}",
                          "renders": {s: f"renders/{s}/{shard_name(k)}" for s in SCENES},
                          "render_timing": {s: {"total_s": x, "cycles_s": 0.8 * x,
                                                "load_s": 0.05 * x}
                                            for s, x in zip(SCENES, t)}}
    for i in range(failed):
        u = f"failed{i:05d}"
        objects[u] = {"dataset": "synthetic", "category": CATEGORIES[i % 13], "model_id": u,
                      "split": "train"}
        failures[u] = {"geometry": {"error": f"{u}.obj: no faces", "key": "bench",
                                    "class": "input", "attempts": 1}}
    index = {"schema": SCHEMA, "config": {}, "config_hash": "bench", "objects": objects,
             "shards": shards, "failures": failures, "root": str(dest / "no-root"),
             "renders": {s: {"scene": {"name": s}, "scene_hash": "bench",
                             "poses": {"views": views}} for s in SCENES}}
    write_index(dest, index)  # the index database, as a build leaves it
    (dest / "failures.jsonl").write_text("".join(
        json.dumps({"uid": u, "stage": "geometry", "error": f["geometry"]["error"],
                    "class": "input", "attempts": 1}) + "\n" for u, f in failures.items()))
    shutil.rmtree(dest / "tpl")
    size = sum(s["bytes"] for s in shards)
    print(f"synthetic dataset: {len(objects)} objects ({n} built, {failed} failed), "
          f"{len(shards)} shards, {size / 1e9:.2f} GB, {views} views of {resolution} px per "
          f"scene, in {time.perf_counter() - t0:.1f} s", flush=True)
    return dest


def timed_report(ds: Path, dest: Path, pages: int, workers: int) -> dict:
    """One report of ``ds`` into ``dest`` with ``pages`` object pages: wall and CPU seconds
    (this process and its workers), peak memory of the main process and of the largest
    worker (MB), the report's size on disk (bytes), the exit status."""
    import os
    import resource
    shutil.rmtree(dest, ignore_errors=True)
    c0 = os.times()
    t0 = time.perf_counter()
    code = write_report(ds, dest, workers=workers, options=ReportOptions(objects=pages),
                        progress=True)
    wall = time.perf_counter() - t0
    c1 = os.times()
    # CPU seconds of this process and its worker processes: on a shared machine the wall
    # time depends on the other load, the CPU time hardly.
    cpu = (c1.user - c0.user) + (c1.system - c0.system) + (c1.children_user -
                                                           c0.children_user) + \
        (c1.children_system - c0.children_system)
    size = sum(p.stat().st_size for p in dest.rglob("*") if p.is_file())
    return {"wall": wall, "cpu": cpu, "bytes": size, "code": code,
            "rss_main": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "rss_worker": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024}


def main(argv=None) -> int:
    import os

    from shapegen_data.config import ReportOptions as _Options
    DEFAULT_OBJECTS = _Options().objects
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", type=int, default=10_000)
    ap.add_argument("--pages", type=int, default=1000,
                    help="Object pages in the second report (the first has one).")
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--surface-points", type=int, default=10_000)
    ap.add_argument("--failed", type=int, default=100)
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--dir", type=Path, default=Path("/tmp/shapegen-report-bench"))
    ap.add_argument("--keep", action="store_true", help="Keep the dataset and the report.")
    a = ap.parse_args(argv)
    if not 1 < a.pages <= a.objects:
        ap.error(f"--pages {a.pages}: expected 2 to --objects ({a.objects})")
    shutil.rmtree(a.dir, ignore_errors=True)
    ds = build(a.dir / "dataset", a.objects, a.views, a.resolution, a.surface_points, a.failed)
    n = a.objects + a.failed
    base = timed_report(ds, a.dir / "report-1", 1, a.workers)
    full = timed_report(ds, a.dir / "report", a.pages, a.workers)
    per_object = base["cpu"] / n  # the overview's pass, every object
    per_page = (full["cpu"] - base["cpu"]) / (a.pages - 1)
    page_bytes = (full["bytes"] - base["bytes"]) / (a.pages - 1)
    cores = max(os.cpu_count() or 1, 1)
    load = os.getloadavg()[0]
    for name, r, pages in (("overview only", base, 1), ("with pages", full, a.pages)):
        print(f"report of {n} objects, {pages} object pages ({name}): wall {r['wall']:.1f} s, "
              f"CPU {r['cpu']:.1f} s, report {r['bytes'] / 1e6:.1f} MB, peak memory "
              f"{r['rss_main']:.0f} MB (main) / {r['rss_worker']:.0f} MB (largest worker), "
              f"exit {r['code']}")
    print(f"per object (overview): {per_object * 1000:.2f} CPU ms; per object page: "
          f"{per_page * 1000:.1f} CPU ms and {page_bytes / 1e3:.0f} kB; load average "
          f"{load:.1f} on {cores} cores")
    for cores_1m in (8, cores):
        cpu_1m = 1_000_000 * per_object + DEFAULT_OBJECTS * per_page
        print(f"a 1M-object report at the default {DEFAULT_OBJECTS} pages, estimated: "
              f"{cpu_1m / 60:.1f} CPU min ({cpu_1m / 60 / cores_1m:.1f} min on {cores_1m} "
              f"idle cores), {(DEFAULT_OBJECTS * page_bytes) / 1e9:.2f} GB of pages "
              f"(the index's own memory aside)")
    print(f"BENCH report: {n} objects, {a.pages} pages in {full['wall']:.1f} s wall, "
          f"{per_page * 1000:.1f} CPU ms per page, {per_object * 1000:.2f} CPU ms per object "
          f"in the overview | no baseline (the original wrote no report)")
    if not a.keep:
        shutil.rmtree(a.dir, ignore_errors=True)
    return max(base["code"], full["code"])


if __name__ == "__main__":
    sys.exit(main())
