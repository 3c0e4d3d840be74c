"""Render stage benchmark: seconds per object, ours against the original's process model.

    python benchmarks/render.py                 # 3 fixture objects, 25 views, 256 px, 25 samples
    python benchmarks/render.py --quick         # 1 object, PSNR on 3 views

Prints, in one run:
- seconds per object, ours (one persistent worker, one render per view, the scene's denoiser
  settings) against a baseline with the original's process model: a fresh Python + bpy
  process per object, and every view rendered twice (image passes, then normals through an
  emission material), at Blender's default denoiser (OIDN HIGH, ACCURATE prefilter), both at
  equal samples, resolution and bounces; ours at the baseline's denoiser too, to separate
  the process model from the denoiser settings;
- the share of our wall time spent outside Cycles' own rendering (``render.render`` calls);
- PSNR of the RGB at each denoiser setting against a 256-sample render (HIGH denoiser),
  over the whole image and over the object's pixels.

The machine is shared: timings are noisy; run it alone for figures to quote.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from shapegen_data.config import CameraConfig, PoseConfig, load_scene, replace  # noqa: E402
from shapegen_data.geometry.normalize import load_normalized  # noqa: E402
from shapegen_data.render import RenderJob, RenderWorker  # noqa: E402
from shapegen_data.render.plan import plan_object  # noqa: E402


def fixtures() -> Path:
    env = os.environ.get("SHAPEGEN_FIXTURES")
    for cand in ([Path(env)] if env else []) + [REPO.parent / "shared" / "fixtures",
                                                 Path("/work/shared/fixtures")]:
        if cand.is_dir():
            return cand
    sys.exit("fixture meshes not found: set SHAPEGEN_FIXTURES")


OBJECTS = [  # car (29k faces), airplane (9k), sofa (8k, textured)
    "02958343/2cbe6850de4fa5a34a6a7ab072f22d7d",
    "02691156/a0d3a490ee1b74762a4947824596dce3",
    "04256520/756f665c27b349f705d26c901a1a5fe2",
]


def jobs(n: int) -> list[RenderJob]:
    root = fixtures() / "shapenet" / "ShapeNetCore.v2"
    out = []
    for rel in OBJECTS[:n]:
        path = root / rel / "models" / "model_normalized.obj"
        _, c, s = load_normalized(path)
        out.append(RenderJob(rel.replace("/", "_"), str(path), str(root), tuple(c), s, 0))
    return out


# --------------------------------------------------------------------------- baseline child
def baseline_child(plan_file: str, out_file: str) -> None:
    """One object the original way, in this fresh process: image passes, then a second
    render per view with an emission material that shows camera-space normals."""
    t0 = time.perf_counter()
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.dup2(devnull, 2)
    import bpy
    from shapegen_data.render import blender
    t_import = time.perf_counter() - t0
    with open(plan_file, "rb") as f:
        plan = pickle.load(f)
    blender.reset_blender()
    blender.select_device("cpu")
    blender.setup_scene(plan.resolution, plan.cycles, 0, plan.ambient, "CPU")
    work = Path(tempfile.mkdtemp(dir="/dev/shm" if os.path.isdir("/dev/shm") else None))
    blender.load_object(plan, work)
    vl = bpy.context.scene.view_layers[0]
    vl.use_pass_normal = False
    vl.use_pass_object_index = True  # the original's segmentation
    cycles = 0.0
    for view in plan.views:
        cycles += blender.render_view(plan, view, str(work / f"image_{view.index}.exr"))
    # second pass: every material replaced by an emission of the camera-space normal
    mat = bpy.data.materials.new("normals")
    nt = mat.node_tree
    nt.nodes.clear()
    geo = nt.nodes.new("ShaderNodeNewGeometry")
    vt = nt.nodes.new("ShaderNodeVectorTransform")
    vt.vector_type, vt.convert_from, vt.convert_to = "NORMAL", "WORLD", "CAMERA"
    ma = nt.nodes.new("ShaderNodeVectorMath")
    ma.operation = "MULTIPLY_ADD"
    ma.inputs[1].default_value = (0.5, 0.5, 0.5)
    ma.inputs[2].default_value = (0.5, 0.5, 0.5)
    em = nt.nodes.new("ShaderNodeEmission")
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(geo.outputs["Normal"], vt.inputs["Vector"])
    nt.links.new(vt.outputs["Vector"], ma.inputs[0])
    nt.links.new(ma.outputs["Vector"], em.inputs["Color"])
    nt.links.new(em.outputs["Emission"], out.inputs["Surface"])
    for o in bpy.data.objects:
        if o.type == "MESH":
            o.data.materials.clear()
            o.data.materials.append(mat)
    vl.use_pass_z = vl.use_pass_diffuse_color = vl.use_pass_object_index = False
    for view in plan.views:
        cycles += blender.render_view(plan, view, str(work / f"normal_{view.index}.exr"))
    Path(out_file).write_text(json.dumps({"cycles_s": cycles, "import_s": t_import,
                                          "child_s": time.perf_counter() - t0}))


def run_baseline(job, scene, cam, poses) -> dict:
    plan = plan_object(job, scene, cam, poses)
    with tempfile.TemporaryDirectory() as tmp:
        pf, of = Path(tmp) / "plan.pkl", Path(tmp) / "out.json"
        pf.write_bytes(pickle.dumps(plan))
        t = time.perf_counter()
        env = dict(os.environ, PYTHONPATH=str(REPO))
        subprocess.run([sys.executable, __file__, "--baseline-child", str(pf), str(of)],
                       check=True, env=env)
        wall = time.perf_counter() - t
        res = json.loads(of.read_text())
    res["total_s"] = wall
    return res


# --------------------------------------------------------------------------- ours
def timed_render(worker: RenderWorker, job: RenderJob, started: float | None) -> dict:
    """One object's timing; ``started``: when the worker was made (its start counts in)."""
    t = time.perf_counter() if started is None else started
    r = worker.render(job)
    timing = dict(r["attrs"]["timing"])
    timing["wall_s"] = time.perf_counter() - t
    return timing


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)


