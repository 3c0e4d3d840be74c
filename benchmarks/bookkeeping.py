"""Bookkeeping benchmark: what the index costs the driver and the readers at 10K, 100K and
1M objects, with every stage's work made instant.

A synthetic dataset (entries of the real shapes: sources with their hashes and stats, a
geometry stage, two render sets with timings, 2 % of the objects failing each stage) goes
through the real ``run_stage`` -> ``cut_into_units`` -> ``merge_unit`` path with a fake
executor that hands each unit's result over at once (no shard is written: a 1M-object
build's bookkeeping in minutes). Measured, per size:

- plan: seconds from ``run_stage``'s start to the first unit dispatched (the pending scan
  and the unit plan), per stage;
- commit: seconds of one unit's ``merge_unit`` (median, 95th percentile, max; wall clock,
  and the driver's CPU time, which a loaded machine does not inflate), and the units per
  second the driver sustains over a whole stage;
- in fresh processes: ``open_dataset`` (seconds, MB of memory it adds) and its ``uids``;
  the trainer's dataset construction (``select_uids`` + ``ViewDataset``); a DataLoader
  worker's start (the dataset unpickled and its first object's entry read);
  ``shapegen inspect``'s summary; ``inspect --index`` (the whole index as JSON, to
  /dev/null); and the index side of ``verify`` (listing, the objects of every shard; the
  shards themselves are absent and cost a stat each).

    .venv/bin/python benchmarks/bookkeeping.py                       # 10K, 100K, 1M
    .venv/bin/python benchmarks/bookkeeping.py --objects 10000 --code /path/to/checkout
                                                                     # another checkout's code

``--code DIR`` imports ``shapegen_data`` from another checkout (the baseline: the release
before the index database). The last line ("BENCH ...") gives the figures at the largest
size beside the goals at 1M objects: one commit <= 20 ms, >= 50 units/s, ``open_dataset``
<= 1 s and <= 500 MB, a worker's start <= 2 s.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import pickle
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

SCENES = ("basic", "lrbg")
FAIL_EVERY = 50  # 2 % of the objects fail each stage


def _code_path(argv: list[str]) -> Path:
    for i, a in enumerate(argv):
        if a == "--code" and i + 1 < len(argv):
            return Path(argv[i + 1]).resolve()
        if a.startswith("--code="):
            return Path(a.split("=", 1)[1]).resolve()
    return REPO


CODE = _code_path(sys.argv)
sys.path.insert(0, str(CODE))


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3


# --------------------------------------------------------------------------- the build
def uid_of(i: int) -> str:
    return f"{2000000 + i % 13:08d}_{hashlib.sha1(str(i).encode()).hexdigest()[:24]}"


class InstantExecutor:
    """Hands every unit's result to the driver at once: the objects' summaries of the real
    shapes, a shard entry as the writer gives it, 2 % of the objects failed."""

    def __init__(self) -> None:
        self.commits: list[float] = []
        self.cpu: list[float] = []
        self.started = 0.0
        self.ran = 0.0

    def run(self, units, on_result, on_object=None) -> None:
        from shapegen_data.pipeline.units import UnitResult
        self.started = time.perf_counter()
        for spec in units:
            stage = spec.stage
            res = UnitResult(shard_path=spec.shard_path, entry=None,
                             object_keys={o.uid: o.object_key for o in spec.objects})
            for o in spec.objects:
                h = int(hashlib.sha1(f"{o.uid}/{stage.name}".encode()).hexdigest()[:8], 16)
                if h % FAIL_EVERY == 0:
                    res.failed[o.uid] = f"{o.path}: not a closed 2-manifold (synthetic)"
                elif stage.kind == "geometry":
                    res.done[o.uid] = {"norm_center": [0.0123456789, -0.0234567891,
                                                       0.0345678912],
                                       "norm_scale": 0.987654321}
                else:
                    res.done[o.uid] = {"views": 25, "timing": {
                        "total_s": 3.141, "cycles_s": 2.718, "load_s": 0.123,
                        "post_s": 0.045}}
            if res.done:
                res.entry = {"sha256": hashlib.sha256(spec.shard_path.encode()).hexdigest(),
                             "bytes": 250_000 * len(res.done), "objects": len(res.done),
                             "path": spec.shard_path, "kind": stage.kind, "key": stage.key}
                if stage.kind == "render":
                    res.entry["scene"] = stage.name
            t0, c0 = time.perf_counter(), time.process_time()
            on_result(spec, res)
            self.commits.append(time.perf_counter() - t0)
            self.cpu.append(time.process_time() - c0)
        self.ran = time.perf_counter() - self.started

    def close(self) -> None:
        pass


def build(out: Path, n: int, shard_size: int, scenes: tuple[str, ...] = SCENES) -> dict:
    """The synthetic build of ``n`` objects through run_stage; -> the driver's figures."""
    from shapegen_data.config import BuildConfig, replace
    from shapegen_data.pipeline.build import make_stage_geometry, run_stage
    from shapegen_data.pipeline.stage import Stage
    from shapegen_data.shards.index import DatasetState
    from shapegen_data.sources import Record

    cfg = replace(BuildConfig(), shard_size=shard_size)
    records = [Record(uid=uid_of(i), dataset="shapenet", category=uid_of(i)[:8],
                      model_id=uid_of(i)[9:], path=Path(f"/data/{uid_of(i)}.obj"),
                      rel_path=f"{uid_of(i)[:8]}/{uid_of(i)[9:]}/models/model_normalized.obj",
                      category_name="chair") for i in range(n)]
    t0 = time.perf_counter()
    with DatasetState(out) as state:
        state.index.update(root="/data", source="shapenet", config={"poses": {"views": 25}},
                           config_hash="0123456789abcdef")
        for i, rec in enumerate(records):  # what _prepare_objects records per source
            state.objects[rec.uid] = {
                "dataset": rec.dataset, "category": rec.category, "category_name": "chair",
                "model_id": rec.model_id, "split": ("train", "train", "val", "test")[i % 4],
                "source_path": rec.rel_path, "renders": {},
                "source_sha256": hashlib.sha256(rec.uid.encode()).hexdigest(),
                "source_stat": [123456 + i, 1797563833767259171 + i]}
            if i % 20000 == 19999:  # the synthetic set-up's own memory stays bounded
                state.save()
        for name in scenes:
            state.index["renders"][name] = {"scene": {"name": name}, "scene_hash": name}
        state.save()
    prepare = time.perf_counter() - t0
    stages = [make_stage_geometry(cfg)] + [
        Stage("render", name, f"renders/{name}", hashlib.sha1(name.encode()).hexdigest()[:16])
        for name in scenes]
    figures = {"objects": n, "prepare_s": prepare, "stages": {}}
    with DatasetState(out) as state:
        for st in stages:
            ex = InstantExecutor()
            t0 = time.perf_counter()
            run_stage(state, st, records, cfg, "/data", ex)
            total = time.perf_counter() - t0
            c = sorted(ex.commits)
            figures["stages"][st.name] = {
                "units": len(c), "plan_s": ex.started - t0, "total_s": total,
                "commit_median_s": statistics.median(c),
                "commit_p95_s": c[int(0.95 * (len(c) - 1))], "commit_max_s": c[-1],
                "commit_cpu_median_s": statistics.median(ex.cpu),
                "units_per_s": len(c) / ex.ran if ex.ran else float("inf")}
    figures["driver_peak_mb"] = peak_mb()
    return figures


