"""Read benchmark: random training samples per second from the shards against the same
content in the original per-file layout, read the original way; and bytes per object.

A training sample = one random view's rgb, depth, normal and mask, plus 2,048 random SDF
samples of the object (read as the trainer reads them: ``Dataset.sdf_draw`` before the view,
its rows after) (``--fields`` picks the image arrays: ``rgb,depth,mask`` is what the
trainer reads for its img input). The original layout (one folder per object): a PNG per
view for the image, the normals and the segmentation, an EXR per view for depth, and one NPZ
of SDF samples, each opened per sample.

Three layouts, timed in interleaved rounds (each round times every layout once, so load from
other processes hits them alike; min and median of the rounds are reported):

- ``shards``: this reader on shards with the packed per-view metadata (``view_meta``);
- ``shards_old``: the same reader on the same shards without ``view_meta`` (as written
  before it: the metadata read from its ten separate datasets);
- ``original``: the per-file layout.

Cold cache (the default): before each sample the files that sample reads are dropped from the
page cache (``posix_fadvise(DONTNEED)``, after a sync), and the reader runs without HDF5's
chunk cache, so every image and SDF byte comes from the disk, as in an epoch over a dataset
larger than memory; the reader keeps its files open, as a training worker does (what HDF5
has read of a file's structure stays). ``--reopen`` also closes the reader's files before
each sample (the structure read again from the disk too: the worst case, a file per sample).
``--warm`` reads with every cache warm. ``--first-touch`` forgets the reader's per-object metadata
before each sample (each object seen once, as in an epoch over many objects).

    .venv/bin/python benchmarks/read.py                   # builds a small dataset first
    .venv/bin/python benchmarks/read.py --dataset OUT     # an existing dataset
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from shapegen_data.shards import open_dataset, reader as shard_reader  # noqa: E402
from shapegen_data.shards.schema import VIEW_META  # noqa: E402
from shapegen_data.shards.writer import view_meta  # noqa: E402


def build_small(out: Path, views: int, resolution: int) -> Path:
    from shapegen_data.config import build_config
    from shapegen_data.pipeline import build_dataset
    tree = REPO / "shapegen_data" / "samples" / "shapenet" / "ShapeNetCore.v2"
    cfg = build_config(views=views, resolution=resolution, grid_resolution=128)
    code = build_dataset(tree, out, cfg, scenes=("lrbg",), samples=2, echo=lambda s: None)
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


def read_original(dst: Path, uid: str, view: int, rng, fields) -> None:
    import OpenEXR
    from PIL import Image
    d = dst / uid
    if "rgb" in fields:
        np.asarray(Image.open(d / f"{view:02d}.png").convert("RGB"))
    if "normal" in fields:
        np.asarray(Image.open(d / f"{view:02d}_normal.png"))
    if "mask" in fields:
        np.asarray(Image.open(d / f"{view:02d}_seg.png"))
    if "depth" in fields:
        with OpenEXR.File(str(d / f"{view:02d}_depth.exr")) as f:
            f.channels()["Z"].pixels.copy()
    z = np.load(d / "sdf.npz")
    p, v = z["points"], z["values"]
    idx = rng.choice(len(p), 2048, replace=False)
    p[idx], v[idx]


def original_files(dst: Path, uid: str, view: int, fields) -> list[Path]:
    d = dst / uid
    names = {"rgb": f"{view:02d}.png", "normal": f"{view:02d}_normal.png",
             "mask": f"{view:02d}_seg.png", "depth": f"{view:02d}_depth.exr"}
    return [d / names[k] for k in fields if k in names] + [d / "sdf.npz"]


def drop_cached(paths) -> None:
    """Drop the files' pages from the page cache (their bytes come from the disk next)."""
    for p in paths:
        fd = os.open(p, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def add_view_meta(out: Path) -> None:
    """Give every render group of dataset ``out`` its packed view_meta (a copy made from a
    build before view_meta existed gets what the writer now writes)."""
    for path in sorted((out / "renders").rglob("*.h5")):
        with h5py.File(path, "a") as f:
            for uid, g in f["objects"].items():
                if VIEW_META not in g:
                    packed = view_meta({k: g[k][()] for k in g.keys()})
                    if packed is not None:
                        g.create_dataset(VIEW_META, data=packed, track_times=False)


def strip_view_meta(out: Path) -> None:
    """Remove view_meta from every render group: shards as written before it."""
    for path in sorted((out / "renders").rglob("*.h5")):
        with h5py.File(path, "a") as f:
            for uid, g in f["objects"].items():
                if VIEW_META in g:
                    del g[VIEW_META]


def reopen_files(ds) -> None:
    """Close the reader's HDF5 files (page cache aside, HDF5 keeps chunks and metadata)."""
    for f in ds._files.values():
        if f.id.valid:
            f.close()
    ds._files.clear()
    ds._renders.clear()


#: docs/REPRODUCE.md's derived (not measured) SDFNet training rate on one GPU with --amp.
GPU_SAMPLES_PER_S = 1600


def loader_rate(ds, root: Path, uids, args, cold: bool) -> None:
    """Items/s of the trainer's ViewDataset in this process (what one DataLoader worker
    makes: a random view at 224 px, 2,048 SDF points in the 3-DOF frame), for the img input
    (rgb, depth, mask read) and the gt input (depth, normal, mask), interleaved rounds."""
    from shapegen_data.sdfnet.data import ViewDataset
    sets = {kind: ViewDataset(ds, uids, args.scene, input_kind=kind, coords="3dof",
                              n_points=2048, image_size=224) for kind in ("img", "gt")}
    rounds: dict[str, list[float]] = {k: [] for k in sets}
    draw = 0
    for _ in range(args.rounds):
        for kind, vd in sets.items():
            t0 = time.perf_counter()
            for _ in range(args.samples):
                draw += 1
                if cold:
                    u = uids[draw % len(uids)]
                    info = ds.info(u)
                    drop_cached([root / info["geometry"], root / info["renders"][args.scene]])
                vd[(draw % len(uids), draw)]
            rounds[kind].append(args.samples / (time.perf_counter() - t0))
    for kind, r in rounds.items():
        print(f"one loader worker, {kind} input: {np.median(r):.1f} items/s median "
              f"(min {min(r):.1f}, max {max(r):.1f}); a step at batch 128 taking T s needs "
              f"128 / (T x {np.median(r):.1f}) such workers: "
              f"{np.ceil(GPU_SAMPLES_PER_S / np.median(r)):.0f} at {GPU_SAMPLES_PER_S:,} "
              f"samples/s (T = {128 / GPU_SAMPLES_PER_S:.2f} s)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, default=None)
    ap.add_argument("--scene", default="lrbg")
    ap.add_argument("--views", type=int, default=25)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--samples", type=int, default=100, help="samples per layout per round")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--fields", default="rgb,depth,normal,mask")
    ap.add_argument("--warm", action="store_true", help="page cache and HDF5 caches warm")
    ap.add_argument("--loader", action="store_true",
                    help="also one DataLoader worker's items/s (the trainer's ViewDataset)")
    ap.add_argument("--first-touch", action="store_true",
                    help="forget each object's cached metadata before its sample (as in an "
                         "epoch over many objects, each seen once)")
    ap.add_argument("--reopen", action="store_true",
                    help="cold, and the shards reopened before each sample")
    args = ap.parse_args()
    fields = tuple(k for k in args.fields.split(",") if k)
    cold = not args.warm
    mode = "warm" if args.warm else ("cold, files reopened per sample" if args.reopen
                                     else "cold")
    if args.first_touch:
        mode += ", each object's metadata read afresh"
    if cold:  # no decompressed chunk is read twice from memory
        shard_reader.CHUNK_CACHE_BYTES = 0
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(dir=os.environ.get("READ_BENCH_TMP", "/var/tmp")) as tmp:
        tmp = Path(tmp)
        src = args.dataset or build_small(tmp / "built", args.views, args.resolution)
        new, old = tmp / "ds", tmp / "ds_old"
        shutil.copytree(src, new)
        shutil.copytree(src, old)
        add_view_meta(new)
        strip_view_meta(old)
        ds, ds_old = open_dataset(new), open_dataset(old)
        uids = [u for u in ds.uids if args.scene in ds.info(u).get("renders", {})]
        orig = tmp / "original"
        write_original_layout(ds, args.scene, orig)
        os.sync()  # written pages must be clean before they can be dropped
        rng = np.random.default_rng(0)
        nviews = {u: ds.num_views(u, args.scene) for u in uids}

        def shard_sample(reader, root):
            u = uids[rng.integers(len(uids))]
            info = reader.info(u)
            if args.first_touch:
                reader._renders.clear()
            if cold:
                if args.reopen:
                    reopen_files(reader)
                drop_cached([root / info["geometry"], root / info["renders"][args.scene]])
            v = int(rng.integers(nviews[u]))
            # as the trainer's ViewDataset reads: the SDF rows chosen (and the disk asked for
            # them) first, read after the view
            draw = reader.sdf_draw(u, 2048, rng)
            reader.view(u, args.scene, v, fields=fields)
            draw.read()

        def orig_sample():
            u = uids[rng.integers(len(uids))]
            v = int(rng.integers(nviews[u]))
            if cold:
                drop_cached(original_files(orig, u, v, fields))
            read_original(orig, u, v, rng, fields)

        layouts = {"shards": lambda: shard_sample(ds, new),
                   "shards_old": lambda: shard_sample(ds_old, old),
                   "original": orig_sample}
        for fn in layouts.values():  # imports, first opens
            for _ in range(5):
                fn()
        rounds: dict[str, list[float]] = {k: [] for k in layouts}
        for _ in range(args.rounds):
            for k, fn in layouts.items():
                t0 = time.perf_counter()
                for _ in range(args.samples):
                    fn()
                rounds[k].append(args.samples / (time.perf_counter() - t0))
        sps = {k: float(np.median(v)) for k, v in rounds.items()}
        ratio = np.asarray(rounds["shards"]) / np.asarray(rounds["original"])
        ratio_old = np.asarray(rounds["shards_old"]) / np.asarray(rounds["original"])
        shard_bytes = sum(s["bytes"] for s in ds.shards()
                          if s["path"].startswith("geometry/") or
                          s["path"].startswith(f"renders/{args.scene}/"))
        # The original kept the SDF samples, not the watertight mesh or surface points.
        orig_bytes = sum(p.stat().st_size for p in orig.rglob("*") if p.is_file())
        orig_files = sum(1 for p in orig.rglob("*") if p.is_file())
        n = len(uids)
        print(f"objects: {n}, views per object: {max(nviews.values())}, resolution: "
              f"{ds.view(uids[0], args.scene, 0)['rgb'].shape[0]} px, fields: "
              f"{','.join(fields)} + 2048 SDF samples, {mode} cache, "
              f"{args.rounds} interleaved rounds of {args.samples} samples, load average "
              f"{load:.1f} at start, {os.cpu_count()} CPUs")
        print(f"{'layout':<34}{'samples/s median':>18}{'min':>8}{'max':>8}{'MB/object':>11}")
        for k, label in (("shards", "shards (view_meta)"),
                         ("shards_old", "shards written before view_meta"),
                         ("original", "original per-file")):
            mb = (orig_bytes if k == "original" else shard_bytes) / n / 1e6
            print(f"{label:<34}{sps[k]:>18.1f}{min(rounds[k]):>8.1f}{max(rounds[k]):>8.1f}"
                  f"{mb:>11.2f}")
        print(f"original files per object: {orig_files / n:.0f}; shard bytes include the "
              "watertight mesh, surface and IoU points")
        if args.loader:
            loader_rate(ds, new, uids, args, cold)
        print(f"BENCH read: shards {sps['shards']:.1f} samples/s | original per-file layout "
              f"{sps['original']:.1f} samples/s | {np.median(ratio):.2f}x median of rounds "
              f"(min {ratio.min():.2f}x), old-layout shards {np.median(ratio_old):.2f}x; "
              f"{mode}, fields {','.join(fields)}, load {load:.1f}")


if __name__ == "__main__":
    main()
