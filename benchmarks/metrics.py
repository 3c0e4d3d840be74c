"""Benchmark: seconds per mesh pair at the paper's 300K / 100K points, ours against the
original's own evaluation code, and the sampling floor's seconds per object.

    python benchmarks/metrics.py [--repeats 5] [--floor-samples 10000,100000] [--json]

"Original" is the point-cloud part of SDFNet's ``eval_mesh`` (its utils.py), written from
its definitions: the predicted cloud cast to float32 as it does, ``distance_p2p`` once per
direction (a pykdtree KDTree on the target cloud, as its libkdtree is, threaded with OpenMP;
both normals normalized inside each call; |n . n_nn|), ``calculate_fscore`` once per
threshold (0.5, 1, 2, 5, 10, 20 %), CD = accuracy + completeness, NC their normals' mean.
"Ours" is shapegen_data.eval (one Morton-ordered cloud and tree per cloud for both
directions, built on two threads, exact float64 distances, every threshold from the same
distances, scores taken in Morton order). "Simple" (timed once) is an independent float64
computation with scipy's cKDTree on one thread; ours must equal it to 1e-9 (NC to 1e-6: float32 normals are made unit
in float32) and the original to its float32 precision (checked). Times are the best of --repeats interleaved rounds (other processes on a shared
machine slow every variant alike); CPU seconds (all threads) are given beside wall seconds.
End to end ("BENCH metrics_sampled"): score_meshes, surface sampling included on both sides
(300K predicted, 100K GT points, the metrics' sampler: points grouped by face, float32), against
eval_mesh with its own sampling (trimesh's ``mesh.sample`` on both meshes), interleaved rounds;
the values agree to sampling noise (checked to 2 %).
The last line ("BENCH ...") is the figure beside its baseline, for ``make bench``.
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

try:
    from pykdtree.kdtree import KDTree as PyKDTree
except ImportError:  # the original's own tree; without it the baseline row is skipped
    PyKDTree = None

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from shapegen_data.eval import (DEFAULT_THRESHOLDS, sampling_floor,  # noqa: E402
                                score_meshes, score_point_clouds, threshold_key)
from shapegen_data.geometry.normalize import load_normalized  # noqa: E402
from shapegen_data.geometry.surface import (sample_surface,  # noqa: E402
                                            sample_surface_unordered)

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
    a, an, b, bn = (np.asarray(x, dtype=np.float64) for x in (a, an, b, bn))
    out = {"cd": simple_chamfer(a, b), "nc": simple_normal_consistency(a, an, b, bn)}
    for t in thresholds:
        out[threshold_key(t)] = simple_fscore(a, b, t)
    return out


# ------------------------------------------------- the original's eval_mesh (SDFNet utils.py)
def original_distance_p2p(points_src, normals_src, points_tgt, normals_tgt):
    """Its distance_p2p: a KD-tree on the target, one query, |n . n_nn| of unit normals."""
    kdtree = PyKDTree(points_tgt)
    dist, idx = kdtree.query(points_src)
    normals_src = normals_src / np.linalg.norm(normals_src, axis=-1, keepdims=True)
    normals_tgt = normals_tgt / np.linalg.norm(normals_tgt, axis=-1, keepdims=True)
    normals_dot_product = np.abs((normals_tgt[idx] * normals_src).sum(axis=-1))
    return dist, normals_dot_product


def original_calculate_fscore(accuracy, completeness, threshold):
    recall = np.sum(completeness < threshold) / len(completeness)
    precision = np.sum(accuracy < threshold) / len(accuracy)
    if precision + recall > 0:
        fscore = 2 * recall * precision / (recall + precision)
    else:
        fscore = 0
    return fscore, precision, recall


def original_scores(pointcloud, normals, pointcloud_gt, normals_gt):
    """eval_mesh's point-cloud metrics (its iou part aside), as it computes them."""
    pointcloud = pointcloud.astype(np.float32)  # eval_mesh casts the sampled cloud
    completeness, normals_completeness = original_distance_p2p(
        pointcloud_gt, normals_gt, pointcloud, normals)
    accuracy, normals_accuracy = original_distance_p2p(
        pointcloud, normals, pointcloud_gt, normals_gt)
    out = {}
    for thres in [0.5, 1, 2, 5, 10, 20]:
        fscore, _, _ = original_calculate_fscore(accuracy, completeness, thres / 100.)
        out[threshold_key(thres / 100.)] = fscore
    accuracy = accuracy.mean()
    normals_accuracy = normals_accuracy.mean()
    completeness = completeness.mean()
    normals_completeness = normals_completeness.mean()
    out["cd"] = completeness + accuracy
    out["nc"] = 0.5 * (normals_completeness + normals_accuracy)
    return out


