"""One table of the figures that matter on a GPU machine (run by benchmarks/gpu.sh).

    .venv/bin/python benchmarks/gpu_table.py [--json OUT] [--budget-s 450]
    GPU_BENCH_TINY=1 .venv/bin/python benchmarks/gpu_table.py     # tiny sizes (CPU test)

Rows, each measured in this run on this machine (a row that cannot run here says why):
- Cycles views/s, Basic and LRBg, 256 px, 25 samples, every output (RGB, depth, normals,
  masks), on the bundled sample meshes, OPTIX then CUDA (rendered with device 'gpu', the
  worker picks OPTIX first; a CUDA-only row needs the render code to offer the choice, see
  SHAPEGEN_CYCLES_BACKEND below). Includes the render worker's start.
- geometry stage objects/s with every CPU core (pool of one process per core), the bundled
  meshes under random rotations and scales, default geometry settings.
- SDFNet trainer steps/s and samples/s, batch 128, 2,048 points, on the real shards written
  above (LRBg renders), AMP on then off (off needs TrainConfig.amp; skipped without it).
- data loader samples/s of one worker (the same ViewDataset as the trainer, batch 128) beside
  what one training step consumes (samples/s of the AMP-on row): workers needed = ratio.
- eval seconds per object at 64 and 256 cells (marching-cubes grid), with the checkpoint
  of the training row.

GPU_BENCH_TINY=1 shrinks everything (32 px, 2 samples, 2 views, batch 4, 64 points, grids
of 16 and 32 cells, the CPU) so the script's every path runs in a few minutes on a laptop;
the figures are then only a check that it works, not measurements.
Offline (``gpu.sh --no-install``, the Python it is given): a section whose packages are
missing says so in one line and is skipped (Cycles without bpy; see NEEDS); without Cycles the
trainer, loader and eval rows run on synthetic shards (ray-cast boxes written through the
shard writer, the same reader and trainer). The package code these rows use runs on numpy 2.

SHAPEGEN_CYCLES_BACKEND (OPTIX or CUDA) is set for each render row; the render worker honours
it only if render/blender.py reads it (otherwise the CUDA row repeats the first backend found
and says so).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

TINY = os.environ.get("GPU_BENCH_TINY", "") not in ("", "0")
SAMPLES_ROOT = REPO / "shapegen_data" / "samples" / "shapenet" / "ShapeNetCore.v2"

S = dict(  # sizes: the issue's, or tiny for the CPU test
    views=2 if TINY else 25, resolution=32 if TINY else 256, samples=2 if TINY else 25,
    geometry_objects=3 if TINY else 0, batch=4 if TINY else 128, points=64 if TINY else 2048,
    image_size=64 if TINY else 224, steps=3 if TINY else 30, warmup=1 if TINY else 5,
    loader_batches=2 if TINY else 8, eval_cells=(16, 32) if TINY else (64, 256),
    eval_objects=1 if TINY else 3, grid=32 if TINY else 256,
    sdf_points=2000 if TINY else 100_000)


#: What each section imports beyond numpy, h5py and the standard library (a section whose
#: packages are missing is skipped with one line; gpu_wheels.sh downloads them, 47 MB). As
#: measured by importing each row's modules: the trainer and loader need trimesh and tomli_w
#: only for the synthetic shards (no Cycles); eval loads geometry.distance (igl, which
#: imports scipy) and the geometry package (manifold3d); pykdtree is optional (cKDTree else).
NEEDS = {
    "shards": ("trimesh", "scipy", "skimage", "igl", "manifold3d", "fast_simplification",
               "tomli_w"),
    "render": ("bpy",),
    "geometry": ("trimesh", "scipy", "skimage", "igl", "manifold3d", "fast_simplification",
                 "tomli_w"),
    "train": ("torch", "trimesh", "tomli_w"),
    "loader": ("torch", "trimesh", "tomli_w"),
    "eval": ("torch", "trimesh", "scipy", "skimage", "igl", "manifold3d", "tomli_w"),
}


def missing(name: str) -> list[str]:
    """The packages section ``name`` needs that this Python cannot import."""
    import importlib.util  # noqa: PLC0415
    return [m for m in NEEDS.get(name, ()) if importlib.util.find_spec(m) is None]


def skip_if_missing(table: "Table", name: str) -> bool:
    """True (and one 'skipped' line) when section ``name``'s packages are missing."""
    gone = missing(name)
    if gone:
        table.add(name, "skipped", None, "", f"missing: {', '.join(gone)}")
    return bool(gone)


def cuda_available() -> bool:
    try:
        import torch  # noqa: PLC0415
        return bool(torch.cuda.is_available())
    except ImportError:
        return False


