"""Benchmark: seconds per mesh pair at the paper's 300K / 100K points, ours against a
straightforward single-threaded implementation of the same definitions, and the sampling
floor's seconds per object.

    python benchmarks/metrics.py [--repeats 3] [--floor-samples 10000,100000] [--json]

"Simple" is what one writes from the formulas: one function per metric (CD, NC, and the
F-score at each threshold), each building its own KD-trees and querying on one thread.
"Ours" is shapegen_data.eval: one tree and one query per direction, all cores, every
threshold read from the same sorted distances. Both get the same sampled points and must
give the same numbers (checked). Times are the best of --repeats interleaved rounds
(other processes on a shared machine slow every variant alike).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from shapegen_data.eval import (DEFAULT_THRESHOLDS, sampling_floor,  # noqa: E402
                                score_meshes, score_point_clouds, threshold_key)
from shapegen_data.geometry.normalize import load_normalized  # noqa: E402
from shapegen_data.geometry.surface import sample_surface  # noqa: E402

SHAPENET = "shapenet/ShapeNetCore.v2"
CAR = f"{SHAPENET}/02958343/2cbe6850de4fa5a34a6a7ab072f22d7d/models/model_normalized.obj"
SHIP = f"{SHAPENET}/04530566/5ab59d297f4534876dad87cc54a5dfee/models/model_normalized.obj"
ABC = "abc/abc_0000_obj_v00/00000005/00000005_d4fe04f0f5f84b52bd4f10e4_trimesh_000.obj"


def fixtures_dir() -> Path:
    env = os.environ.get("SHAPEGEN_FIXTURES")
    if env:
        return Path(env)
    local = Path(__file__).resolve().parents[2] / "shared" / "fixtures"
    return local if local.exists() else Path("/work/shared/fixtures")


def meshes():
    """(name, vertices, faces) of the fixtures found, else an icosphere."""
    out = []
    for name, rel in (("car", CAR), ("ship", SHIP), ("abc-part", ABC)):
        p = fixtures_dir() / rel
        if p.is_file():
            m, _, _ = load_normalized(p)
            out.append((name, np.asarray(m.vertices), np.asarray(m.faces)))
    if not out:
        import trimesh
        s = trimesh.creation.icosphere(subdivisions=6, radius=0.5)
        out.append(("icosphere", np.asarray(s.vertices), np.asarray(s.faces)))
    return out


# --------------------------------------------------------------------------- the simple one
def _nn(src, tgt):
    return cKDTree(tgt).query(src, k=1, workers=1)


def simple_chamfer(a, b):
    return _nn(a, b)[0].mean() + _nn(b, a)[0].mean()


def simple_normal_consistency(a, an, b, bn):
    _, i = _nn(a, b)
    _, j = _nn(b, a)
    an = an / np.linalg.norm(an, axis=1, keepdims=True)
    bn = bn / np.linalg.norm(bn, axis=1, keepdims=True)
    return 0.5 * (np.abs((an * bn[i]).sum(1)).mean() + np.abs((bn * an[j]).sum(1)).mean())


def simple_fscore(a, b, t):
    precision = (_nn(a, b)[0] < t).mean()
    recall = (_nn(b, a)[0] < t).mean()
    return 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)


def simple_scores(a, an, b, bn, thresholds=DEFAULT_THRESHOLDS):
    out = {"cd": simple_chamfer(a, b), "nc": simple_normal_consistency(a, an, b, bn)}
    for t in thresholds:
        out[threshold_key(t)] = simple_fscore(a, b, t)
    return out


def interleaved(repeats: int, fns: dict) -> tuple[dict, dict]:
    """Best seconds and last value of each function, run in alternating rounds (so a load
    spike from other processes hits every variant alike)."""
    best = {k: float("inf") for k in fns}
    value = {}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            value[k] = fn()
            best[k] = min(best[k], time.perf_counter() - t0)
    return best, value


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--pred-points", type=int, default=300_000)
    ap.add_argument("--gt-points", type=int, default=100_000)
    ap.add_argument("--floor-samples", default="10000,100000")
    ap.add_argument("--json", action="store_true", help="Print one JSON object.")
    args = ap.parse_args(argv)
    floor_ns = tuple(int(x) for x in args.floor_samples.split(","))
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")

    found = meshes()
    name, v, f = found[0]
    rng = np.random.default_rng(0)
    # the prediction: the ground truth a little smaller and shifted, as a reconstruction
    pv = v * 0.98 + [0.004, -0.002, 0.003]
    t0 = time.perf_counter()
    p, pn = sample_surface(pv, f, args.pred_points, rng)
    g, gn = sample_surface(v, f, args.gt_points, rng)
    t_sample = time.perf_counter() - t0

    t, val = interleaved(args.repeats, {
        "simple_single_thread": lambda: simple_scores(p, pn, g, gn),
        "ours_one_thread": lambda: score_point_clouds(p, g, pn, gn, workers=1),
        "ours": lambda: score_point_clouds(p, g, pn, gn),
    })
    for k, ref in val["simple_single_thread"].items():
        for variant in ("ours", "ours_one_thread"):
            if not np.isclose(val[variant][k], ref, rtol=1e-9, atol=1e-12):
                raise SystemExit(f"mismatch on {k}: {variant} {val[variant][k]} vs {ref}")
    t_full, _ = interleaved(args.repeats, {"score_meshes": lambda: score_meshes(
        pv, f, v, f, pred_points=args.pred_points, gt_points=args.gt_points,
        compute_iou=False)})

    import trimesh
    ico = trimesh.creation.icosphere(subdivisions=6, radius=0.5)
    iv, jf = np.asarray(ico.vertices), np.asarray(ico.faces)
    t_iou, iou_val = interleaved(1, {"iou": lambda: score_meshes(
        iv * 0.97, jf, iv, jf, pred_points=1000, gt_points=1000, compute_iou=True)})

    t_floor, floors = interleaved(1, {f"N={n}": (lambda n=n: sampling_floor(found, samples=(n,)))
                                      for n in floor_ns})
    n_obj = len(next(iter(floors.values())).uids)
    floor_per_object = {k: s / n_obj for k, s in t_floor.items()}

    report = {
        "machine": {"cpus": os.cpu_count(), "load_average_at_start": load},
        "pair": {"mesh": name, "faces": int(len(f)), "pred_points": args.pred_points,
                 "gt_points": args.gt_points, "repeats": args.repeats},
        "seconds_per_pair": {**t, "speedup": t["simple_single_thread"] / t["ours"],
                             "sampling_both_clouds": t_sample,
                             "score_meshes_without_iou": t_full["score_meshes"],
                             "iou_2x100K_points_icosphere_81920_faces": t_iou["iou"]},
        "floor_seconds_per_object": floor_per_object,
        "floor_objects": next(iter(floors.values())).uids,
        "scores": {k: val["ours"][k] for k in ("cd", "nc", "fs@1")},
        "iou_check": {"iou_uniform": iou_val["iou"]["iou_uniform"], "expected": 0.97 ** 3},
    }
    if args.json:
        print(json.dumps(report))
        return 0
    s = report["seconds_per_pair"]
    print(f"metrics benchmark: {name} ({len(f)} faces), {args.pred_points} / {args.gt_points} "
          f"points, {os.cpu_count()} CPU(s), load average {load:.1f} at start, best of "
          f"{args.repeats} interleaved rounds")
    print(f"  CD + NC + 6 F-scores, simple single-threaded : "
          f"{s['simple_single_thread']:.3f} s/pair")
    print(f"  CD + NC + 6 F-scores, ours on one thread     : {s['ours_one_thread']:.3f} s/pair")
    print(f"  CD + NC + 6 F-scores, ours (all cores)       : {s['ours']:.3f} s/pair "
          f"({s['speedup']:.1f}x the simple one)")
    print(f"  sampling 300K + 100K points                  : {s['sampling_both_clouds']:.3f} s")
    print(f"  score_meshes end to end, no IoU              : "
          f"{s['score_meshes_without_iou']:.3f} s/pair")
    print(f"  IoU, 100K uniform + 100K near points, 2 meshes of 81920 faces: "
          f"{s['iou_2x100K_points_icosphere_81920_faces']:.3f} s/pair")
    objs = report["floor_objects"]
    print(f"  sampling floor ({len(objs)} objects: {', '.join(objs)}): "
          + ", ".join(f"{k}: {sec:.3f} s/object" for k, sec in floor_per_object.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