def original_eval_mesh(pred_vertices, pred_faces, gt_vertices, gt_faces, pred_points,
                       gt_points):
    """eval_mesh with its sampling: the mesh loaded into trimesh, ``mesh.sample(n,
    return_index=True)`` and the faces' normals, as the original does for the prediction (the
    ground truth sampled the same way, as score_meshes samples both), then its metrics."""
    import trimesh
    mesh = trimesh.Trimesh(pred_vertices, pred_faces, process=False)
    pointcloud, idx = mesh.sample(pred_points, return_index=True)
    normals = mesh.face_normals[idx]
    gt = trimesh.Trimesh(gt_vertices, gt_faces, process=False)
    pointcloud_gt, idx_gt = gt.sample(gt_points, return_index=True)
    normals_gt = gt.face_normals[idx_gt].astype(np.float32)  # stored as float32, as ours
    return original_scores(pointcloud, normals, pointcloud_gt.astype(np.float32), normals_gt)


def original_sample(vertices, faces, n):
    """The original's sampling alone: trimesh's mesh.sample and the faces' normals."""
    import trimesh
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    points, idx = mesh.sample(n, return_index=True)
    return points, mesh.face_normals[idx]


ROUNDS: dict = {}  # name -> [wall seconds of each round], of the last interleaved() call