def gpu_count() -> int:
    try:
        from shapegen_data.render.devices import count_gpus  # noqa: PLC0415
        return count_gpus()
    except ImportError:  # the render package's imports missing: ask torch
        try:
            import torch  # noqa: PLC0415
            return torch.cuda.device_count()
        except ImportError:
            return 0


class Table:
    def __init__(self):
        self.rows: list[dict] = []

    def add(self, section: str, what: str, value, unit: str, note: str = ""):
        self.rows.append({"section": section, "what": what, "value": value, "unit": unit,
                          "note": note})
        v = "-" if value is None else (f"{value:.3f}" if isinstance(value, float) else value)
        print(f"  [{section}] {what}: {v} {unit} {note}".rstrip(), flush=True)

    def print(self):
        w1 = max(len(r["section"]) for r in self.rows)
        w2 = max(len(r["what"]) for r in self.rows)
        print()
        print(f"{'section':<{w1}}  {'measure':<{w2}}  {'value':>10}  unit")
        print("-" * (w1 + w2 + 40))
        for r in self.rows:
            v = r["value"]
            v = "skipped" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))
            print(f"{r['section']:<{w1}}  {r['what']:<{w2}}  {v:>10}  {r['unit']}"
                  + (f"  ({r['note']})" if r["note"] else ""))


def section(table: Table, name: str, fn, *args):
    t0 = time.perf_counter()
    try:
        return fn(table, *args)
    except Exception as e:  # noqa: BLE001 - one failed section must not hide the others
        traceback.print_exc()
        table.add(name, "failed", None, "", f"{type(e).__name__}: {str(e)[:120]}")
    finally:
        print(f"  ({name}: {time.perf_counter() - t0:.0f} s)", flush=True)


# ------------------------------------------------------------------------------ sections
def synthetic_shards(table: Table, work: Path) -> tuple[Path, str]:
    """Real shards without Blender or the geometry stage (an offline GPU node): ray-cast
    boxes written through the shard writer (benchmarks/synthetic.py), the trainer's input as a
    real dataset on disk; the figures are those of the trainer, loader and eval on them."""
    from synthetic import SyntheticDataset  # noqa: PLC0415

    t0 = time.perf_counter()
    n = 4 if TINY else 32
    out = SyntheticDataset(n, views=S["views"], resolution=S["resolution"], dof=3,
                           sdf_points=S["sdf_points"], surface_points=S["sdf_points"],
                           scene="synthetic").write(work / "synthetic")
    table.add("shards", "synthetic boxes (no Blender or geometry)", time.perf_counter() - t0,
              "s", f"{n} objects, {S['views']} views, {S['resolution']} px")
    return out, "synthetic"


def build_shards(table: Table, work: Path) -> Path:
    """Geometry of the bundled meshes (the real shards every other row reads)."""
    from shapegen_data.config import build_config  # noqa: PLC0415
    from shapegen_data.pipeline import build_dataset  # noqa: PLC0415

    out = work / "dataset"
    t0 = time.perf_counter()
    cfg = build_config(views=S["views"], resolution=S["resolution"],
                       sdf_points=S["sdf_points"], surface_points=S["sdf_points"],
                       iou_points=S["sdf_points"], grid_resolution=S["grid"])
    code = build_dataset(SAMPLES_ROOT, out, cfg, source="shapenet", stages="geometry",
                         split=None, echo=lambda s: None)
    if code != 0:
        raise RuntimeError(f"geometry build of the bundled samples exited {code}")
    table.add("shards", "bundled meshes, geometry", time.perf_counter() - t0, "s",
              "3 objects")
    return out


def render_rows(table: Table, dataset: Path):
    from shapegen_data.config import build_config  # noqa: PLC0415
    from shapegen_data.pipeline import render_dataset  # noqa: PLC0415

    gpus = gpu_count()
    device = "gpu" if gpus else "cpu"
    backends = ("OPTIX", "CUDA") if gpus else ("CPU",)
    n_obj = 3
    for preset in ("basic", "lrbg"):
        for backend in backends:
            name = f"{preset}_{backend.lower()}"
            env_before = os.environ.get("SHAPEGEN_CYCLES_BACKEND")
            os.environ["SHAPEGEN_CYCLES_BACKEND"] = backend
            try:
                t0 = time.perf_counter()
                code = render_dataset(dataset, build_config(device=device), scene=preset,
                                      name=name, samples=S["samples"], echo=lambda s: None)
                dt = time.perf_counter() - t0
            finally:
                if env_before is None:
                    os.environ.pop("SHAPEGEN_CYCLES_BACKEND", None)
                else:
                    os.environ["SHAPEGEN_CYCLES_BACKEND"] = env_before
            if code != 0:
                table.add("render", f"{preset} {backend}", None, "views/s", f"exit {code}")
                continue
            used = _render_device(dataset, name)
            note = f"{S['resolution']} px, {S['samples']} samples, {n_obj}x{S['views']} views"
            if used:
                note += f", {used}"
            table.add("render", f"{preset} {backend}", n_obj * S["views"] / dt, "views/s", note)
    # LRBg renders named 'lrbg' for the trainer
    if gpus:
        src = dataset / "renders" / "lrbg_optix"
    else:
        src = dataset / "renders" / "lrbg_cpu"
    return src