# --------------------------------------------------------------------------- readers
def probe(out: Path, what: str) -> dict:
    """One reader measurement in this (fresh) process."""
    from shapegen_data.shards import open_dataset
    if what == "open":
        base = rss_mb()
        t0 = time.perf_counter()
        ds = open_dataset(out)
        t_open = time.perf_counter() - t0
        mem_open = rss_mb() - base
        t0 = time.perf_counter()
        n = len(ds.uids)
        t_uids = time.perf_counter() - t0
        return {"open_s": t_open, "open_mb": mem_open, "uids_s": t_uids,
                "uids_mb": rss_mb() - base, "peak_mb": peak_mb() - base, "uids": n}
    if what == "trainer":
        import torch  # noqa: F401 - imported before the clock, as a trainer has it
        from shapegen_data.sdfnet.data import ViewDataset, select_uids
        base = rss_mb()
        t0 = time.perf_counter()
        reader = open_dataset(out)
        uids = select_uids(reader, "train", "basic")
        ds = ViewDataset(str(out), uids, "basic", input_kind="img")
        t = time.perf_counter() - t0
        blob = pickle.dumps(ds)
        Path(out, ".bench-worker.pkl").write_bytes(blob)
        return {"trainer_s": t, "trainer_mb": rss_mb() - base, "train_uids": len(uids),
                "worker_pickle_bytes": len(blob)}
    if what == "worker":
        import torch  # noqa: F401
        base = rss_mb()
        t0 = time.perf_counter()
        ds = pickle.loads(Path(out, ".bench-worker.pkl").read_bytes())
        uid = ds.uids[len(ds.uids) // 2]
        info = ds.reader.info(uid)  # the reader opens: the worker can now read its items
        assert info["renders"]["basic"]
        return {"worker_start_s": time.perf_counter() - t0, "worker_mb": rss_mb() - base}
    if what == "inspect":
        from shapegen_data.shards.inspect import summary
        t0 = time.perf_counter()
        s = summary(out)
        res = {"inspect_s": time.perf_counter() - t0, "inspect_objects": s["objects"]}
        try:
            from shapegen_data.shards.inspect import write_index_json
        except ImportError:  # before the database the whole index was index.json itself
            return res
        t0 = time.perf_counter()
        with open(os.devnull, "w") as f:
            write_index_json(out, f)
        res["inspect_index_s"] = time.perf_counter() - t0
        return res
    if what == "verify":
        from shapegen_data.shards.verify import verify_dataset
        t0 = time.perf_counter()
        problems = verify_dataset(out)
        return {"verify_index_s": time.perf_counter() - t0, "verify_problems": len(problems)}
    raise SystemExit(f"unknown probe {what!r}")


def run_probe(out: Path, what: str) -> dict:
    cmd = [sys.executable, __file__, "--probe", what, "--dataset", str(out), "--code",
           str(CODE)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"probe {what} failed:\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def measure(n: int, shard_size: int, keep: Path | None, scenes: tuple[str, ...]) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix=f"bookkeeping-{n}-", dir=keep))
    out = tmp / "ds"
    try:
        fig = build(out, n, shard_size, scenes)
        for what in ("open", "trainer", "worker", "inspect", "verify"):
            fig.update(run_probe(out, what))
        fig["index_bytes"] = sum(p.stat().st_size for p in out.iterdir()
                                 if p.name.startswith("index"))
    finally:
        if keep is None:
            shutil.rmtree(tmp, ignore_errors=True)
    return fig


def _num(x: float) -> str:
    return f"{x:.0f}" if x >= 10 else f"{x:.2g}"


def table(rows: list[dict]) -> str:
    def worst(f: dict, key: str) -> float:
        return max(s[key] for s in f["stages"].values())

    def least(f: dict, key: str) -> float:
        return min(s[key] for s in f["stages"].values())

    cols = [("objects", lambda f: f"{f['objects']:,}"),
            ("plan s (worst stage)", lambda f: f"{worst(f, 'plan_s'):.2f}"),
            ("commit ms median/p95/max", lambda f: "{:.1f}/{:.1f}/{:.1f}".format(
                1e3 * worst(f, "commit_median_s"), 1e3 * worst(f, "commit_p95_s"),
                1e3 * worst(f, "commit_max_s"))),
            ("commit CPU ms median", lambda f: "{:.1f}".format(
                1e3 * worst(f, "commit_cpu_median_s"))),
            ("units/s (slowest stage)", lambda f: _num(least(f, "units_per_s"))),
            ("open_dataset s / MB", lambda f: f"{f['open_s']:.3f} / {f['open_mb']:.0f}"),
            ("uids s / MB", lambda f: f"{f['uids_s']:.2f} / {f['uids_mb']:.0f}"),
            ("trainer dataset s / MB", lambda f: f"{f['trainer_s']:.2f} / {f['trainer_mb']:.0f}"),
            ("worker start s", lambda f: f"{f['worker_start_s']:.3f}"),
            ("inspect s", lambda f: f"{f['inspect_s']:.2f}"),
            ("inspect --index s", lambda f: f"{f['inspect_index_s']:.1f}"
             if "inspect_index_s" in f else "-"),
            ("verify (index side) s", lambda f: f"{f['verify_index_s']:.1f}"),
            ("index MB", lambda f: f"{f['index_bytes'] / 1e6:.0f}"),
            ("driver peak MB", lambda f: f"{f['driver_peak_mb']:.0f}")]
    lines = ["| " + " | ".join(c for c, _ in cols) + " |",
             "|" + "---|" * len(cols)]
    for f in rows:
        lines.append("| " + " | ".join(fn(f) for _, fn in cols) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--objects", default="10000,100000,1000000",
                    help="comma-separated dataset sizes")
    ap.add_argument("--shard-size", type=int, default=128)
    ap.add_argument("--scenes", default=",".join(SCENES),
                    help="render sets after the geometry stage (comma-separated; '' none; "
                         "the trainer and worker probes need 'basic')")
    ap.add_argument("--code", default=str(REPO),
                    help="checkout whose shapegen_data is measured (default: this one)")
    ap.add_argument("--keep", type=Path, default=None,
                    help="make the datasets under this folder and keep them")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    ap.add_argument("--probe", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--dataset", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.probe:
        print(json.dumps(probe(args.dataset, args.probe)))
        return
    sizes = [int(s) for s in args.objects.split(",") if s.strip()]
    if not sizes or min(sizes) < 1:
        ap.error(f"--objects {args.objects!r}: expected positive sizes")
    if args.keep:
        args.keep.mkdir(parents=True, exist_ok=True)
    rows = []
    for n in sizes:
        t0 = time.perf_counter()
        rows.append(measure(n, args.shard_size, args.keep,
                            tuple(x for x in args.scenes.split(",") if x)))
        print(f"{n:,} objects measured in {time.perf_counter() - t0:.0f} s "
              f"(code: {CODE})", file=sys.stderr, flush=True)
    print(table(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    f = rows[-1]
    commit = max(s["commit_median_s"] for s in f["stages"].values())
    ups = min(s["units_per_s"] for s in f["stages"].values())
    cpu = max(s["commit_cpu_median_s"] for s in f["stages"].values())
    print(f"BENCH bookkeeping: {f['objects']:,} objects | commit {1e3 * commit:.1f} ms "
          f"({1e3 * cpu:.1f} ms CPU; goal at 1M <= 20) | driver {_num(ups)} units/s (>= 50) | open_dataset "
          f"{f['open_s']:.3f} s (<= 1), +{f['open_mb']:.0f} MB (<= 500) | worker start "
          f"{f['worker_start_s']:.3f} s (<= 2) | trainer dataset {f['trainer_s']:.2f} s")


if __name__ == "__main__":
    main()