def interleaved(repeats: int, fns: dict) -> tuple[dict, dict, dict]:
    """Best wall seconds, the CPU seconds of that round and the last value of each function,
    run in alternating rounds (so a load spike from other processes hits every variant
    alike). Every round's wall seconds are left in ROUNDS."""
    best = {k: float("inf") for k in fns}
    cpu = {k: float("nan") for k in fns}
    value = {}
    ROUNDS.clear()
    for _ in range(repeats):
        for k, fn in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            value[k] = fn()
            wall, c = time.perf_counter() - t0, time.process_time() - c0
            ROUNDS.setdefault(k, []).append(wall)
            if wall < best[k]:
                best[k], cpu[k] = wall, c
    return best, value, cpu


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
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

    # the points as stored (float32 surface samples, as the original's clouds)
    p, pn, g, gn = (np.asarray(x, dtype=np.float32) for x in (p, pn, g, gn))
    fns = {"ours": lambda: score_point_clouds(p, g, pn, gn)}
    if PyKDTree is not None:
        fns["original_eval_mesh"] = lambda: original_scores(p, pn, g, gn)
    t, val, cpu = interleaved(args.repeats, fns)
    round_ratio = (float(np.median(np.asarray(ROUNDS["original_eval_mesh"])
                                   / np.asarray(ROUNDS["ours"])))
                   if "original_eval_mesh" in ROUNDS else None)
    t1, val1, cpu1 = interleaved(1, {
        "ours_one_thread": lambda: score_point_clouds(p, g, pn, gn, workers=1),
        "simple_single_thread": lambda: simple_scores(p, pn, g, gn)})
    t.update(t1), val.update(val1), cpu.update(cpu1)
    for k, ref in val["simple_single_thread"].items():
        rtol = 1e-6 if k == "nc" else 1e-9  # float32 normals are made unit in float32
        for variant in ("ours", "ours_one_thread"):
            if not np.isclose(val[variant][k], ref, rtol=rtol, atol=1e-12):
                raise SystemExit(f"mismatch on {k}: {variant} {val[variant][k]} vs {ref}")
    if "original_eval_mesh" in val:  # float32 distances: 1e-6 relative; F-scores to a few
        for k, ref in val["original_eval_mesh"].items():  # points in 300K at a threshold
            tol = dict(rtol=1e-5, atol=1e-7) if k in ("cd", "nc") else dict(rtol=0, atol=1e-4)
            if not np.isclose(val["ours"][k], ref, **tol):
                raise SystemExit(f"mismatch on {k}: ours {val['ours'][k]} vs original {ref}")
    # end to end, surface sampling included on both sides (300K predicted, 100K GT points)
    full = {"score_meshes": lambda: score_meshes(
        pv, f, v, f, pred_points=args.pred_points, gt_points=args.gt_points,
        compute_iou=False)}
    if PyKDTree is not None:
        full["original_eval_mesh_sampled"] = lambda: original_eval_mesh(
            pv, f, v, f, args.pred_points, args.gt_points)
    t_full, val_full, _ = interleaved(args.repeats, full)
    full_rounds = {k: list(r) for k, r in ROUNDS.items()}
    if "original_eval_mesh_sampled" in val_full:  # other draws: sampling noise only
        for k in ("cd", "nc", "fs@1"):
            ref = val_full["original_eval_mesh_sampled"][k]
            if not np.isclose(val_full["score_meshes"][k], ref, rtol=0.02):
                raise SystemExit(f"mismatch on {k}: score_meshes {val_full['score_meshes'][k]}"
                                 f" vs original eval_mesh {ref}")
    t_samp, _, _ = interleaved(args.repeats, {
        "ours": lambda: sample_surface_unordered(pv, f, args.pred_points, rng),
        "original_trimesh": lambda: original_sample(pv, f, args.pred_points)})
    samp_rounds = {k: list(r) for k, r in ROUNDS.items()}

    import trimesh
    ico = trimesh.creation.icosphere(subdivisions=6, radius=0.5)
    iv, jf = np.asarray(ico.vertices), np.asarray(ico.faces)
    t_iou, iou_val, _ = interleaved(1, {"iou": lambda: score_meshes(
        iv * 0.97, jf, iv, jf, pred_points=1000, gt_points=1000, compute_iou=True)})

    t_floor, floors, _ = interleaved(1, {f"N={n}": (lambda n=n: sampling_floor(found, samples=(n,)))
                                      for n in floor_ns})
    n_obj = len(next(iter(floors.values())).uids)
    floor_per_object = {k: s / n_obj for k, s in t_floor.items()}

    report = {
        "machine": {"cpus": os.cpu_count(), "load_average_at_start": load},
        "pair": {"mesh": name, "faces": int(len(f)), "pred_points": args.pred_points,
                 "gt_points": args.gt_points, "repeats": args.repeats},
        "seconds_per_pair": {**t, "speedup_vs_simple": t["simple_single_thread"] / t["ours"],
                             "speedup_vs_original": (t["original_eval_mesh"] / t["ours"]
                                                     if "original_eval_mesh" in t else None),
                             "speedup_vs_original_median_round": round_ratio,
                             "sampling_both_clouds": t_sample,
                             "score_meshes_without_iou": t_full["score_meshes"],
                             "original_eval_mesh_sampled": t_full.get(
                                 "original_eval_mesh_sampled"),
                             "end_to_end_rounds": full_rounds,
                             "sampling_300K_ours": t_samp["ours"],
                             "sampling_300K_original_trimesh": t_samp["original_trimesh"],
                             "sampling_rounds": samp_rounds,
                             "iou_2x100K_points_icosphere_81920_faces": t_iou["iou"]},
        "floor_seconds_per_object": floor_per_object,
        "floor_objects": next(iter(floors.values())).uids,
        "cpu_seconds_per_pair": cpu,
        "scores": {k: val["ours"][k] for k in ("cd", "nc", "fs@1")},
        "original_scores": ({k: float(val["original_eval_mesh"][k]) for k in ("cd", "nc", "fs@1")}
                            if "original_eval_mesh" in val else None),
        "iou_check": {"iou_uniform": iou_val["iou"]["iou_uniform"], "expected": 0.97 ** 3},
    }
    if args.json:
        print(json.dumps(report))
        return 0
    s, c = report["seconds_per_pair"], report["cpu_seconds_per_pair"]
    print(f"metrics benchmark: {name} ({len(f)} faces), {args.pred_points} / {args.gt_points} "
          f"points, {os.cpu_count()} CPU(s), load average {load:.1f} at start, best of "
          f"{args.repeats} interleaved rounds (CPU seconds of all threads in brackets)")
    if "original_eval_mesh" in s:
        print(f"  CD + NC + 6 F-scores, original eval_mesh     : "
              f"{s['original_eval_mesh']:.3f} s/pair [{c['original_eval_mesh']:.3f} cpu]")
    else:
        print("  CD + NC + 6 F-scores, original eval_mesh     : skipped (pykdtree missing)")
    print(f"  CD + NC + 6 F-scores, ours (all cores)       : {s['ours']:.3f} s/pair "
          f"[{c['ours']:.3f} cpu]")
    print(f"  CD + NC + 6 F-scores, ours on one thread     : {s['ours_one_thread']:.3f} s/pair")
    print(f"  CD + NC + 6 F-scores, simple float64, 1 thread: "
          f"{s['simple_single_thread']:.3f} s/pair (values checked equal to ours)")
    print(f"  sampling 300K + 100K points                  : {s['sampling_both_clouds']:.3f} s")
    print(f"  score_meshes end to end, no IoU              : "
          f"{s['score_meshes_without_iou']:.3f} s/pair")
    if s["original_eval_mesh_sampled"] is not None:
        print(f"  end to end with sampling, original eval_mesh : "
              f"{s['original_eval_mesh_sampled']:.3f} s/pair (trimesh mesh.sample, both "
              "clouds)")
    print(f"  sampling 300K points, ours (unordered, f32)  : {s['sampling_300K_ours']:.3f} s"
          f" | original (trimesh) {s['sampling_300K_original_trimesh']:.3f} s")
    print(f"  IoU, 100K uniform + 100K near points, 2 meshes of 81920 faces: "
          f"{s['iou_2x100K_points_icosphere_81920_faces']:.3f} s/pair")
    objs = report["floor_objects"]
    print(f"  sampling floor ({len(objs)} objects: {', '.join(objs)}): "
          + ", ".join(f"{k}: {sec:.3f} s/object" for k, sec in floor_per_object.items()))
    if s["original_eval_mesh_sampled"] is not None:
        e2e = s["end_to_end_rounds"]
        ratios = (np.asarray(e2e["original_eval_mesh_sampled"])
                  / np.asarray(e2e["score_meshes"]))
        print(f"BENCH metrics_sampled: score_meshes {s['score_meshes_without_iou']:.3f} s/pair"
              f" | original eval_mesh with its sampling {s['original_eval_mesh_sampled']:.3f}"
              f" s/pair | {s['original_eval_mesh_sampled'] / s['score_meshes_without_iou']:.2f}x"
              f" best vs best, round ratios min {ratios.min():.2f}x median "
              f"{np.median(ratios):.2f}x, load {load:.1f}")
    if s["speedup_vs_original"] is not None:
        print(f"BENCH metrics: ours {s['ours']:.3f} s/pair | original eval_mesh "
              f"{s['original_eval_mesh']:.3f} s/pair | {s['speedup_vs_original']:.2f}x best vs "
              f"best, {s['speedup_vs_original_median_round']:.2f}x median of the rounds' ratios, "
              f"{c['original_eval_mesh'] / c['ours']:.2f}x cpu")
    else:
        print(f"BENCH metrics: ours {s['ours']:.3f} s/pair | original eval_mesh skipped "
              "(no pykdtree)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
