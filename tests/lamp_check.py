"""Renders each view of an LRBg plan twice, for tests/test_render_lights.py: with set_light as
the renderer uses it (the lamps not in the view at power 0) and with those lamps hidden, as
Blender's ``hide_render`` takes a lamp out of the render; then once with every lamp out.

    python lamp_check.py SOFA.obj SHAPENET_ROOT OUT.json

Writes {"views": [{"lamps": [...], "max_diff": {pass: float}, "lit_mean": float,
"dark_mean": float}], "renderer": {...}}: the largest difference, per pass, between the two
renders of a view, and the mean RGB of the view's Combined and of the render with no lamp on;
then what the renderer holds with the object loaded and after ``clear_object``: its vertex
count, the objects left in Blender and the names it keeps.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import bpy
import numpy as np

from shapegen_data.config import CameraConfig, PoseConfig, load_scene, replace
from shapegen_data.geometry.normalize import load_normalized
from shapegen_data.render import RenderJob, blender
from shapegen_data.render.backgrounds import bundled_backgrounds, list_photos, photo_sizes
from shapegen_data.render.names import LAMP_OBJECTS
from shapegen_data.render.plan import plan_object

LAMPS = tuple(LAMP_OBJECTS.values())


def main(mesh: str, root: str, out: str) -> None:
    _, center, scale = load_normalized(mesh)
    job = RenderJob("sofa", mesh, root, tuple(center), scale, 0)
    scene = replace(load_scene("lrbg"), **{"cycles.samples": 4, "cycles.denoise": False})
    plan = plan_object(job, scene, CameraConfig(resolution=48), PoseConfig(dof=3, views=6),
                       photo_sizes(list_photos(bundled_backgrounds())))
    renderer = blender.BlenderRenderer("cpu")
    renderer.setup_scene(plan.camera.resolution, plan.scene.cycles,
                         float(plan.scene.lights.ambient), albedo=False)
    work = Path(tempfile.mkdtemp())
    renderer.load_object(plan, work)
    exr = str(work / "view.exr")

    def render(view, lamps: bool = True):
        """render_view as the renderer calls it; lamps=False: the lamps as they are now."""
        if not lamps:  # an instance attribute hides the method for this call only
            renderer.set_light = lambda view: None
        try:
            renderer.render_view(plan, view, exr)
        finally:
            vars(renderer).pop("set_light", None)
        return blender.read_passes(exr)

    rows = []
    for view in plan.views:  # in turn, so a lamp on in one view is off in the next
        ours = render(view)
        on = {lp.type for lp in view.lights}
        off = [bpy.data.objects[n] for kind, n in LAMP_OBJECTS.items() if kind not in on]
        for o in off:
            o.hide_render = True
        hidden = render(view, lamps=False)
        for o in off:
            o.hide_render = False
        power = {n: bpy.data.objects[n].data.energy for n in LAMPS}
        for n in LAMPS:
            bpy.data.objects[n].data.energy = 0.0
        dark = render(view, lamps=False)
        for n in LAMPS:  # as set_light left them: the next view finds this one's lamp lit
            bpy.data.objects[n].data.energy = power[n]
        rows.append({"lamps": sorted(on),
                     "max_diff": {k: float(np.abs(ours[k] - hidden[k]).max()) for k in ours},
                     "lit_mean": float(ours["Combined"][..., :3].mean()),
                     "dark_mean": float(dark["Combined"][..., :3].mean())})
    loaded = len(renderer.vertices)
    renderer.clear_object()
    held = {"loaded_vertices": loaded, "cleared_vertices": len(renderer.vertices),
            "objects_left": sorted(bpy.data.objects.keys()), "keep": sorted(renderer.keep)}
    Path(out).write_text(json.dumps({"views": rows, "renderer": held}))


if __name__ == "__main__":
    main(*sys.argv[1:4])
