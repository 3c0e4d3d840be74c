"""Render stage benchmark: seconds per object on Basic and LRBg, ours against the original's
process model, at equal Cycles and denoiser settings, in one run.

    python benchmarks/render.py                   # basic and lrbg, 2 objects, 25 views, 256 px
    python benchmarks/render.py --quick           # 1 object, 10 views, PSNR on 3 views
    python benchmarks/render.py --denoisers preset  # only the presets' own denoiser settings
    python benchmarks/render.py --scenes lrbg --objects 3 --json
    python benchmarks/render.py --scenes lrbg --denoisers preset \
        --set cycles.adaptive_threshold=1.0   # ours changed (the baseline keeps its settings)
    python benchmarks/render.py --scenes lrbg --variant cycles.denoise=false \
        --variant cycles.adaptive_threshold=1.0,cycles.denoise_guides=RGB  # ours vs ours

For each preset, interleaved per object (a shared machine's load hits all alike):
- ours: one persistent worker (started and warmed on another object first, as in a build,
  where it renders object after object), one render per view, each view traced, denoised
  and written only inside the object's projected bounding box (``cycles.crop_to_object``),
  no light tree (``cycles.light_tree``: with one or two lamps it only costs time), adaptive
  sampling as the presets set it (threshold 0.01 on LRBg, 0.05 on Basic, at least 4 of
  the 25 samples);
- baseline, the original's process model: a fresh Python + bpy process per object, the whole
  frame, no adaptive sampling (2.79 had none), on LRBg every lamp hidden and shown again
  before each view (the original's jitter_lights), and every view rendered twice (image
  passes, then normals through an emission material); the same samples, bounces,
  resolution, denoiser quality and prefilter as ours, once at each preset's own denoiser
  settings and once at Blender's default (HIGH quality, ACCURATE prefilter).
Both as wall seconds and as CPU seconds (all threads; steadier on a loaded machine), and the
share of our wall time outside Cycles' ``render.render`` calls. Then the quality check: PSNR
of the RGB on the object's pixels against a reference of 256 samples (denoiser HIGH), for
today's images (the same scene over the whole frame, without adaptive sampling) and ours;
ours must stay within 1 dB.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from shapegen_data.config import (CameraConfig, PoseConfig, load_scene, replace,  # noqa: E402
                                 replace_checked)
from shapegen_data.errors import ConfigError  # noqa: E402
from shapegen_data.geometry.normalize import load_normalized  # noqa: E402
from shapegen_data.render import RenderJob, RenderWorker  # noqa: E402
from shapegen_data.render.backgrounds import bundled_backgrounds, list_photos  # noqa: E402
from shapegen_data.render.backgrounds import photo_sizes  # noqa: E402
from shapegen_data.render.names import LAMP_OBJECTS  # noqa: E402
from shapegen_data.render.plan import plan_object  # noqa: E402


def fixtures() -> Path:
    env = os.environ.get("SHAPEGEN_FIXTURES")
    for cand in ([Path(env)] if env else []) + [REPO.parent / "shared" / "fixtures",
                                                 Path("/work/shared/fixtures")]:
        if cand.is_dir():
            return cand
    sys.exit("fixture meshes not found: set SHAPEGEN_FIXTURES")


OBJECTS = [  # sofa (8k faces, textured), car (29k), airplane (9k)
    "04256520/756f665c27b349f705d26c901a1a5fe2",
    "02958343/2cbe6850de4fa5a34a6a7ab072f22d7d",
    "02691156/a0d3a490ee1b74762a4947824596dce3",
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
    renderer = blender.BlenderRenderer("cpu")
    renderer.setup_scene(plan.camera.resolution, plan.scene.cycles,
                         float(plan.scene.lights.ambient))
    work = Path(tempfile.mkdtemp(dir="/dev/shm" if os.path.isdir("/dev/shm") else None))
    renderer.load_object(plan, work)
    vl = bpy.context.scene.view_layers[0]
    vl.use_pass_normal = False
    vl.use_pass_object_index = True  # the original's segmentation
    cycles = 0.0
    # The original's jitter_lights (LRBg: more than one light type) hid every lamp and showed
    # it again before each view; Basic left its one lamp alone. Those writes are its own cost
    # (each makes Blender rebuild the depsgraph's relations), so the process model keeps them;
    # the lamp powers then are set_light's (the images are ours to the bit).
    jitter = len(plan.scene.lights.types) > 1
    lamps = [bpy.data.objects[n] for n in LAMP_OBJECTS.values()]
    for view in plan.views:
        for lamp in lamps if jitter else ():
            lamp.hide_render = True
            lamp.hide_render = False
        cycles += renderer.render_view(plan, view, str(work / f"image_{view.index}.exr"))[0]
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
    bpy.context.scene.cycles.use_denoising = False  # the original's normals pass
    vl.use_pass_z = vl.use_pass_diffuse_color = vl.use_pass_object_index = False
    for view in plan.views:
        cycles += renderer.render_view(plan, view, str(work / f"normal_{view.index}.exr"))[0]
    Path(out_file).write_text(json.dumps({"cycles_s": cycles, "import_s": t_import,
                                          "child_s": time.perf_counter() - t0}))


#: The original's sampling (Blender 2.79 had no adaptive sampling) over the whole frame: the
#: baseline's, and the "today" images' that ours must stay within 1 dB of.
ORIGINAL_SAMPLING = {"cycles.crop_to_object": False, "cycles.adaptive_threshold": 0.0}


def run_baseline(job, scene, cam, poses, sizes) -> dict:
    """The original's process model for one object; wall and CPU seconds (the child's)."""
    plan = plan_object(job, replace(scene, **ORIGINAL_SAMPLING), cam, poses, sizes)
    with tempfile.TemporaryDirectory() as tmp:
        pf, of = Path(tmp) / "plan.pkl", Path(tmp) / "out.json"
        pf.write_bytes(pickle.dumps(plan))
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        env = dict(os.environ, PYTHONPATH=str(REPO))
        subprocess.run([sys.executable, __file__, "--baseline-child", str(pf), str(of)],
                       check=True, env=env)
        wall = time.perf_counter() - t
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        res = json.loads(of.read_text())
    res["total_s"] = wall
    res["cpu_s"] = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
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


def quality(job, scene, ours, cam, views: int, ref_samples: int, photos, label: str
            ) -> list[dict]:
    """PSNR on the object's pixels against a many-sample reference of ``scene``: today's
    images (``scene`` without crop or adaptive sampling) and ours (the scene ``ours``)."""
    poses = PoseConfig(dof=3, views=views)
    settings = [("reference", {"cycles.samples": ref_samples, "cycles.denoiser_quality": "HIGH",
                               "cycles.denoise_prefilter": "ACCURATE",
                               "cycles.crop_to_object": False,
                               # every pixel its 256 samples: a reference that stops where
                               # ours stops would share our early samples and flatter us
                               "cycles.adaptive_threshold": 0.0}),
                ("today (whole frame)", ORIGINAL_SAMPLING),
                (label, None)]
    ref, rows = None, []
    for name, ch in settings:
        with RenderWorker(ours if ch is None else replace(scene, **ch), cam, poses,
                          device="cpu", backgrounds=photos) as w:
            r = w.render(job)
        if ref is None:
            ref = r
            continue
        obj = np.repeat(ref["mask"][..., None], 3, axis=-1)
        rows.append({"setting": name, "cycles_s_per_view": r["attrs"]["timing"]["cycles_s"]
                     / views, "psnr_object": psnr(r["rgb"][obj], ref["rgb"][obj]),
                     "psnr_image": psnr(r["rgb"], ref["rgb"])})
    return rows


def bench_scene(name: str, a, js, photos, denoiser: str) -> dict:
    """One preset at its own denoiser settings ("preset") or at Blender's default, HIGH
    quality with the ACCURATE prefilter ("HIGH"), the same for ours and the baseline.
    ``a.set`` changes ours alone: the baseline, the reference and today's images keep the
    preset."""
    scene = replace(load_scene(name), **{"cycles.samples": a.samples})
    if denoiser == "HIGH":
        scene = replace(scene, **{"cycles.denoiser_quality": "HIGH",
                                  "cycles.denoise_prefilter": "ACCURATE"})
    mine = replace_checked(scene, "--set", **a.set)
    cam = CameraConfig(resolution=a.resolution)
    poses = PoseConfig(dof=3, views=a.views)
    sizes = photo_sizes(photos) if scene.background.mode == "photos" else None
    rep: dict = {"scene": name, "denoiser": scene.cycles.denoiser_quality,
                 "prefilter": scene.cycles.denoise_prefilter, "ours": [], "baseline": []}
    t_made = time.perf_counter()
    with RenderWorker(mine, cam, poses, device="cpu", backgrounds=photos) as w:
        # a persistent worker starts once per build: time it apart from the objects
        warm = jobs(len(OBJECTS))[-1]
        rep["worker_start_and_first_object_s"] = timed_render(w, warm, t_made)["wall_s"]
        for job in js:
            row = timed_render(w, job, None)
            row["uid"] = job.uid
            rep["ours"].append(row)
            if not a.skip_baseline:
                b = run_baseline(job, scene, cam, poses, sizes)
                b["uid"] = job.uid
                rep["baseline"].append(b)
    ours = rep["ours"]
    s = {"ours_s_per_object": float(np.mean([r["wall_s"] for r in ours])),
         "ours_cpu_s_per_object": float(np.mean([r["cpu_s"] for r in ours])),
         "ours_outside_cycles_share": 1.0 - sum(r["cycles_s"] for r in ours)
         / sum(r["wall_s"] for r in ours)}
    if rep["baseline"]:
        base = rep["baseline"]
        s["baseline_s_per_object"] = float(np.mean([r["total_s"] for r in base]))
        s["baseline_cpu_s_per_object"] = float(np.mean([r["cpu_s"] for r in base]))
        s["speedup"] = s["baseline_s_per_object"] / s["ours_s_per_object"]
        s["speedup_cpu"] = s["baseline_cpu_s_per_object"] / s["ours_cpu_s_per_object"]
    else:
        del rep["baseline"]
    if not a.skip_psnr and denoiser == "preset":
        rep["psnr"] = quality(js[0], scene, mine, cam, a.psnr_views, a.reference_samples,
                              photos, "ours (--set)" if a.set else "ours (preset)")
        today, new = rep["psnr"]
        s["psnr_object_change_db"] = new["psnr_object"] - today["psnr_object"]
    rep["summary"] = s
    return rep


def compare_variants(name: str, a, js, photos) -> dict:
    """Ours under the preset (with ``--set``) and under each ``--variant``, one persistent
    worker each (warmed first), the objects rendered by every worker in turn, the order of
    the workers reversed every round: on a shared machine the steadiest comparison of
    settings. Mean seconds per object of each, and the preset's mean over each variant's."""
    base = replace_checked(replace(load_scene(name), **{"cycles.samples": a.samples}), "--set",
                           **a.set)
    cam = CameraConfig(resolution=a.resolution)
    poses = PoseConfig(dof=3, views=a.views)
    labels = ["preset"] + [json.dumps(v) for v in a.variant]
    scenes = [base] + [replace_checked(base, "--variant", **v) for v in a.variant]
    times: list[list[float]] = [[] for _ in scenes]
    workers = [RenderWorker(sc, cam, poses, device="cpu", backgrounds=photos) for sc in scenes]
    try:
        warm = jobs(len(OBJECTS))[-1]
        for w in workers:
            w.render(warm)
        for r in range(a.rounds):
            order = list(range(len(workers)))
            for job in js:
                for i in (order if r % 2 == 0 else order[::-1]):
                    times[i].append(timed_render(workers[i], job, None)["wall_s"])
    finally:
        for w in workers:
            w.close()
    means = [float(np.mean(t)) for t in times]
    return {"scene": name, "rounds": a.rounds,
            "variants": [{"variant": lab, "s_per_object": m, "preset_over_this": means[0] / m}
                         for lab, m in zip(labels, means)]}


def parse_setting(text: str, flag: str = "--set") -> tuple[str, object]:
    """'cycles.adaptive_threshold=1.0' -> ('cycles.adaptive_threshold', 1.0): the value as
    JSON (numbers, true/false), else the text itself ('HIGH')."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        sys.exit(f"{flag} {text!r}: expected KEY=VALUE, e.g. cycles.adaptive_threshold=1.0")
    try:
        return key.strip(), json.loads(value)
    except json.JSONDecodeError:
        return key.strip(), value.strip()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", default="basic,lrbg")
    ap.add_argument("--denoisers", default="preset,HIGH",
                    help="preset: each scene's own denoiser settings; HIGH: Blender's default "
                         "(HIGH, ACCURATE prefilter); both sides always alike")
    ap.add_argument("--objects", type=int, default=2)
    ap.add_argument("--views", type=int, default=25)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--samples", type=int, default=25)
    ap.add_argument("--psnr-views", type=int, default=5)
    ap.add_argument("--reference-samples", type=int, default=256)
    ap.add_argument("--quick", action="store_true", help="1 object, 10 views, PSNR on 3 views")
    ap.add_argument("--skip-baseline", action="store_true")
    ap.add_argument("--skip-psnr", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="change ours' scene alone, e.g. cycles.adaptive_threshold=1.0 (every "
                         "pixel stops at Cycles' first convergence check, sample 16); the "
                         "baseline, the PSNR reference and today's images keep the preset; "
                         "repeatable")
    ap.add_argument("--variant", action="append", default=[], metavar="KEY=VALUE[,KEY=VALUE]",
                    help="time ours under the preset and under this change of it, interleaved "
                         "object by object (no baseline, no PSNR); repeatable")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of --variant timing")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--baseline-child", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.baseline_child:
        baseline_child(*a.baseline_child)
        return
    if a.quick:
        a.objects, a.views, a.psnr_views = 1, 10, 3
    a.set = dict(parse_setting(s) for s in a.set)
    a.variant = [dict(parse_setting(s, "--variant") for s in v.split(",")) for v in a.variant]
    for name in a.scenes.split(","):  # a wrong key or value stops here, before any render
        try:
            for flag, v in [("--set", a.set)] + [("--variant", v) for v in a.variant]:
                replace_checked(load_scene(name), flag, **v)
        except ConfigError as e:
            sys.exit(str(e))
    if a.variant and a.rounds < 1:
        sys.exit("--rounds must be at least 1")
    js = jobs(a.objects)
    photos = list_photos(bundled_backgrounds())
    if a.variant:
        reports = [compare_variants(n, a, js, photos) for n in a.scenes.split(",")]
        if a.json:
            print(json.dumps({"variants": reports}))
            return
        for rep in reports:
            print(f"{rep['scene']}: ours, {len(js)} objects x {a.views} views x {rep['rounds']} "
                  f"rounds, interleaved{' (with ' + str(a.set) + ')' if a.set else ''}:")
            for v in rep["variants"]:
                print(f"  {v['variant']:60s} {v['s_per_object']:6.2f} s/object, preset / this "
                      f"= {v['preset_over_this']:.3f}")
        return
    report = {"settings": {"objects": len(js), "views": a.views, "resolution": a.resolution,
                           "samples": a.samples, "ours_changed": a.set,
                           "cpu_count": os.cpu_count(),
                           "load_average": os.getloadavg()[0]},
              "scenes": [bench_scene(n, a, js, photos, d) for d in a.denoisers.split(",")
                         for n in a.scenes.split(",")]}
    if a.json:
        print(json.dumps(report))
        return
    st = report["settings"]
    print(f"{st['objects']} objects x {st['views']} views, {st['resolution']} px, "
          f"{st['samples']} samples, {st['cpu_count']} CPUs, load {st['load_average']:.1f} "
          f"at the start (shared: noisy; the CPU-second ratio is the steadier one)")
    if a.set:
        print(f"ours changed: {a.set} (the baseline and today's images keep their settings)")
    for rep in report["scenes"]:
        s = rep["summary"]
        print(f"{rep['scene']} (denoiser {rep['denoiser']}, prefilter {rep['prefilter']}, "
              f"both):")
        print(f"  ours:     {s['ours_s_per_object']:6.2f} s/object, "
              f"{s['ours_cpu_s_per_object']:6.2f} CPU s/object, outside Cycles "
              f"{100 * s['ours_outside_cycles_share']:.1f} % (worker start and a first object, "
              f"untimed: {rep['worker_start_and_first_object_s']:.1f} s, once per build)")
        if "baseline" in rep:
            print(f"  baseline: {s['baseline_s_per_object']:6.2f} s/object, "
                  f"{s['baseline_cpu_s_per_object']:6.2f} CPU s/object (fresh process, whole "
                  f"frame, normals pass)")
            print(f"  speed-up {s['speedup']:.2f}x wall, {s['speedup_cpu']:.2f}x CPU")
            for o, b in zip(rep["ours"], rep["baseline"]):
                print(f"    {o['uid']}: ours {o['wall_s']:.2f} s / {o['cpu_s']:.2f} CPU s, "
                      f"baseline {b['total_s']:.2f} s / {b['cpu_s']:.2f} CPU s")
        for row in rep.get("psnr", []):
            print(f"  {row['setting']:20s} {row['cycles_s_per_view']:.3f} s/view in Cycles, "
                  f"PSNR vs {a.reference_samples} samples: object {row['psnr_object']:.2f} dB, "
                  f"image {row['psnr_image']:.2f} dB")
        if "psnr_object_change_db" in s:
            print(f"  PSNR change on object pixels: {s['psnr_object_change_db']:+.2f} dB")
    parts = []
    for rep in report["scenes"]:
        s = rep["summary"]
        text = f"{rep['scene']} ({rep['denoiser']}) ours {s['ours_s_per_object']:.2f} s/object"
        if "speedup" in s:
            text += (f" vs original process model {s['baseline_s_per_object']:.2f} s/object "
                     f"= {s['speedup']:.2f}x ({s['speedup_cpu']:.2f}x cpu)")
        if "psnr_object_change_db" in s:
            text += f", PSNR {s['psnr_object_change_db']:+.2f} dB"
        parts.append(text)
    print("BENCH render: " + " | ".join(parts))


if __name__ == "__main__":
    main()