def _render_device(dataset: Path, name: str) -> str:
    """The device line the render worker logged, if any."""
    logs = sorted((dataset / "logs").glob(f"blender-{name}-*.log"))
    for p in logs:
        for line in p.read_text(errors="replace").splitlines():
            if "render device:" in line:
                return line.split("render device:", 1)[1].strip()
    return ""


def geometry_row(table: Table, work: Path):
    from long_build import write_objects  # noqa: PLC0415

    from shapegen_data.config import build_config  # noqa: PLC0415
    from shapegen_data.pipeline import build_dataset  # noqa: PLC0415
    from shapegen_data.pipeline.executors import cpu_count  # noqa: PLC0415

    cores = cpu_count()
    n = S["geometry_objects"] or 4 * cores
    src = work / "geometry_meshes"
    write_objects(src, n, seed=1, bases_from=SAMPLES_ROOT)
    t0 = time.perf_counter()
    cfg = build_config(sdf_points=S["sdf_points"], surface_points=S["sdf_points"],
                       iou_points=S["sdf_points"], grid_resolution=S["grid"])
    code = build_dataset(src, work / "geometry_only", cfg, source="folder", stages="geometry",
                         echo=lambda s: None)
    dt = time.perf_counter() - t0
    if code != 0:
        raise RuntimeError(f"geometry build exited {code}")
    table.add("geometry", f"stage on {cores} cores", n / dt, "objects/s",
              f"{n} objects, grid {S['grid']}, pool start included")


def _train(dataset: Path, renders: str, run: Path, amp: bool | None):
    from shapegen_data.sdfnet.checkpoint import read_log  # noqa: PLC0415
    from shapegen_data.sdfnet.train import TrainConfig, train  # noqa: PLC0415

    kw = {}
    if amp is not None:
        kw["amp"] = amp
    cfg = TrainConfig(task="sdfnet", dataset=str(dataset), renders=renders, subset="all",
                      steps=S["warmup"] + S["steps"], batch_size=S["batch"],
                      points=S["points"], image_size=S["image_size"], input_kind="img",
                      workers=min(8, os.cpu_count() or 1), device="auto", log_every=1,
                      val_every=0, checkpoint_every=10**9, **kw)
    train(cfg, run, echo=lambda *_: None, progress=False)
    log = [r for r in read_log(run) if r["step"] > S["warmup"]]
    step = sum(r["step_time"] for r in log)
    return len(log) / step, len(log) * S["batch"] / step, sum(r["data_time"] for r in log) / step


def train_rows(table: Table, dataset: Path, renders: str, work: Path) -> Path | None:
    import dataclasses  # noqa: PLC0415

    from shapegen_data.sdfnet.train import TrainConfig  # noqa: PLC0415

    has_amp = "amp" in {f.name for f in dataclasses.fields(TrainConfig)}
    dev = "cuda" if cuda_available() else "cpu"
    run = work / "run_amp"
    sps, samples, wait = _train(dataset, renders, run, True if has_amp else None)
    amp_note = "AMP on" if dev == "cuda" else "CPU: no AMP"
    table.add("train", f"{amp_note}, batch {S['batch']}, {S['points']} pts", sps, "steps/s",
              f"{dev}, data wait {100 * wait:.0f}%")
    table.add("train", f"{amp_note}, batch {S['batch']}, {S['points']} pts", samples,
              "samples/s", dev)
    if has_amp:
        sps2, samples2, wait2 = _train(dataset, renders, work / "run_fp32", False)
        table.add("train", f"AMP off, batch {S['batch']}, {S['points']} pts", sps2, "steps/s",
                  f"{dev}, data wait {100 * wait2:.0f}%")
        table.add("train", f"AMP off, batch {S['batch']}, {S['points']} pts", samples2,
                  "samples/s", dev)
    else:
        table.add("train", "AMP off", None, "steps/s",
                  "TrainConfig has no 'amp' switch: the trainer always uses AMP on CUDA")
    return run, samples


