"""How long `shapegen report` takes on a large dataset: a synthetic index of N objects (10,000
by default; boxes ray-cast without Blender, written through the shard writer) in shards of
128, two render sets, some failures; then the report of all of it, timed.

    .venv/bin/python benchmarks/report.py [--objects 10000] [--views 6] [--resolution 128]
                                          [--workers 2] [--dir /tmp/report-bench] [--keep]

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
from shapegen_data.sdfnet.synthetic import ray_cast_box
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
            t = float(rng.uniform(5, 40))
            writers[s].add(uid, arrays, {
                "timing": {"total_s": t, "cycles_s": 0.8 * t, "load_s": 0.05 * t},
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
            objects[u] = {"dataset": "synthetic", "category": CATEGORIES[j % 13],
                          "model_id": u, "split": ("train", "train", "val", "test")[j % 4],
                          "geometry": f"geometry/{shard_name(k)}",
                          "renders": {s: f"renders/{s}/{shard_name(k)}" for s in SCENES}}
    for i in range(failed):
        u = f"failed{i:05d}"
        objects[u] = {"dataset": "synthetic", "category": CATEGORIES[i % 13], "model_id": u,
                      "split": "train"}
        failures[u] = {"geometry": {"error": f"{u}.obj: no faces", "key": "bench"}}
    index = {"schema": SCHEMA, "config": {}, "config_hash": "bench", "objects": objects,
             "shards": shards, "failures": failures, "root": str(dest / "no-root"),
             "renders": {s: {"scene": {"name": s}, "scene_hash": "bench"} for s in SCENES}}
    write_index(dest, index)
    (dest / "failures.jsonl").write_text("".join(
        json.dumps({"uid": u, "stage": "geometry", "error": f["geometry"]["error"],
                    "class": "input", "attempts": 1}) + "\n" for u, f in failures.items()))
    shutil.rmtree(dest / "tpl")
    size = sum(s["bytes"] for s in shards)
    print(f"synthetic dataset: {len(objects)} objects ({n} built, {failed} failed), "
          f"{len(shards)} shards, {size / 1e9:.2f} GB, {views} views of {resolution} px per "
          f"scene, in {time.perf_counter() - t0:.1f} s", flush=True)
    return dest


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", type=int, default=10_000)
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--surface-points", type=int, default=10_000)
    ap.add_argument("--failed", type=int, default=100)
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--dir", type=Path, default=Path("/tmp/shapegen-report-bench"))
    ap.add_argument("--keep", action="store_true", help="Keep the dataset and the report.")
    a = ap.parse_args(argv)
    shutil.rmtree(a.dir, ignore_errors=True)
    ds = build(a.dir / "dataset", a.objects, a.views, a.resolution, a.surface_points, a.failed)
    import os
    c0 = os.times()
    t0 = time.perf_counter()
    code = write_report(ds, a.dir / "report", workers=a.workers, options=ReportOptions(),
                        progress=True)
    dt = time.perf_counter() - t0
    c1 = os.times()
    # CPU seconds of this process and its worker processes: on a shared machine the wall
    # time depends on the other load, the CPU time hardly.
    cpu = (c1.user - c0.user) + (c1.system - c0.system) + (c1.children_user -
                                                           c0.children_user) + \
        (c1.children_system - c0.children_system)
    size = sum(p.stat().st_size for p in (a.dir / "report").rglob("*") if p.is_file())
    load = os.getloadavg()[0]
    print(f"report of {a.objects + a.failed} objects: wall {dt:.1f} s ({dt / 60:.1f} min), "
          f"CPU {cpu:.1f} s ({cpu / a.objects * 1000:.1f} ms per object; "
          f"{cpu / 60 / max(os.cpu_count() or 1, 1):.1f} min on {os.cpu_count()} idle cores), "
          f"load average {load:.1f}; report {size / 1e9:.2f} GB, exit {code}")
    print(f"BENCH report: {a.objects + a.failed} objects in {dt:.1f} s wall, "
          f"{cpu / a.objects * 1000:.1f} CPU ms per object | no baseline (the original wrote "
          f"no report)")
    if not a.keep:
        shutil.rmtree(a.dir, ignore_errors=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
