"""Read benchmark: random training samples per second from the shards against the same
content in the original per-file layout, read the original way; and bytes per object.

A training sample = one random view's rgb, depth, normal and mask, plus 2,048 random SDF
samples of the object. The original layout (one folder per object): a PNG per view for the
image, the normals and the segmentation, an EXR per view for depth, and one NPZ of SDF
samples, each opened per sample.

    .venv/bin/python benchmarks/read.py                   # builds a small dataset first
    .venv/bin/python benchmarks/read.py --dataset OUT     # an existing dataset
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from shapegen_data.shards import open_dataset  # noqa: E402


def build_small(out: Path, views: int, resolution: int) -> Path:
    from shapegen_data.pipeline import build_dataset
    tree = REPO / "shapegen_data" / "samples" / "shapenet" / "ShapeNetCore.v2"
    code = build_dataset(tree, out, scenes=("lrbg",), views=views, resolution=resolution,
                         samples=2, grid_resolution=128, echo=lambda s: None)
    assert code == 0, "benchmark build failed"
    return out


def write_original_layout(ds, scene: str, dst: Path) -> None:
    """Each object as the original wrote it: PNG/EXR files per view and an NPZ of samples."""
    import OpenEXR
    from PIL import Image
    for uid in ds.uids:
        d = dst / uid
        d.mkdir(parents=True, exist_ok=True)
        r = ds.renders(uid, scene)
        for i in range(r["rgb"].shape[0]):
            Image.fromarray(r["rgb"][i]).save(d / f"{i:02d}.png")
            n = r["normal"][i].astype(np.float32)
            Image.fromarray(((n + 1) / 2 * 255).round().astype(np.uint8)).save(
                d / f"{i:02d}_normal.png")
            Image.fromarray(r["mask"][i].astype(np.uint8) * 255).save(d / f"{i:02d}_seg.png")
            hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
            with OpenEXR.File(hdr, {"Z": r["depth"][i].astype(np.float32)}) as f:
                f.write(str(d / f"{i:02d}_depth.exr"))
        g = ds.geometry(uid, ("sdf_points", "sdf_values"))
        np.savez(d / "sdf.npz", points=g["sdf_points"], values=g["sdf_values"])


def read_original(dst: Path, uid: str, view: int, rng) -> None:
    import OpenEXR
    from PIL import Image
    d = dst / uid
    np.asarray(Image.open(d / f"{view:02d}.png").convert("RGB"))
    np.asarray(Image.open(d / f"{view:02d}_normal.png"))
    np.asarray(Image.open(d / f"{view:02d}_seg.png"))
    with OpenEXR.File(str(d / f"{view:02d}_depth.exr")) as f:
        f.channels()["Z"].pixels.copy()
    z = np.load(d / "sdf.npz")
    p, v = z["points"], z["values"]
    idx = rng.choice(len(p), 2048, replace=False)
    p[idx], v[idx]


def bench(fn, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, default=None)
    ap.add_argument("--scene", default="lrbg")
    ap.add_argument("--views", type=int, default=25)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--samples", type=int, default=300, help="samples to time per layout")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        out = args.dataset or build_small(tmp / "ds", args.views, args.resolution)
        ds = open_dataset(out)
        uids = [u for u in ds.uids if args.scene in ds.info(u).get("renders", {})]
        orig = tmp / "original"
        write_original_layout(ds, args.scene, orig)
        rng = np.random.default_rng(0)
        nviews = {u: ds.num_views(u, args.scene) for u in uids}

        def shard_sample():
            u = uids[rng.integers(len(uids))]
            ds.view(u, args.scene, int(rng.integers(nviews[u])))
            ds.sdf(u, 2048, rng)

        def orig_sample():
            u = uids[rng.integers(len(uids))]
            read_original(orig, u, int(rng.integers(nviews[u])), rng)

        for f in (shard_sample, orig_sample):  # warm the page cache for both
            bench(f, 20)
        sps_shard = bench(shard_sample, args.samples)
        sps_orig = bench(orig_sample, args.samples)
        idx = ds.index
        shard_bytes = sum(s["bytes"] for s in idx["shards"]
                          if s["path"].startswith("geometry/") or
                          s["path"].startswith(f"renders/{args.scene}/"))
        # The original kept the SDF samples, not the watertight mesh or surface points.
        orig_bytes = sum(p.stat().st_size for p in orig.rglob("*") if p.is_file())
        orig_files = sum(1 for p in orig.rglob("*") if p.is_file())
        n = len(uids)
        print(f"objects: {n}, views per object: {max(nviews.values())}, "
              f"resolution: {ds.view(uids[0], args.scene, 0)['rgb'].shape[0]} px")
        print(f"{'layout':<28}{'samples/s':>12}{'MB/object':>12}{'files/object':>14}")
        print(f"{'shards (geometry + render)':<28}{sps_shard:>12.1f}"
              f"{shard_bytes / n / 1e6:>12.2f}{'(shared)':>14}")
        print(f"{'original per-file':<28}{sps_orig:>12.1f}{orig_bytes / n / 1e6:>12.2f}"
              f"{orig_files / n:>14.0f}")
        print(f"speed-up: {sps_shard / sps_orig:.2f}x "
              "(shard bytes include the watertight mesh, surface and IoU points)")
        print(f"BENCH read: shards {sps_shard:.1f} samples/s | original per-file layout "
              f"{sps_orig:.1f} samples/s | {sps_shard / sps_orig:.2f}x")


if __name__ == "__main__":
    main()