def loader_row(table: Table, dataset: Path, renders: str, step_samples_per_s: float):
    import torch  # noqa: PLC0415
    from torch.utils.data import DataLoader  # noqa: PLC0415

    from shapegen_data.sdfnet.data import ViewDataset, open_reader, select_uids  # noqa: PLC0415

    reader = open_reader(dataset)
    uids = select_uids(reader, "all", renders)
    ds = ViewDataset(str(dataset), uids, renders, input_kind="img", coords="3dof",
                     n_points=S["points"], image_size=S["image_size"])
    rng = np.random.default_rng(0)
    n_views = 2 if TINY else S["views"]
    batches = [[(int(rng.integers(len(uids))), int(rng.integers(1 << 30)))
                for _ in range(S["batch"])] for _ in range(S["loader_batches"] + 1)]
    loader = DataLoader(ds, batch_sampler=batches, num_workers=1)
    it = iter(loader)
    next(it)  # the worker's start and first batch
    t0 = time.perf_counter()
    n = 0
    for b in it:
        n += len(b["index"])
    dt = time.perf_counter() - t0
    per_worker = n / dt
    del it, loader
    torch.cuda.empty_cache() if torch.cuda.is_available() else None
    table.add("loader", "one worker", per_worker, "samples/s",
              f"batch {S['batch']}, {S['points']} pts, {S['image_size']} px, {n_views} views")
    if step_samples_per_s:
        table.add("loader", "workers the step needs", step_samples_per_s / per_worker,
                  "workers", f"step consumes {step_samples_per_s:.1f} samples/s")


def eval_rows(table: Table, run: Path, dataset: Path, renders: str):
    from shapegen_data.sdfnet.evaluate import evaluate  # noqa: PLC0415

    for cells in S["eval_cells"]:
        t0 = time.perf_counter()
        res = evaluate(run, dataset, renders=renders, subset="all", resolution=cells,
                       limit=S["eval_objects"], device="auto", progress=False,
                       pred_points=20_000 if TINY else 300_000,
                       iou_points=2_000 if TINY else 100_000)
        n = len(res["objects"])
        table.add("eval", f"{cells} cells", (time.perf_counter() - t0) / max(n, 1),
                  "s/object", f"{n} objects, model load included")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write the table here as JSON")
    ap.add_argument("--work", help="work folder (default: a temporary one, removed)")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="gpu_bench_"))
    work.mkdir(parents=True, exist_ok=True)
    table = Table()
    gpus = gpu_count()
    print(f"gpu benchmark: {gpus} NVIDIA GPU(s), CUDA for torch: {cuda_available()}, "
          f"{os.cpu_count()} CPU(s){', TINY sizes' if TINY else ''}", flush=True)
    if not gpus:
        print("  no GPU here: the render rows run on the CPU, the trainer on the CPU "
              "(figures are not GPU figures)", flush=True)
    try:
        dataset, lrbg = None, None
        if not skip_if_missing(table, "shards"):
            dataset = section(table, "shards", build_shards, work)
        if dataset is not None and not skip_if_missing(table, "render"):
            src = section(table, "render", render_rows, dataset)
            if src is not None and src.exists():
                lrbg = src.name
        if not skip_if_missing(table, "geometry"):
            section(table, "geometry", geometry_row, work)
        if not lrbg and not missing("train"):  # no Cycles here: the trainer on synthetic shards
            made = section(table, "shards", synthetic_shards, work)
            if made:
                dataset, lrbg = made
        run, step_samples = None, 0.0
        if dataset is not None and lrbg:
            if not skip_if_missing(table, "train"):
                out = section(table, "train", train_rows, dataset, lrbg, work)
                if out:
                    run, step_samples = out
            if not skip_if_missing(table, "loader"):
                section(table, "loader", loader_row, dataset, lrbg, step_samples)
            if run is not None and not skip_if_missing(table, "eval"):
                section(table, "eval", eval_rows, run, dataset, lrbg)
        else:
            for name in ("train", "loader", "eval"):
                if not skip_if_missing(table, name):
                    table.add(name, "skipped", None, "", "no render set to read")
    finally:
        if not args.work:
            shutil.rmtree(work, ignore_errors=True)
    table.add("total", "wall time of this script", time.perf_counter() - t_start, "s")
    table.print()
    if args.json:
        Path(args.json).write_text(json.dumps(table.rows, indent=1))
    return 0 if all(r["what"] != "failed" for r in table.rows) else 1  # skipped is fine


if __name__ == "__main__":
    raise SystemExit(main())
