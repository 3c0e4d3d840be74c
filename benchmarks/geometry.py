"""Geometry stage benchmark (issue 3): seconds per mesh, per step, vs resolution and face count,
beside the original's 256^3 computeDistanceField on the same meshes in the same run.

    PYTHONPATH=. python benchmarks/geometry.py [--fixtures DIR] [--repeat 3] [--json OUT]
        [--original PATH/computeDistanceField] [--sections stage,original,resolution,faces]
        [--threads N] [--copies K] [--set-fixtures K] [--set-rounds R]

The baseline: the original repository's binary (SDFNet/isosurface/computeDistanceField, with
its libraries), called exactly as its gt_gen/create_sdf.py calls it (``<obj> 256 256 256 -s
-e 1.2 -o <n>.dist -m 1`` with a relative -o path, in the folder of the output) on the mesh
normalized as its get_normalize_mesh does (bounding-box centre, longest side 1). It is not
part of this repository; to run it (Debian 12):

    apt-get install libglut3.12 libtbb12
    git --git-dir=<3DShapeGen>.git show HEAD:SDFNet/isosurface/computeDistanceField > DIR/...
        (also libtbb_preview.so.2 and libtcmalloc.so.4 from the same folder)
    ln -s /usr/lib/x86_64-linux-gnu/libglut.so.3.12 DIR/libglut.so.3
    ln -s /usr/lib/x86_64-linux-gnu/libtbb.so.12 DIR/libtbb.so.2
    export SHAPEGEN_ORIGINAL_SDF=DIR/computeDistanceField

Without it (no --original, no SHAPEGEN_ORIGINAL_SDF, or not runnable) that row is skipped.
The original's 256^3 grid alone is timed (not its marching cubes, sampling or h5 writing);
ours is the whole stage. Both are wall seconds per mesh on the same machine, our stage and
the binary alternating mesh by mesh; CPU seconds (all threads) beside them. Ours is timed
twice: as ``shapegen build`` runs the stage (the BENCH figure: the local executor's own pool,
one process per core, --copies copies of the mesh at a time, by default 3 per process;
seconds per mesh = batch wall time / copies), and one mesh alone in this process (every
core on its distance queries).
The original binary already keeps every core busy on one mesh (its CPU seconds are about
twice its wall seconds on 2 cores), so one call per mesh is its own throughput.

Reports, for the car (02958343, 29K faces) and ship (04530566, 50K faces) fixtures:
- the whole stage and each step at the default config (resolution 256, 100K points each),
  wall and CPU seconds (the best of --repeat runs; CPU time is the fairer number on a
  machine shared with other jobs), and the fidelity diagnostics;
- growth with the grid resolution (128, 256, 512): watertight-step time, band nodes, marching
  cubes faces, peak RSS;
- growth with face count: the car subdivided (each triangle split in 4, same surface) to 2x,
  4x and 16x its faces, watertight step at 256;
- ``--sections set`` (issue 25): a varied set, every fixture mesh (ShapeNet and ABC) and
  synthetic ones (an open thin sheet with thin rods, 400 small separate components, a bumpy
  sphere of 328K faces, the car subdivided twice to 466K faces), each mesh's per-step seconds
  (normalize, BVH builds, watertight offset surface with its distance queries, simplify,
  validate, the SDF samples' distance queries and winding numbers, surface and IoU sampling,
  fidelity, shard writing) from one mesh alone in this process, then the steady state of a
  build (the stage's pool over ``--copies`` copies, default one per process) beside the
  original's 256^3 grid on the same mesh, alternating mesh by mesh, --set-rounds times over
  the set (default 2; a mesh's ratio is the median of its rounds'). Its BENCH line gives the
  median ratio over the set (the goal: >= 20x);
- ``--sections build`` (issue 25): a whole ``shapegen build --stages geometry`` of
  BUILD_MESHES (5 fixture meshes, ShapeNet layout) as a separate process, its wall time from
  start to exit (imports, pool spin-up, shard writing, index included), beside the original's
  256^3 grid on the same 5 meshes, alternating build and grids for --build-rounds rounds.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from shapegen_data.config import BuildConfig, GeometryConfig  # noqa: E402
from shapegen_data.geometry import compute_geometry  # noqa: E402
from shapegen_data.geometry.normalize import load_normalized  # noqa: E402
from shapegen_data.geometry.watertight import effective_offset, offset_surface  # noqa: E402
from shapegen_data.pipeline.executors import LocalExecutor  # noqa: E402
from shapegen_data.pipeline.units import ObjectSpec, compute_object_geometry  # noqa: E402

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


def original_binary(arg: str | None) -> Path | None:
    """The original computeDistanceField if given (--original or SHAPEGEN_ORIGINAL_SDF) and
    runnable here, else None."""
    cand = arg or os.environ.get("SHAPEGEN_ORIGINAL_SDF")
    if not cand:
        return None
    exe = Path(cand)
    if exe.is_dir():
        exe = exe / "computeDistanceField"
    if not (exe.is_file() and os.access(exe, os.X_OK)):
        print(f"original computeDistanceField not found at {exe}: row skipped")
        return None
    env = {**os.environ, "LD_LIBRARY_PATH": f"{exe.parent}:{os.environ.get('LD_LIBRARY_PATH', '')}"}
    probe = subprocess.run([str(exe)], capture_output=True, text=True, env=env)
    if "Usage" not in probe.stdout + probe.stderr:
        print(f"original computeDistanceField at {exe} does not run here "
              f"({(probe.stderr or probe.stdout).strip()[:200]}): row skipped")
        return None
    return exe


def run_original(exe: Path, path: Path, res: int = 256) -> dict:
    """One call of the original binary as create_sdf.py makes it -> wall, cpu seconds."""
    import trimesh  # noqa: PLC0415

    mesh = trimesh.load(path, force="mesh", process=False)
    lo, hi = mesh.bounds
    mesh = trimesh.Trimesh((mesh.vertices - (lo + hi) / 2) / (hi - lo).max(), mesh.faces,
                           process=True)  # get_normalize_mesh: trimesh.Trimesh(v, f)
    work = Path(tempfile.mkdtemp(prefix="orig_sdf_"))
    try:
        mesh.export(work / "pc_norm.obj")
        env = {**os.environ,
               "LD_LIBRARY_PATH": f"{exe.parent}:{os.environ.get('LD_LIBRARY_PATH', '')}"}
        cmd = [str(exe), "pc_norm.obj", str(res), str(res), str(res), "-s", "-e", "1.2",
               "-o", "0.dist", "-m", "1"]
        c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        r = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        if r.returncode != 0 or not (work / "0.dist").is_file():
            raise RuntimeError(f"computeDistanceField failed on {path}: {r.stderr[-500:]}")
        size = (work / "0.dist").stat().st_size
        return {"wall": wall, "cpu": (c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime),
                "dist_bytes": size, "faces": int(len(mesh.faces))}
    finally:
        shutil.rmtree(work, ignore_errors=True)


class StagePool:
    """The geometry stage as ``shapegen build`` runs it on this machine: the local executor's
    own pool (one spawned process per core, each with its share of the cores' geometry
    threads, or --threads / SHAPEGEN_GEOMETRY_THREADS where set),
    every object through ``compute_object_geometry``. Seconds per mesh = wall time of a batch of
    copies of the mesh / their number (the pool is started and warmed first, as a build
    starts it once)."""

    def __init__(self):
        cfg = BuildConfig()
        self.executor = LocalExecutor(cfg.workers)
        # the config a build hands its objects: geometry threads settled per process (each
        # its share of the cores), not every core in every process
        self.cfg = self.executor._geometry_config(cfg)
        self.pool = self.executor._geometry_pool()
        self.workers = self.executor.workers

    def _specs(self, path: Path, n: int) -> list:
        return [ObjectSpec(uid=f"bench{i}", dataset="bench", category="bench", path=str(path),
                           rel_path=path.name, source_sha256="", object_key="")
                for i in range(n)]

    def _cpu(self) -> float:
        """CPU seconds (all threads) the pool's processes have used so far."""
        tick = os.sysconf("SC_CLK_TCK")
        total = 0.0
        for pid in list(self.pool._processes):
            try:
                with open(f"/proc/{pid}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                total += (int(fields[11]) + int(fields[12])) / tick  # utime, stime
            except OSError:
                pass
        return total

    def per_mesh(self, path: Path, copies: int) -> dict:
        specs = self._specs(path, copies)
        c0, t0 = self._cpu(), time.perf_counter()
        results = list(self.pool.map(compute_object_geometry, specs,
                                     [self.cfg] * len(specs)))
        wall, cpu = time.perf_counter() - t0, self._cpu() - c0
        bad = [r.error for r in results if not r.ok]
        if bad:
            raise RuntimeError(f"geometry failed on {path}: {bad[0]}")
        return {"wall": wall / copies, "cpu": cpu / copies, "copies": copies,
                "workers": self.workers}

    def warm(self, path: Path) -> None:
        self.per_mesh(path, self.workers)

    def close(self) -> None:
        self.executor.close()


def bench_against_original(meshes, exe: Path, repeat: int, copies: int) -> dict:
    """Our whole stage (one mesh alone, and the stage's process pool over ``copies`` copies
    of it) and the original's 256^3 grid, alternating mesh by mesh."""
    cfg = GeometryConfig()
    pool = StagePool()
    copies = copies or 3 * pool.workers
    out = {}
    try:
        pool.warm(meshes[0][1])
        for name, path in meshes:
            ours, orig, staged = None, None, None
            for _ in range(max(1, repeat)):
                (_, _), wall, cpu = _timed(lambda: compute_geometry(path, cfg, seed=0,
                                                                    uid="bench"))
                if ours is None or wall < ours["wall"]:
                    ours = {"wall": wall, "cpu": cpu}
                row = pool.per_mesh(path, copies)
                if staged is None or row["wall"] < staged["wall"]:
                    staged = row
                if orig is None:  # ~30 s a call: once per mesh
                    orig = run_original(exe, path)
            out[name] = {"ours_stage": ours, "ours_stage_pool": staged,
                         "original_grid_256": orig,
                         "ratio_wall": orig["wall"] / ours["wall"],
                         "ratio_pool": orig["wall"] / staged["wall"],
                         "ratio_cpu": orig["cpu"] / max(ours["cpu"], 1e-9)}
    finally:
        pool.close()
    return out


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


# -- the varied set (issue 25) ----------------------------------------------------------------
SET_FIXTURES = "shapenet/ShapeNetCore.v2/*/*/models/model_normalized.obj", "abc/*/*/*.obj"

#: MeshDistance methods timed as their own steps inside compute_geometry's (exclusive time:
#: a method's time excludes the timed methods it calls).
PROFILED = {"__init__": "bvh_build", "approx_unsigned": "distance_approx",
            "nearest_face": "distance_nearest", "closest": "distance_exact",
            "signed": "distance_signed", "inside": "winding_numbers",
            "sample_surface": "surface_draws"}


class StepProfile:
    """Wall seconds per MeshDistance method (exclusive) while active: ``with StepProfile() as
    prof: ...; prof.seconds``. The methods run their threads inside, so the caller's wall
    time is the step's."""

    def __init__(self):
        from shapegen_data.geometry import distance  # noqa: PLC0415

        self.cls = distance.MeshDistance
        self.seconds: dict[str, float] = {}
        self._stack: list[float] = []
        self._saved = {}

    def _wrap(self, fn, label):
        def timed(*a, **k):
            self._stack.append(0.0)
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                dt = time.perf_counter() - t0
                nested = self._stack.pop()
                self.seconds[label] = self.seconds.get(label, 0.0) + dt - nested
                if self._stack:
                    self._stack[-1] += dt
        return timed

    def __enter__(self):
        for name, label in PROFILED.items():
            fn = self.cls.__dict__[name]
            self._saved[name] = fn
            setattr(self.cls, name, self._wrap(fn, label))
        return self

    def __exit__(self, *exc):
        for name, fn in self._saved.items():
            setattr(self.cls, name, fn)


def synthetic_set(folder: Path, car: Path) -> list[tuple[str, Path]]:
    """Synthetic meshes written as OBJ into ``folder``: an open thin sheet with thin rods,
    400 small separate components, a bumpy 328K-face sphere, the car subdivided twice (16x,
    466K faces)."""
    import trimesh  # noqa: PLC0415

    rng = np.random.default_rng(0)
    out = []
    # thin parts: a wavy open sheet (one-sided, 20K faces) with 12 thin rods through it
    n = 101
    x, y = np.meshgrid(np.linspace(-0.5, 0.5, n), np.linspace(-0.35, 0.35, n), indexing="ij")
    z = 0.05 * np.sin(6 * x) * np.cos(5 * y)
    verts = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    ij = np.arange(n * n).reshape(n, n)
    a, b, c, d = ij[:-1, :-1].ravel(), ij[1:, :-1].ravel(), ij[1:, 1:].ravel(), ij[:-1, 1:].ravel()
    parts = [trimesh.Trimesh(verts, np.concatenate([np.stack([a, b, c], 1),
                                                    np.stack([a, c, d], 1)]), process=False)]
    for k in range(12):
        rod = trimesh.creation.cylinder(radius=0.004, height=0.6, sections=12)
        rod.apply_translation([-0.45 + 0.08 * k, 0.0, 0.0])
        parts.append(rod)
    out.append(("synthetic_thin", trimesh.util.concatenate(parts)))
    # many small components: 400 icospheres of radius 0.01-0.03
    spheres = []
    for _ in range(400):
        sph = trimesh.creation.icosphere(subdivisions=1, radius=float(rng.uniform(0.01, 0.03)))
        sph.apply_translation(rng.uniform(-0.5, 0.5, 3))
        spheres.append(sph)
    out.append(("synthetic_components", trimesh.util.concatenate(spheres)))
    # 100K+ faces: a bumpy sphere (icosphere level 7, 328K faces)
    sph = trimesh.creation.icosphere(subdivisions=7, radius=0.5)
    sv = sph.vertices
    v = sv * (1 + 0.05 * np.sin(8 * sv[:, :1]) * np.cos(8 * sv[:, 1:2]))
    out.append(("synthetic_bumpy_328k", trimesh.Trimesh(v, sph.faces, process=False)))
    mesh, _, _ = load_normalized(car)
    v, f = trimesh.remesh.subdivide(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    v, f = trimesh.remesh.subdivide(v, f)
    out.append(("car_subdivided_466k", trimesh.Trimesh(v, f, process=False)))
    paths = []
    for name, m in out:
        path = folder / f"{name}.obj"
        m.export(path)
        paths.append((name, path))
    return paths


def mesh_set(fix: Path, folder: Path, fixtures: int = 0) -> list[tuple[str, Path]]:
    """The fixture meshes (category/uid names; ``fixtures`` > 0: that many, spread evenly over
    the sorted list, ShapeNet then ABC) and the synthetic ones."""
    meshes = []
    for pattern in SET_FIXTURES:
        for path in sorted(fix.glob(pattern)):
            rel = path.relative_to(fix).parts
            name = (f"{rel[2]}/{rel[3][:6]}" if rel[0] == "shapenet" else f"abc/{rel[2]}")
            meshes.append((name, path))
    if 0 < fixtures < len(meshes):
        meshes = [meshes[i] for i in np.linspace(0, len(meshes) - 1, fixtures).round().astype(int)]
    return meshes + synthetic_set(folder, fix / CAR)


def profile_one(path: Path) -> dict:
    """One mesh alone in this process: compute_geometry's steps, the MeshDistance methods
    inside them, and writing the object into a shard -> {step: seconds}, faces."""
    from shapegen_data.shards.writer import ShardWriter  # noqa: PLC0415

    steps: dict = {}
    with StepProfile() as prof:
        arrays, attrs = compute_geometry(path, GeometryConfig(), seed=0, uid="bench",
                                         timings=steps)
    work = Path(tempfile.mkdtemp(prefix="geom_write_"))
    try:
        t0 = time.perf_counter()
        with ShardWriter(work / "shard-00000.h5", kind="geometry", key="bench") as w:
            w.add("bench", arrays, {k: v for k, v in attrs.items()
                                    if isinstance(v, (int, float, str, np.ndarray))})
        steps["write"] = time.perf_counter() - t0
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return {"steps": steps, "methods": prof.seconds, "source_faces": attrs["source_faces"],
            "mesh_faces": attrs["mesh_faces"], "band_nodes": attrs.get("band_nodes")}


def bench_set(fix: Path, exe: Path | None, copies: int | None, fixtures: int = 0,
              only: str | None = None, rounds: int = 1) -> dict:
    """Per mesh of the set: the per-step profile (one mesh alone, first round), the stage's
    pool per mesh (steady state of a build) and the original's 256^3 grid, alternating mesh
    by mesh, ``rounds`` times over the set. A mesh's ratio is the median of its rounds'
    (each round's original wall / our pool wall, timed back to back under the same load)."""
    folder = Path(tempfile.mkdtemp(prefix="geom_set_"))
    pool = None
    out = {}
    try:
        meshes = mesh_set(fix, folder, fixtures)
        if only:  # a comma-separated list of name prefixes (to complete an interrupted run)
            meshes = [m for m in meshes if m[0].startswith(tuple(only.split(",")))]
        pool = StagePool()
        copies = copies or pool.workers
        pool.warm(meshes[0][1])
        for r in range(max(1, rounds)):
            for name, path in meshes:
                if r == 0:
                    row = out[name] = profile_one(path)
                    row["pool_rounds"], row["original_rounds"], row["ratio_rounds"] = [], [], []
                row = out[name]
                row["pool_rounds"].append(pool.per_mesh(path, copies))
                row["pool"] = min(row["pool_rounds"], key=lambda x: x["wall"])
                orig = ""
                if exe is not None:
                    row["original_rounds"].append(run_original(exe, path))
                    row["ratio_rounds"].append(row["original_rounds"][-1]["wall"]
                                               / row["pool_rounds"][-1]["wall"])
                    row["original_grid_256"] = min(row["original_rounds"],
                                                   key=lambda x: x["wall"])
                    row["ratio_pool"] = float(np.median(row["ratio_rounds"]))
                    orig = (f" | original {row['original_rounds'][-1]['wall']:.2f} s = "
                            f"{row['ratio_rounds'][-1]:.1f}x")
                st, me = row["steps"], row["methods"]
                line = " ".join(f"{k}={v:.2f}" for k, v in st.items() if k != "total")
                meth = " ".join(f"{k}={v:.2f}" for k, v in sorted(me.items()))
                alone = (f"alone {st['total']:.2f} s [{line}] [{meth}] | " if r == 0 else "")
                print(f"round {r} {name} ({row['source_faces']} faces -> {row['mesh_faces']}): "
                      f"{alone}pool {row['pool_rounds'][-1]['wall']:.2f} s/mesh{orig} "
                      f"(load {os.getloadavg()[0]:.1f})", flush=True)
    finally:
        if pool is not None:
            pool.close()
        shutil.rmtree(folder, ignore_errors=True)
    return out


# -- a whole geometry build (issue 25) ---------------------------------------------------------
BUILD_MESHES = ("03636649/a0723e5e419f0813586f7e6e98645380",
                "04256520/756f665c27b349f705d26c901a1a5fe2",
                "02876657/8f2616e3a62a4ef939a963b622bdbd5f",
                "04379243/120a3539deb2490aed22a3276032af87",
                "04530566/5ab59d297f4534876dad87cc54a5dfee")


def bench_build(fix: Path, exe: Path, rounds: int) -> dict:
    """``shapegen build ROOT --stages geometry`` of BUILD_MESHES, the whole process, and the
    original's grid on each, alternating, ``rounds`` times -> seconds per round."""
    shapegen = Path(sys.executable).with_name("shapegen")
    work = Path(tempfile.mkdtemp(prefix="geom_build_"))
    src = fix / "shapenet" / "ShapeNetCore.v2"
    root = work / "root"
    paths = []
    for m in BUILD_MESHES:
        (root / m).parent.mkdir(parents=True, exist_ok=True)
        (root / m).symlink_to(src / m)
        paths.append(src / m / "models" / "model_normalized.obj")
    shutil.copy(src / "taxonomy.json", root / "taxonomy.json")
    rows = {"build": [], "original": []}
    try:
        for r in range(rounds):
            out = work / f"out{r}"
            t0 = time.perf_counter()
            res = subprocess.run([str(shapegen), "build", str(root), "--source", "shapenet",
                                  "--subset", "all", "--stages", "geometry", "--out", str(out)],
                                 capture_output=True, text=True)
            rows["build"].append(time.perf_counter() - t0)
            if res.returncode != 0:
                raise RuntimeError(f"build failed: {res.stderr[-800:]}")
            rows["original"].append(sum(run_original(exe, p)["wall"] for p in paths))
            shutil.rmtree(out, ignore_errors=True)
            print(f"build round {r}: whole 5-mesh build {rows['build'][-1]:.1f} s, original "
                  f"grids {rows['original'][-1]:.1f} s", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fixtures")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--resolutions", default="128,256,512")
    ap.add_argument("--original", help="the original computeDistanceField (or its folder); "
                                       "default $SHAPEGEN_ORIGINAL_SDF")
    ap.add_argument("--sections", default="stage,original,resolution,faces")
    ap.add_argument("--threads", type=int, help="geometry threads (SHAPEGEN_GEOMETRY_THREADS)")
    ap.add_argument("--copies", type=int, default=None,
                    help="copies of each mesh through the stage's pool per timing (default: "
                         "3 per pool process, so every process is busy to the end)")
    ap.add_argument("--set-fixtures", type=int, default=0,
                    help="set section: this many fixture meshes, spread evenly (default all)")
    ap.add_argument("--set-only", help="set section: only the meshes whose names start with "
                                         "one of these comma-separated prefixes")
    ap.add_argument("--set-rounds", type=int, default=2,
                    help="set section: rounds over the set (each mesh's ratio: the median of "
                         "its rounds')")
    ap.add_argument("--build-rounds", type=int, default=2,
                    help="build section: rounds of build and original grids, alternating")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    if args.copies is not None and args.copies < 1:
        ap.error("--copies must be at least 1")
    if args.threads:
        os.environ["SHAPEGEN_GEOMETRY_THREADS"] = str(args.threads)
    sections = set(args.sections.split(","))
    fix = _fixtures(args.fixtures)
    meshes = [("car", fix / CAR), ("ship", fix / SHIP)]
    report = {"stage": {}, "resolution": {}, "faces": {}, "original": {}}
    print(f"geometry benchmark: {os.cpu_count()} CPU(s), load average "
          f"{os.getloadavg()[0]:.1f} at start, threads "
          f"{os.environ.get('SHAPEGEN_GEOMETRY_THREADS', 'all cores')}")
    if "stage" in sections:
        for name, path in meshes:
            r = bench_stage(path, args.repeat)
            report["stage"][name] = r
            steps = " ".join(f"{k}={v:.2f}" for k, v in r["steps"].items() if k != "total")
            print(f"{name}: stage {r['wall']:.2f} s wall, {r['cpu']:.2f} s cpu at 256 | {steps}")
            print(f"  {r['attrs']}")
    bench_line = "BENCH geometry: original computeDistanceField not available (row skipped)"
    if "original" in sections:
        exe = original_binary(args.original)
        if exe is not None:
            ro = bench_against_original(meshes, exe, max(1, args.repeat - 1), args.copies)
            report["original"] = ro
            for name, row in ro.items():
                o, s, p = row["original_grid_256"], row["ours_stage"], row["ours_stage_pool"]
                print(f"{name}: original 256^3 computeDistanceField {o['wall']:.2f} s wall "
                      f"({o['cpu']:.2f} s cpu); ours, whole stage: {p['wall']:.2f} s/mesh in "
                      f"the stage's pool ({p['workers']} processes, {p['copies']} copies, "
                      f"{p['cpu']:.2f} cpu s/mesh) = {row['ratio_pool']:.1f}x; one mesh "
                      f"alone {s['wall']:.2f} s wall ({s['cpu']:.2f} s cpu) = "
                      f"{row['ratio_wall']:.1f}x wall, {row['ratio_cpu']:.1f}x cpu")
            pool_mean = np.mean([r["ours_stage_pool"]["wall"] for r in ro.values()])
            ours_mean = np.mean([r["ours_stage"]["wall"] for r in ro.values()])
            orig_mean = np.mean([r["original_grid_256"]["wall"] for r in ro.values()])
            per = " ".join(f"{n} {r['ratio_pool']:.1f}x" for n, r in ro.items())
            bench_line = (f"BENCH geometry: ours {pool_mean:.2f} s/mesh (whole stage, the "
                          f"build's pool of {p['workers']}; one mesh alone {ours_mean:.2f} s) | "
                          f"original 256^3 grid alone {orig_mean:.2f} s/mesh | "
                          f"{orig_mean / pool_mean:.1f}x ({per}; alone "
                          f"{orig_mean / ours_mean:.1f}x)")
    resolutions = [int(x) for x in args.resolutions.split(",")]
    if "resolution" in sections:
        for name, path in meshes:
            rr = bench_resolution(path, resolutions, max(1, args.repeat - 1))
            report["resolution"][name] = rr
            for res, row in rr.items():
                print(f"{name} watertight @ {res}: {row['wall']:.2f} s wall, {row['cpu']:.2f} s "
                      f"cpu, band {row['band_nodes']} nodes, {row['mc_faces']} MC faces, "
                      f"peak RSS {row['peak_rss_mb']:.0f} MB")
    if "faces" in sections:
        rf = bench_faces(fix / CAR, max(1, args.repeat - 1))
        report["faces"]["car"] = rf
        for nf, row in rf.items():
            print(f"car subdivided to {nf} faces: watertight @ 256 {row['wall']:.2f} s wall, "
                  f"{row['cpu']:.2f} s cpu")
    if "set" in sections:
        exe = original_binary(args.original)
        rs = bench_set(fix, exe, args.copies, args.set_fixtures, args.set_only, args.set_rounds)
        report["set"] = rs
        pool_med = float(np.median([r["pool"]["wall"] for r in rs.values()]))
        if exe is not None:
            ratios = np.array([r["ratio_pool"] for r in rs.values()])
            orig_med = float(np.median([r["original_grid_256"]["wall"] for r in rs.values()]))
            for name, r in rs.items():
                print(f"{name}: ratio per round "
                      + " ".join(f"{x:.1f}x" for x in r["ratio_rounds"])
                      + f", median {r['ratio_pool']:.1f}x")
            bench_line = (f"BENCH geometry set: ours median {pool_med:.2f} s/mesh over "
                          f"{len(rs)} meshes, {args.set_rounds} round(s) each (steady state, "
                          f"the build's pool) | original "
                          f"256^3 grid alone median {orig_med:.2f} s/mesh | median ratio "
                          f"{np.median(ratios):.1f}x (min {ratios.min():.1f}x, max "
                          f"{ratios.max():.1f}x; load average {os.getloadavg()[0]:.1f} at end)")
        else:
            bench_line = (f"BENCH geometry set: ours median {pool_med:.2f} s/mesh over "
                          f"{len(rs)} meshes | original not available (ratio skipped)")
    if "build" in sections:
        exe = original_binary(args.original)
        if exe is None:
            bench_line = "BENCH geometry build: original not available (row skipped)"
        else:
            rb = bench_build(fix, exe, args.build_rounds)
            report["build"] = rb
            b, o = np.array(rb["build"]), np.array(rb["original"])
            bench_line = (f"BENCH geometry build: whole 5-mesh `shapegen build --stages "
                          f"geometry` {b.min() / 5:.2f} s/mesh (min; median "
                          f"{np.median(b) / 5:.2f}) | original 256^3 grids alone "
                          f"{o.min() / 5:.2f} s/mesh (min; median {np.median(o) / 5:.2f}) | "
                          f"{o.min() / b.min():.1f}x min, {np.median(o) / np.median(b):.1f}x "
                          f"median ({len(b)} rounds alternating; load average "
                          f"{os.getloadavg()[0]:.1f} at end)")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1, default=float))
    print(bench_line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
