"""Geometry stage on large glTF scenes (issue 27): what the face limit buys.

    PYTHONPATH=. python benchmarks/gltf_geometry.py [--subdivisions 7,8] [--json OUT]

Each scene is three instances (three nodes) of an icosphere of ``subdivisions`` (327,680
faces at 7, 1,310,720 at 8), written as a GLB, and goes through ``compute_geometry`` with the
default GeometryConfig (256^3 grid, 100K points each): at 7 (983,040 faces) the whole scene
is under the default ``gltf_face_limit`` (1,000,000); at 8 (3,932,160 faces) it is simplified
to the limit for the watertight step. The baseline is the larger scene with the limit raised
above its size (what the stage did before the limit existed), in the same run. Seconds are
wall seconds on this machine, per step (load includes the simplification).
The last line ("BENCH ...") is the figure beside its baseline, for ``make bench``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import trimesh

from shapegen_data.config import GeometryConfig
from shapegen_data.geometry import compute_geometry


def scene(sub: int, out: Path) -> Path:
    sc = trimesh.Scene()
    sphere = trimesh.creation.icosphere(subdivisions=sub)
    for k in range(3):
        sc.add_geometry(sphere, node_name=f"n{k}",
                        transform=trimesh.transformations.translation_matrix([1.5 * k, 0, 0]))
    path = out / f"spheres-{sub}.glb"
    sc.export(str(path))
    return path


def run(path: Path, cfg: GeometryConfig) -> dict:
    t: dict = {}
    start = time.perf_counter()
    _, attrs = compute_geometry(path, cfg, seed=0, uid="bench", timings=t)
    return {"seconds": time.perf_counter() - start, "faces": attrs["source_faces"],
            "simplified_to": attrs.get("source_faces_simplified"),
            "steps": {k: round(v, 2) for k, v in t.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--subdivisions", default="7,8")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    subs = [int(s) for s in args.subdivisions.split(",")]
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for sub in subs:
            p = scene(sub, Path(tmp))
            rows[f"limit-{sub}"] = r = run(p, GeometryConfig())
            print(f"{r['faces']:>10,} faces, default limit: {r['seconds']:6.1f} s  "
                  f"(simplified to {r['simplified_to']}) {r['steps']}", flush=True)
        big = max(subs)
        p = scene(big, Path(tmp))
        rows["nolimit"] = r = run(p, GeometryConfig(gltf_face_limit=100_000_000))
        print(f"{r['faces']:>10,} faces, no limit:      {r['seconds']:6.1f} s  {r['steps']}",
              flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    lim = rows[f"limit-{big}"]
    print(f"BENCH gltf_geometry: ours {lim['seconds']:.1f} s for {lim['faces']:,} faces "
          f"(simplified to {lim['simplified_to'] or lim['faces']:,}) | no face limit "
          f"{rows['nolimit']['seconds']:.1f} s")


if __name__ == "__main__":
    main()
