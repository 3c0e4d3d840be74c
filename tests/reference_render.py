"""An independent reference render of the original's Basic scene, for tests/test_render_scene.py.

Written from the original's description (rehg-lab/3DShapeGen, Rendering/ShapeNet/generate.py
and empty_scene.blend), not from shapegen's renderer: a fixed camera at (0, 0, 2.2) with no
rotation (looking down -z, +y up, 50 mm lens on a 32 mm sensor), the object centred on its
bounding box and scaled to max |coordinate| 0.4, its custom normals cleared, normals made
consistent outward and shaded smooth (through bpy.ops, as the original did), a white
Lambertian material, and the original's area lamp at (0, 0, 3.5) facing -z, 10 x 10, 400 W
(the 2.79 lamp strength carried over one to one), 6000 K, in the scene file's grey world.
The object turns in front of the camera: per view it gets the rotation given.

    python reference_render.py JOBS.json

JOBS.json: {"resolution": R, "samples": S, "out": DIR, "objects": [{"name": ..., "obj": PATH,
"rotations": [[[3x3]], ...]}]}. Writes DIR/<name>_<view>.png (RGBA, Standard view transform).
"""

from __future__ import annotations

import json
import math
import sys

import bpy
from mathutils import Matrix, Vector


def render_object(job: dict, resolution: int, samples: int, out_dir: str) -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_adaptive_sampling = False
    scene.cycles.max_bounces = 2
    scene.cycles.diffuse_bounces = scene.cycles.glossy_bounces = 2
    scene.cycles.transmission_bounces = scene.cycles.transparent_max_bounces = 2
    scene.cycles.use_denoising = True
    scene.render.resolution_x = scene.render.resolution_y = resolution
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = True
    scene.view_settings.view_transform = "Standard"
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGBA"

    world = bpy.data.worlds.new("world")
    scene.world = world
    grey = 0.0509  # empty_scene.blend's world colour
    world.color = (grey, grey, grey)
    bg = world.node_tree.nodes.get("Background") if world.node_tree else None
    if bg is not None:
        bg.inputs["Color"].default_value = (grey, grey, grey, 1.0)

    cam_data = bpy.data.cameras.new("Camera")
    cam_data.lens, cam_data.sensor_width = 50.0, 32.0
    cam = bpy.data.objects.new("Camera", cam_data)
    scene.collection.objects.link(cam)
    cam.location = (0.0, 0.0, 2.2)
    cam.rotation_euler = (0.0, 0.0, 0.0)
    scene.camera = cam

    lamp_data = bpy.data.lights.new("Area", "AREA")
    lamp_data.shape = "SQUARE"
    lamp_data.size = 10.0
    lamp_data.energy = 400.0
    lamp_data.use_temperature = True
    lamp_data.temperature = 6000.0
    lamp = bpy.data.objects.new("Area", lamp_data)
    scene.collection.objects.link(lamp)
    lamp.location = (0.0, 0.0, 3.5)

    # the file's own axes (no conversion): the rotations given act on them
    bpy.ops.wm.obj_import(filepath=job["obj"], forward_axis="Y", up_axis="Z")
    meshes = [o for o in scene.objects if o.type == "MESH"]
    bpy.ops.object.select_all(action="DESELECT")
    for o in meshes:
        o.select_set(True)
    bpy.context.view_layer.objects.active = meshes[0]
    if len(meshes) > 1:
        bpy.ops.object.join()
    obj = bpy.context.view_layer.objects.active
    had_normals = obj.data.attributes.get("custom_normal") is not None
    bpy.ops.mesh.customdata_custom_splitnormals_clear()
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="SELECT")
    bpy.ops.mesh.normals_make_consistent(inside=False)
    bpy.ops.object.mode_set(mode="OBJECT")
    if had_normals:  # 2.79's importer left auto smooth (30 degrees) on for files with vn
        bpy.ops.object.shade_smooth_by_angle(angle=math.radians(30.0))
    else:
        bpy.ops.object.shade_smooth()

    mat = bpy.data.materials.new("lambertian")
    nt = mat.node_tree
    nt.nodes.clear()
    diffuse = nt.nodes.new("ShaderNodeBsdfDiffuse")
    diffuse.inputs["Color"].default_value = (0.8, 0.8, 0.8, 1.0)
    output = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(diffuse.outputs["BSDF"], output.inputs["Surface"])
    obj.data.materials.clear()
    obj.data.materials.append(mat)

    verts = [v.co.copy() for v in obj.data.vertices]
    lo = Vector([min(v[i] for v in verts) for i in range(3)])
    hi = Vector([max(v[i] for v in verts) for i in range(3)])
    centre = (lo + hi) / 2
    extent = max(max(abs(v[i] - centre[i]) for v in verts) for i in range(3))
    base = Matrix.Scale(0.4 / extent, 4) @ Matrix.Translation(-centre)
    for k, rot in enumerate(job["rotations"]):
        obj.matrix_world = Matrix(rot).to_4x4() @ base
        scene.render.filepath = f"{out_dir}/{job['name']}_{k}.png"
        bpy.ops.render.render(write_still=True)


def main(path: str) -> None:
    spec = json.load(open(path))
    for job in spec["objects"]:
        render_object(job, spec["resolution"], spec["samples"], spec["out"])


if __name__ == "__main__":
    main(sys.argv[1])
