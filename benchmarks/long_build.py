"""Long-build benchmark (issue 14, item 4): does a long build stay flat?

    .venv/bin/python benchmarks/long_build.py [--objects 500] [--window 50] [--json OUT]
        [--views 2] [--resolution 32] [--samples 2] [--grid 64] [--points 4000]
        [--recycle-every 50] [--workers 0] [--scene basic] [--keep DIR]

Writes --objects meshes (the small fixture meshes under random rotations and scales, one OBJ
file each, in a plain folder tree) and builds them through the geometry stage and one scene
at small settings with the local executor, in this process (the driver). Every --window
objects of each stage it records: seconds per object over the window, the driver's RSS and
open file descriptors, and each worker's (the geometry pool's processes, the render worker's
Blender child) RSS and open fds, read from /proc (the driver's children: nothing in the
pipeline is changed for this). Worker pids are recorded too, so the render worker's
recycling (every --recycle-every objects) shows as a new pid.

Goal: no growth beyond noise from the first window to the last, in the driver's RSS and
fds and in each stage's worker RSS and fds. The last line ("BENCH ...") gives the last
window beside the first, for ``make bench``. Linux only (/proc).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SMALL_MESHES = (  # fixture meshes of a few hundred to a few thousand faces
    "shapenet/ShapeNetCore.v2/04379243/120a3539deb2490aed22a3276032af87/models/model_normalized.obj",
    "shapenet/ShapeNetCore.v2/03797390/f7fe99a57f62e816c4f5edb6ec6503e9/models/model_normalized.obj",
    "abc/abc_0000_obj_v00/00000005/00000005_d4fe04f0f5f84b52bd4f10e4_trimesh_000.obj",
    "abc/abc_0000_obj_v00/00000003/00000003_1ffb81a71e5b402e966b9341_trimesh_002.obj",
    "shapenet/ShapeNetCore.v2/02876657/8f2616e3a62a4ef939a963b622bdbd5f/models/model_normalized.obj",
    "shapenet/ShapeNetCore.v2/03001627/7d5676ff1587e70d138b251a7dd2f1be/models/model_normalized.obj",
    "shapenet/ShapeNetCore.v2/02880940/1b74701440c4cf51cb1c3b5a0c6562bb/models/model_normalized.obj",
)


def fixtures_dir() -> Path:
    for cand in (os.environ.get("SHAPEGEN_FIXTURES"), REPO.parent / "shared" / "fixtures",
                 "/work/shared/fixtures"):
        if cand and Path(cand).is_dir():
            return Path(cand)
    raise SystemExit("fixtures not found: set SHAPEGEN_FIXTURES")


def write_objects(dst: Path, n: int, seed: int = 0, bases_from: Path | None = None
                  ) -> list[Path]:
    """n OBJ files under dst/<category>/: the small fixture meshes (or every .obj under
    ``bases_from``), each under its own random rotation and scale (0.5 to 2)."""
    import trimesh  # noqa: PLC0415
    from scipy.spatial.transform import Rotation  # noqa: PLC0415

    if bases_from is not None:
        fix, rels = Path(bases_from), sorted(str(p.relative_to(bases_from))
                                             for p in Path(bases_from).rglob("*.obj"))
    else:
        fix, rels = fixtures_dir(), SMALL_MESHES
    bases = []
    for rel in rels:
        p = fix / rel
        if p.is_file():
            m = trimesh.load(p, force="mesh", process=False)
            bases.append((np.asarray(m.vertices, dtype=np.float64),
                          np.asarray(m.faces, dtype=np.int64)))
    if not bases:
        raise SystemExit(f"{fix}: none of the small fixture meshes found")
    rng = np.random.default_rng(seed)
    rot = Rotation.random(n, random_state=seed).as_matrix()
    scale = np.exp(rng.uniform(np.log(0.5), np.log(2.0), n))
    out = []
    for k in range(n):
        v, f = bases[k % len(bases)]
        cat = dst / f"cat{k % len(bases)}"
        cat.mkdir(parents=True, exist_ok=True)
        path = cat / f"obj{k:04d}.obj"
        trimesh.Trimesh(v @ rot[k].T * scale[k], f, process=False).export(path)
        out.append(path)
    return out


# ----------------------------------------------------------------------- /proc readings
def _status(pid: int) -> dict:
    out = {}
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                k, _, v = line.partition(":")
                if k in ("VmRSS", "PPid", "Name"):
                    out[k] = v.strip()
    except OSError:
        return {}
    return out


def _fds(pid: int) -> int:
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return -1


def _rss_mb(pid: int) -> float:
    v = _status(pid).get("VmRSS", "0 kB").split()[0]
    return int(v) / 1024.0


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            return fh.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def descendants(root: int) -> list[int]:
    """Every live process below ``root`` (from /proc/*/status PPid)."""
    parent = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            pp = _status(int(name)).get("PPid")
            if pp is not None:
                parent[int(name)] = int(pp)
    out, frontier = [], {root}
    while frontier:
        kids = {p for p, pp in parent.items() if pp in frontier}
        out.extend(sorted(kids))
        frontier = kids
    return out


def worker_kind(pid: int) -> str:
    cmd = _cmdline(pid)
    if "shapegen_data.render.child" in cmd:
        return "render"
    if "resource_tracker" in cmd:
        return "tracker"
    if "multiprocessing" in cmd or "spawn_main" in cmd:
        return "geometry"
    return "other"


def snapshot() -> dict:
    me = os.getpid()
    workers = {}
    for pid in descendants(me):
        kind = worker_kind(pid)
        if kind in ("geometry", "render"):
            workers[pid] = {"kind": kind, "rss_mb": _rss_mb(pid), "fds": _fds(pid)}
    return {"t": time.perf_counter(), "driver_rss_mb": _rss_mb(me), "driver_fds": _fds(me),
            "workers": workers}


class Recorder:
    """Replaces the build's progress bar: counts objects per stage and reads /proc every
    ``window`` objects (and, for the workers' peaks, every ``poll_s`` seconds)."""

    def __init__(self, window: int, poll_s: float = 0.1):
        self.window = window
        self.poll_s = poll_s
        self.rows: list[dict] = []
        self._lock = threading.Lock()
        self._stage = None
        self._count = 0
        self._t_window = None
        self._peak: dict[int, dict] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)
        self._thread.start()

    def _poll(self):
        while not self._stop.wait(self.poll_s):
            s = snapshot()
            with self._lock:
                for pid, w in s["workers"].items():
                    p = self._peak.setdefault(pid, dict(w))
                    p["rss_mb"] = max(p["rss_mb"], w["rss_mb"])
                    p["fds"] = max(p["fds"], w["fds"])

    def progress(self, total: int, desc: str):
        rec = self

        class Bar:
            def update(self, n=1):
                for _ in range(n):
                    rec._one(desc)

            def close(self):
                rec._close_stage()

        with self._lock:
            self._stage, self._count, self._t_window = desc, 0, time.perf_counter()
            self._peak = {}
        return Bar()

    def _one(self, desc: str):
        with self._lock:
            self._count += 1
            if self._count % self.window:
                return
        self._record(desc)

    def _record(self, desc: str, partial: int | None = None):
        s = snapshot()
        with self._lock:
            n = partial if partial is not None else self.window
            peaks = self._peak
            workers = {}
            for pid, w in {**peaks, **s["workers"]}.items():
                pk = peaks.get(pid, w)
                workers[pid] = {"kind": w["kind"], "rss_mb": max(w["rss_mb"], pk["rss_mb"]),
                                "fds": max(w["fds"], pk["fds"])}
            kind = "geometry" if desc.startswith("geometry") else "render"
            mine = {pid: w for pid, w in workers.items() if w["kind"] == kind}
            self.rows.append({
                "stage": desc, "objects_done": self._count, "window_objects": n,
                "s_per_object": (s["t"] - self._t_window) / max(n, 1),
                "driver_rss_mb": s["driver_rss_mb"], "driver_fds": s["driver_fds"],
                "load_average": os.getloadavg()[0],  # other jobs on the machine move s/object
                "workers": {str(k): v for k, v in workers.items()},
                # this stage's workers (the geometry pool stays up during rendering)
                "worker_rss_mb_max": max((w["rss_mb"] for w in mine.values()), default=0.0),
                "worker_fds_max": max((w["fds"] for w in mine.values()), default=0),
                "worker_pids": sorted(mine)})
            self._t_window = s["t"]
            self._peak = {}

    def _close_stage(self):
        rest = self._count % self.window
        if rest:
            self._record(self._stage, partial=rest)

    def stop(self):
        self._stop.set()
        self._thread.join(timeout=5)


def run_long_build(n_objects: int, work: Path, *, window: int = 50, views: int = 2,
                   resolution: int = 32, samples: int = 2, grid: int = 64, points: int = 4000,
                   recycle_every: int = 50, workers: int = 0, scene: str = "basic",
                   seed: int = 0) -> dict:
    """Write the objects, build them, and return {"rows": [...], "exit": status, ...}."""
    from shapegen_data.config import RenderWorkerConfig, build_config, replace  # noqa: PLC0415
    from shapegen_data.pipeline import build as build_mod  # noqa: PLC0415

    src = work / "meshes"
    out = work / "dataset"
    t0 = time.perf_counter()
    write_objects(src, n_objects, seed)
    t_write = time.perf_counter() - t0
    rec = Recorder(window)
    rec.rows.append({"stage": "start", **{k: v for k, v in snapshot().items() if k != "t"}})
    original_progress = build_mod._progress
    build_mod._progress = rec.progress  # the benchmark's own bar; the pipeline is unchanged
    try:
        t0 = time.perf_counter()
        cfg = replace(build_config(views=views, resolution=resolution, sdf_points=points,
                                   surface_points=points, iou_points=points,
                                   grid_resolution=grid, shard_size=max(1, window),
                                   workers=workers, seed=seed),
                      render_worker=RenderWorkerConfig(recycle_every=recycle_every))
        code = build_mod.build_dataset(src, out, cfg, source="folder", scenes=(scene,),
                                       samples=samples, echo=lambda s: None)
        seconds = time.perf_counter() - t0
    finally:
        build_mod._progress = original_progress
        rec.stop()
    rec.rows[0]["workers"] = {}
    return {"objects": n_objects, "window": window, "exit": code, "seconds": seconds,
            "write_seconds": t_write, "rows": rec.rows,
            "settings": dict(views=views, resolution=resolution, samples=samples, grid=grid,
                             points=points, recycle_every=recycle_every, workers=workers,
                             scene=scene)}


def stage_rows(report: dict, kind: str) -> list[dict]:
    """The full windows of one stage ('geometry' or 'render ...')."""
    return [r for r in report["rows"] if r.get("stage", "").startswith(kind)
            and r.get("window_objects") == report["window"]]


def growth(report: dict) -> dict:
    """Last full window minus first, per stage: driver RSS and fds, worker RSS and fds."""
    out = {}
    for kind in ("geometry", "render"):
        rows = stage_rows(report, kind)
        if len(rows) < 2:
            continue
        a, b = rows[0], rows[-1]
        out[kind] = {k: b[k] - a[k] for k in ("driver_rss_mb", "driver_fds",
                                              "worker_rss_mb_max", "worker_fds_max")}
        out[kind]["s_per_object_first"] = a["s_per_object"]
        out[kind]["s_per_object_last"] = b["s_per_object"]
        out[kind]["render_pids_seen"] = len({p for r in rows for p in r["worker_pids"]})
    return out


def print_table(report: dict) -> None:
    print(f"{'stage':<14}{'objects':>8}{'s/object':>10}{'driver MB':>11}{'driver fds':>11}"
          f"{'worker MB':>11}{'worker fds':>11}{'load':>6}  worker pids")
    for r in report["rows"]:
        if r["stage"] == "start":
            print(f"{'start':<14}{0:>8}{'':>10}{r['driver_rss_mb']:>11.0f}{r['driver_fds']:>11}")
            continue
        print(f"{r['stage'][:14]:<14}{r['objects_done']:>8}{r['s_per_object']:>10.3f}"
              f"{r['driver_rss_mb']:>11.0f}{r['driver_fds']:>11}{r['worker_rss_mb_max']:>11.0f}"
              f"{r['worker_fds_max']:>11}{r['load_average']:>6.1f}  "
              f"{','.join(map(str, r['worker_pids']))}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", type=int, default=500)
    ap.add_argument("--window", type=int, default=50)
    ap.add_argument("--views", type=int, default=2)
    ap.add_argument("--resolution", type=int, default=32)
    ap.add_argument("--samples", type=int, default=2)
    ap.add_argument("--grid", type=int, default=64)
    ap.add_argument("--points", type=int, default=4000)
    ap.add_argument("--recycle-every", type=int, default=50)
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--scene", default="basic")
    ap.add_argument("--keep", help="build in this folder and keep it (default: a temporary one)")
    ap.add_argument("--json", help="write the report here")
    args = ap.parse_args(argv)
    if not Path("/proc/self/status").exists():
        raise SystemExit("long_build.py reads /proc: Linux only")
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="long_build_"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        report = run_long_build(args.objects, work, window=args.window, views=args.views,
                                resolution=args.resolution, samples=args.samples,
                                grid=args.grid, points=args.points,
                                recycle_every=args.recycle_every, workers=args.workers,
                                scene=args.scene)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    report["growth"] = growth(report)
    print(f"long build: {args.objects} objects, {report['seconds']:.0f} s, exit {report['exit']},"
          f" {os.cpu_count()} CPU(s), settings {report['settings']}")
    print_table(report)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    parts = []
    for kind, g in report["growth"].items():
        parts.append(f"{kind}: s/object {g['s_per_object_first']:.3f} -> "
                     f"{g['s_per_object_last']:.3f}, driver RSS {g['driver_rss_mb']:+.0f} MB, "
                     f"fds {g['driver_fds']:+d}, worker RSS {g['worker_rss_mb_max']:+.0f} MB, "
                     f"fds {g['worker_fds_max']:+d}")
    print("BENCH long_build: last window vs first (the baseline) | " + " | ".join(parts))
    return 0 if report["exit"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
