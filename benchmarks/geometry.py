"""Geometry stage benchmark (issue 3): seconds per mesh, per step, vs resolution and face count.

    PYTHONPATH=. python benchmarks/geometry.py [--fixtures DIR] [--repeat 3] [--json OUT]

Reports, for the car (02958343, 29K faces) and ship (04530566, 50K faces) fixtures:
- the whole stage and each step at the default config (resolution 256, 100K points each),
  wall and CPU seconds (the best of --repeat runs; CPU time is the fairer number on a
  machine shared with other jobs), and the fidelity diagnostics;
- growth with the grid resolution (128, 256, 512): watertight-step time, band nodes, marching
  cubes faces, peak RSS;
- growth with face count: the car subdivided (each triangle split in 4, same surface) to 2x,
  4x and 16x its faces, watertight step at 256.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from shapegen_data.config import GeometryConfig  # noqa: E402
from shapegen_data.geometry import compute_geometry  # noqa: E402
from shapegen_data.geometry.normalize import load_normalized  # noqa: E402
from shapegen_data.geometry.watertight import effective_offset, offset_surface  # noqa: E402

CAR = "shapenet/ShapeNetCore.v2/02958343/2cbe6850de4fa5a34a6a7ab072f22d7d/models/model_normalized.obj"
SHIP = "shapenet/ShapeNetCore.v2/04530566/5ab59d297f4534876dad87cc54a5dfee/models/model_normalized.obj"


def _fixtures(arg):
    for cand in (arg, os.environ.get("SHAPEGEN_FIXTURES"),
                 Path(__file__).resolve().parents[2] / "shared" / "fixtures",
                 "/work/shared/fixtures"):
        if cand and Path(cand).is_dir():
            return Path(cand)
    raise SystemExit("fixtures not found: pass --fixtures DIR")


def _timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def _rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def bench_stage(path, repeat):
    cfg = GeometryConfig()
    best = None
    for r in range(repeat):
        steps = {}
        (arrays, attrs), wall, cpu = _timed(
            lambda: compute_geometry(path, cfg, seed=0, uid="bench", timings=steps))
        if best is None or wall < best["wall"]:
            best = {"wall": wall, "cpu": cpu, "steps": steps}
    keys = ("mc_faces", "mesh_faces", "simplified", "simplify_max_error", "band_nodes",
            "fidelity_within_0_01", "fidelity_mean", "fidelity_p99", "mesh_genus")
    best["attrs"] = {k: attrs.get(k) for k in keys}
    return best


def bench_resolution(path, resolutions, repeat):
    mesh, _, _ = load_normalized(path)
    out = {}
    for res in resolutions:
        rows = []
        for _ in range(repeat):
            stats = {}
            _, wall, cpu = _timed(lambda: offset_surface(
                mesh.vertices, mesh.faces, effective_offset(0.003, res), res, stats=stats))
            rows.append((wall, cpu))
        wall, cpu = min(rows)
        out[res] = {"wall": wall, "cpu": cpu, "band_nodes": stats["band_nodes"],
                    "mc_faces": stats["mc_faces"], "peak_rss_mb": _rss_mb()}
    return out


def bench_faces(path, repeat):
    import trimesh  # noqa: PLC0415

    mesh, _, _ = load_normalized(path)
    out = {}
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    for level in range(3):
        rows = []
        for _ in range(repeat):
            _, wall, cpu = _timed(lambda: offset_surface(v, f, 0.003, 256))
            rows.append((wall, cpu))
        wall, cpu = min(rows)
        out[len(f)] = {"wall": wall, "cpu": cpu}
        v, f = trimesh.remesh.subdivide(v, f)
        if level == 1:  # jump to 16x
            v, f = trimesh.remesh.subdivide(v, f)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fixtures")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--resolutions", default="128,256,512")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    fix = _fixtures(args.fixtures)
    report = {"stage": {}, "resolution": {}, "faces": {}}
    for name, rel in (("car", CAR), ("ship", SHIP)):
        r = bench_stage(fix / rel, args.repeat)
        report["stage"][name] = r
        steps = " ".join(f"{k}={v:.2f}" for k, v in r["steps"].items() if k != "total")
        print(f"{name}: stage {r['wall']:.2f} s wall, {r['cpu']:.2f} s cpu at 256 | {steps}")
        print(f"  {r['attrs']}")
    resolutions = [int(x) for x in args.resolutions.split(",")]
    for name, rel in (("car", CAR), ("ship", SHIP)):
        rr = bench_resolution(fix / rel, resolutions, max(1, args.repeat - 1))
        report["resolution"][name] = rr
        for res, row in rr.items():
            print(f"{name} watertight @ {res}: {row['wall']:.2f} s wall, {row['cpu']:.2f} s cpu, "
                  f"band {row['band_nodes']} nodes, {row['mc_faces']} MC faces, "
                  f"peak RSS {row['peak_rss_mb']:.0f} MB")
    rf = bench_faces(fix / CAR, max(1, args.repeat - 1))
    report["faces"]["car"] = rf
    for nf, row in rf.items():
        print(f"car subdivided to {nf} faces: watertight @ 256 {row['wall']:.2f} s wall, "
              f"{row['cpu']:.2f} s cpu")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