def denoiser_quality(job, scene, cam, views: int, ref_samples: int) -> list[dict]:
    poses = PoseConfig(dof=2, views=views)
    settings = [("reference", ref_samples, True, "HIGH", "ACCURATE"),
                ("none", scene.cycles.samples, False, "HIGH", "ACCURATE"),
                ("FAST", scene.cycles.samples, True, "FAST", "FAST"),
                ("BALANCED", scene.cycles.samples, True, "BALANCED", "FAST"),
                ("HIGH", scene.cycles.samples, True, "HIGH", "ACCURATE")]
    ref = None
    rows = []
    for name, samples, denoise, quality, prefilter in settings:
        sc = replace(scene, **{"cycles.samples": samples, "cycles.denoise": denoise,
                               "cycles.denoiser_quality": quality,
                               "cycles.denoise_prefilter": prefilter})
        with RenderWorker(sc, cam, poses, device="cpu") as w:
            r = w.render(job)
        if ref is None:
            ref = r
            continue
        obj = np.repeat(ref["mask"][..., None], 3, axis=-1)
        rows.append({"setting": name, "samples": samples, "prefilter": prefilter,
                     "cycles_s_per_view": r["attrs"]["timing"]["cycles_s"] / views,
                     "psnr_image": psnr(r["rgb"], ref["rgb"]),
                     "psnr_object": psnr(r["rgb"][obj], ref["rgb"][obj])})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--objects", type=int, default=3)
    ap.add_argument("--views", type=int, default=25)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--samples", type=int, default=25)
    ap.add_argument("--scene", default="basic")
    ap.add_argument("--psnr-views", type=int, default=5)
    ap.add_argument("--reference-samples", type=int, default=256)
    ap.add_argument("--quick", action="store_true", help="1 object, PSNR on 3 views")
    ap.add_argument("--skip-baseline", action="store_true")
    ap.add_argument("--skip-psnr", action="store_true")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--baseline-child", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.baseline_child:
        baseline_child(*a.baseline_child)
        return
    if a.quick:
        a.objects, a.psnr_views = 1, 3
    scene = replace(load_scene(a.scene), **{"cycles.samples": a.samples})
    cam = CameraConfig(resolution=a.resolution)
    poses = PoseConfig(dof=2, views=a.views)
    js = jobs(a.objects)
    report: dict = {"settings": {"objects": len(js), "views": a.views,
                                 "resolution": a.resolution, "samples": a.samples,
                                 "scene": a.scene, "cpu_count": os.cpu_count(),
                                 "denoiser": scene.cycles.denoiser_quality,
                                 "prefilter": scene.cycles.denoise_prefilter}}
    high = replace(scene, **{"cycles.denoiser_quality": "HIGH",
                             "cycles.denoise_prefilter": "ACCURATE"})
    report["ours"], report["ours_high"], report["baseline"] = [], [], []
    t_made = time.perf_counter()
    # interleaved per object, so the load of a shared machine hits all three alike
    with RenderWorker(scene, cam, poses, device="cpu") as w_ours, \
            RenderWorker(high, cam, poses, device="cpu") as w_high:
        for k, job in enumerate(js):
            report["ours"].append(timed_render(w_ours, job, t_made if k == 0 else None))
            t_high = time.perf_counter() if k == 0 else None
            report["ours_high"].append(timed_render(w_high, job, t_high))
            if not a.skip_baseline:
                report["baseline"].append(run_baseline(job, high, cam, poses))
            report["ours"][-1]["uid"] = report["ours_high"][-1]["uid"] = job.uid
            if not a.skip_baseline:
                report["baseline"][-1]["uid"] = job.uid
    if a.skip_baseline:
        del report["baseline"]
    ours = report["ours"]
    if not a.skip_psnr:
        report["psnr"] = denoiser_quality(js[0], scene, cam, a.psnr_views,
                                          a.reference_samples)

    def per_object(rows, key="wall_s"):
        return float(np.mean([r.get(key, r["total_s"]) for r in rows]))

    def outside(rows, key="wall_s"):
        total = sum(r.get(key, r["total_s"]) for r in rows)
        return 1.0 - sum(r["cycles_s"] for r in rows) / total

    summary = {
        "ours_s_per_object": per_object(ours),
        "ours_s_per_object_steady": per_object(ours[1:] or ours, "total_s"),
        "ours_outside_cycles_share": outside(ours),
        "ours_outside_cycles_share_steady": outside(ours[1:] or ours, "total_s"),
        "ours_high_denoiser_s_per_object": per_object(report["ours_high"]),
    }
    if "baseline" in report:
        summary["baseline_s_per_object"] = per_object(report["baseline"], "total_s")
        summary["baseline_outside_cycles_share"] = outside(report["baseline"], "total_s")
        summary["speedup"] = summary["baseline_s_per_object"] / summary["ours_s_per_object"]
        summary["speedup_process_model_only"] = (summary["baseline_s_per_object"]
                                                 / summary["ours_high_denoiser_s_per_object"])
    report["summary"] = summary
    if a.json:
        print(json.dumps(report))
        return
    s = report["settings"]
    print(f"{s['objects']} objects x {s['views']} views, {s['resolution']} px, "
          f"{s['samples']} samples, scene {s['scene']}, {s['cpu_count']} CPUs (shared: noisy)")
    print(f"  ours ({s['denoiser']}/{s['prefilter']}):  {summary['ours_s_per_object']:6.2f} "
          f"s/object (first includes worker start; steady "
          f"{summary['ours_s_per_object_steady']:.2f}), outside Cycles "
          f"{100 * summary['ours_outside_cycles_share']:.1f} % "
          f"(steady {100 * summary['ours_outside_cycles_share_steady']:.1f} %)")
    print(f"  ours (HIGH/ACCURATE): {summary['ours_high_denoiser_s_per_object']:6.2f} s/object")
    if "baseline" in report:
        print(f"  baseline (fresh process + normals pass, HIGH): "
              f"{summary['baseline_s_per_object']:6.2f} s/object, outside Cycles "
              f"{100 * summary['baseline_outside_cycles_share']:.1f} %")
        print(f"  speed-up {summary['speedup']:.2f}x (process model alone, equal denoiser: "
              f"{summary['speedup_process_model_only']:.2f}x)")
    for k, row in enumerate(report["ours"]):
        line = f"    {row['uid']}: ours {row['wall_s']:.2f} s, ours HIGH " \
               f"{report['ours_high'][k]['wall_s']:.2f} s"
        if "baseline" in report:
            line += f", baseline {report['baseline'][k]['total_s']:.2f} s"
        print(line + (" (ours include the workers' start)" if k == 0 else ""))
    for row in report.get("psnr", []):
        print(f"  denoiser {row['setting']:8s} ({row['samples']} samples): "
              f"{row['cycles_s_per_view']:.3f} s/view in Cycles, PSNR vs "
              f"{a.reference_samples} samples: image {row['psnr_image']:.2f} dB, object "
              f"{row['psnr_object']:.2f} dB")


if __name__ == "__main__":
    main()
