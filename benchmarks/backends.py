"""Backends benchmark: wall time of the same small build through the local executor, a local
Ray cluster and submitit's local executor (SLURM stand-in), and the arrays compared.

    .venv/bin/python benchmarks/backends.py [--objects 3] [--views 4] [--resolution 64]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from shapegen_data.config import build_config  # noqa: E402
from shapegen_data.pipeline import build_dataset  # noqa: E402
from shapegen_data.shards import open_dataset  # noqa: E402

FIXTURES = REPO.parent / "shared" / "fixtures" / "shapenet" / "ShapeNetCore.v2"
SAMPLES = REPO / "shapegen_data" / "samples" / "shapenet" / "ShapeNetCore.v2"


def arrays(out: Path) -> dict:
    ds = open_dataset(out)
    res = {}
    for u in ds.uids:
        for k, v in ds.geometry(u).items():
            if k != "attrs":
                res[("g", u, k)] = v
        for s in ds.info(u)["renders"]:
            for k, v in ds.renders(u, s).items():
                if k != "attrs":
                    res[("r", s, u, k)] = v
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", type=int, default=3)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--samples", type=int, default=8)
    args = ap.parse_args()
    root = FIXTURES if FIXTURES.is_dir() else SAMPLES
    cfg = build_config(views=args.views, resolution=args.resolution, grid_resolution=128,
                       sdf_points=20_000, surface_points=20_000, iou_points=20_000,
                       shard_size=1)
    opts = dict(source="shapenet", scenes=("basic",), samples=args.samples,
                limit=args.objects, echo=lambda s: None)
    times, outs = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, kw in [("local", {}),
                         ("ray (local cluster)", {"executor": "ray"}),
                         ("slurm (submitit local)", {"executor": "slurm", "executor_options":
                                                     {"cluster": "local", "poll_s": 0.5}})]:
            out = Path(tmp) / name.split()[0]
            t0 = time.perf_counter()
            code = build_dataset(root, out, cfg, **opts, **kw)
            times[name] = time.perf_counter() - t0
            assert code == 0, f"{name} build failed"
            outs[name] = out
        ref = arrays(outs["local"])
        same = {n: all(np.array_equal(ref[k], v) for k, v in arrays(o).items())
                and arrays(o).keys() == ref.keys() for n, o in outs.items()}
        print(f"{args.objects} objects, geometry at 128 + basic renders ({args.views} views, "
              f"{args.resolution} px, {args.samples} samples), shard size 1")
        print(f"{'backend':<26}{'wall s':>8}{'s/object':>10}  identical to local")
        for n, t in times.items():
            print(f"{n:<26}{t:>8.1f}{t / args.objects:>10.1f}  {same[n]}")
        loc = times["local"]
        print("BENCH backends: " + " | ".join(
            f"{n} {t / args.objects:.1f} s/object ({t / loc:.2f}x local, identical {same[n]})"
            for n, t in times.items()))
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
