"""The one door to Blender: turns an ``ObjectPlan`` into bpy calls and reads the passes back.

Imported only in the render worker's child process. Checked against bpy 5.0.1. What Blender
holds for shapegen between calls (the camera and lamps it made, the loaded object's vertices)
lives on a ``BlenderRenderer``, as kubric keeps its scene on its renderer: the child makes one
and renders every object through it. The functions around it keep no state of their own.
"""

from __future__ import annotations

import os
import resource
import tempfile
import time
from pathlib import Path

import bpy
import bmesh  # noqa: I001 - bpy's modules exist once bpy is imported
import numpy as np
import OpenEXR
from mathutils import Matrix  # bpy's, as bmesh

from ..camera import blender_camera_matrix
from ..config import CyclesConfig
from ..geometry.gltf import is_gltf
from .materials import sanitize_obj
from .names import (CAMERA_OBJECT, DEFAULT_MATERIAL, LAMBERTIAN_MATERIAL, LAMP_OBJECTS,
                    PRINCIPLED_MATERIAL, TEMP_PREFIX, WORLD)
from .plan import ObjectPlan, ViewPlan, crop_box

GPU_TYPES = ("OPTIX", "CUDA", "HIP")


# --------------------------------------------------------------------------- device
def select_device(device: str) -> tuple[str, list[str], str]:
    """Pick the Cycles device: 'cpu', 'auto' (OPTIX, CUDA, HIP, else CPU), 'auto:1' (that GPU
    if there is one, else CPU) or 'gpu' / 'gpu:0,2' (a GPU is required; indices into the
    first type that has devices).

    Returns (cycles device 'CPU'|'GPU', device names, one log line). Raises RuntimeError for
    'gpu' with no GPU: Cycles accepts device='GPU' silently and renders on the CPU otherwise.
    """
    scene = bpy.context.scene
    if device == "cpu":
        scene.cycles.device = "CPU"
        return "CPU", ["CPU"], "render device: CPU (asked for)"
    wanted: list[int] | None = None
    fallback = device == "auto" or device.startswith("auto:")
    if device.startswith(("gpu:", "auto:")):
        wanted = [int(x) for x in device.split(":", 1)[1].split(",") if x.strip()]
        if any(i < 0 for i in wanted):
            raise RuntimeError(f"device {device!r}: GPU indices must be 0 or more")
    prefs = bpy.context.preferences.addons["cycles"].preferences
    # SHAPEGEN_CYCLES_BACKEND=OPTIX|CUDA|HIP: try that backend only (benchmarks compare them)
    forced = os.environ.get("SHAPEGEN_CYCLES_BACKEND", "").strip().upper()
    if forced and forced not in GPU_TYPES:
        raise RuntimeError(f"SHAPEGEN_CYCLES_BACKEND={forced!r}: expected one of "
                           f"{', '.join(GPU_TYPES)}")
    for kind in ((forced,) if forced else GPU_TYPES):
        try:
            prefs.compute_device_type = kind
        except TypeError:  # this build lacks the backend
            continue
        try:
            found = [d for d in prefs.get_devices_for_type(kind) if d.type == kind]
        except Exception:  # noqa: BLE001 - driver probing can fail in many ways
            continue
        if not found:
            continue
        missing = [i for i in (wanted or []) if i >= len(found)]
        if missing:
            if fallback:
                break
            raise RuntimeError(f"no {kind} device with index {missing} (found {len(found)})")
        chosen = found if wanted is None else [found[i] for i in wanted]
        for d in prefs.devices:
            d.use = d in chosen
        scene.cycles.device = "GPU"
        names = [d.name for d in chosen]
        return "GPU", names, f"render device: {kind} {', '.join(names)}"
    prefs.compute_device_type = "NONE"
    if not fallback:
        raise RuntimeError(f"device {device!r} asked for but no OPTIX, CUDA or HIP device "
                           f"was found")
    scene.cycles.device = "CPU"
    return "CPU", ["CPU"], "render device: CPU (no OPTIX, CUDA or HIP device found)"


# --------------------------------------------------------------------------- scene
def reset_blender() -> None:
    """An empty file: no default cube, camera or light."""
    bpy.ops.wm.read_factory_settings(use_empty=True)


# --------------------------------------------------------------------------- the renderer
class BlenderRenderer:
    """Blender in this process as shapegen drives it, one object after another.

    Making one empties Blender (no default cube, camera or light) and picks the Cycles
    device (``select_device``). ``setup_scene`` makes the camera and the two lamps once and
    sets the render settings for each object; ``load_object`` imports an object,
    ``render_view`` renders its views and ``clear_object`` removes it again. The instance
    holds what those calls share: the datablocks it made and keeps (``keep``: object names)
    and the loaded object's vertices (``vertices``: (N, 3) float64 in the normalized frame,
    for the per-view crop). One per process: Blender itself has one scene.

    device: as ``select_device``; threads: Cycles threads, 0 for Blender's own count.
    """

    def __init__(self, device: str = "cpu", threads: int = 0):
        reset_blender()
        self.device, self.device_names, self.device_log = select_device(device)
        self.threads = threads
        self.camera = None                 # bpy object, made by the first setup_scene
        self.lamps: dict[str, object] = {}  # lamp type -> bpy object, likewise
        self.keep: frozenset[str] = frozenset()
        self.vertices = np.zeros((0, 3))

    # ----------------------------------------------------------------------- scene
    def setup_scene(self, resolution: int, cycles: CyclesConfig, ambient: float,
                    albedo: bool = True) -> None:
        """Render settings, passes, output format, camera, the two lights and the world.
        resolution: px (square); ambient: the world's grey, linear;
        albedo: write the Diffuse Color pass (the denoiser makes its own guides without it)."""
        device, threads = self.device, self.threads
        scene = bpy.context.scene
        scene.render.engine = "CYCLES"
        c = scene.cycles
        c.device = device
        c.samples = cycles.samples
        c.use_adaptive_sampling = cycles.adaptive_threshold > 0
        if cycles.adaptive_threshold > 0:
            c.adaptive_threshold = cycles.adaptive_threshold
            c.adaptive_min_samples = cycles.adaptive_min_samples
        c.max_bounces = cycles.max_bounces
        c.diffuse_bounces = cycles.diffuse_bounces
        c.glossy_bounces = cycles.glossy_bounces
        c.transmission_bounces = cycles.transmission_bounces
        c.transparent_max_bounces = cycles.transparent_max_bounces
        c.volume_bounces = 0
        c.use_light_tree = cycles.light_tree
        c.caustics_reflective = False
        c.caustics_refractive = False
        c.use_denoising = cycles.denoise
        c.denoiser = "OPENIMAGEDENOISE"
        c.denoising_quality = cycles.denoiser_quality
        c.denoising_prefilter = cycles.denoise_prefilter
        c.denoising_input_passes = cycles.denoise_guides
        c.denoising_use_gpu = device == "GPU"  # OIDN on the GPU when rendering there
        c.filter_width = cycles.pixel_filter_width
        r = scene.render
        r.resolution_x = r.resolution_y = resolution
        r.resolution_percentage = 100
        r.pixel_aspect_x = r.pixel_aspect_y = 1.0
        r.film_transparent = True
        r.use_persistent_data = True
        r.threads_mode = "FIXED" if threads > 0 else "AUTO"
        if threads > 0:
            r.threads = threads
        # RGB through the Standard view transform (applied in numpy to the linear EXR); data
        # passes are written raw to the EXR, never colour-managed.
        scene.view_settings.view_transform = "Standard"
        scene.view_settings.look = "None"
        scene.view_settings.exposure = 0.0
        scene.view_settings.gamma = 1.0
        im = r.image_settings
        im.media_type = "MULTI_LAYER_IMAGE"
        im.file_format = "OPEN_EXR_MULTILAYER"
        im.color_depth = "32"
        im.exr_codec = "NONE"
        vl = scene.view_layers[0]
        vl.use_pass_combined = True
        vl.use_pass_z = True
        vl.use_pass_normal = True
        vl.use_pass_position = False
        vl.use_pass_diffuse_color = albedo
        # Data passes take the first surface hit even where a material is see-through (glass,
        # ShapeNet windows, MTL "d" < 0.5): the mask and depth must follow the geometry.
        vl.pass_alpha_threshold = 0.0
        scene.compositing_node_group = None
        if self.camera is None:
            cam = bpy.data.cameras.new(CAMERA_OBJECT)
            obj = bpy.data.objects.new(CAMERA_OBJECT, cam)
            scene.collection.objects.link(obj)
            scene.camera = obj
            self.camera = obj
            for kind, name in LAMP_OBJECTS.items():
                light = bpy.data.lights.new(name, kind)
                lo = bpy.data.objects.new(name, light)
                scene.collection.objects.link(lo)
                self.lamps[kind] = lo
            self.keep = frozenset([obj.name, *(lo.name for lo in self.lamps.values())])
        world = scene.world or bpy.data.worlds.new(WORLD)
        scene.world = world
        world.color = (ambient, ambient, ambient)
        bg = world.node_tree.nodes.get("Background") if world.node_tree else None
        if bg is not None:
            bg.inputs["Color"].default_value = (ambient, ambient, ambient, 1.0)
            bg.inputs["Strength"].default_value = 1.0

    def set_camera(self, plan: ObjectPlan, view: ViewPlan) -> None:
        """The camera of ``plan`` at the view's pose."""
        obj = self.camera
        cam = obj.data
        cam.type = "PERSP"
        cam.lens = plan.camera.focal_length_mm
        cam.sensor_width = plan.camera.sensor_mm
        cam.sensor_fit = "HORIZONTAL"  # K fits the sensor to the image width
        cam.shift_x = cam.shift_y = 0.0
        cam.clip_start = 0.01
        cam.clip_end = 1000.0
        obj.matrix_world = _matrix(blender_camera_matrix(view.world_to_camera))

    def set_light(self, view: ViewPlan) -> None:
        """Turn on the view's lamps (at most one of each type) and put the others out.

        A lamp not in the view stays in the scene at power 0 rather than being hidden: any write
        to ``hide_render``, even of the value it has, makes Blender rebuild the depsgraph's
        relations and Cycles sync the whole scene again (15-25 ms a view here, more on larger
        meshes), while a lamp of power 0 gives images the same to the bit as a hidden one, light
        tree on or off (tests/test_render_lights.py)."""
        by_type = {lp.type: lp for lp in view.lights}
        for kind, obj in self.lamps.items():
            if obj.hide_render:  # setup_scene makes them visible; only a caller hides one
                obj.hide_render = False
            lp = by_type.get(kind)
            light = obj.data
            if lp is None:
                light.energy = 0.0
                continue
            light.energy = lp.power
            light.color = (1.0, 1.0, 1.0)
            light.use_temperature = True
            light.temperature = lp.temperature
            if kind == "AREA":
                light.shape = "SQUARE"
                light.size = lp.size
            else:
                light.shadow_soft_size = lp.size
            obj.matrix_world = _matrix(lp.matrix_world)

    # ----------------------------------------------------------------------- the object
    def load_object(self, plan: ObjectPlan, work_dir: Path) -> list[str]:
        """Import the mesh in the normalized frame with its materials set per the plan; return
        warnings (missing or refused material libraries and textures)."""
        job = plan.job
        mesh_path = str(job.mesh_path)
        if is_gltf(mesh_path):
            return self.load_gltf_object(plan, work_dir)
        san = sanitize_obj(mesh_path, str(job.root), work_dir, job.uid)
        before = set(bpy.data.objects.keys())
        # forward Y, up Z: no axis conversion, so Blender's world is the source frame
        bpy.ops.wm.obj_import(filepath=str(san.obj_path), forward_axis="Y", up_axis="Z",
                              use_split_objects=False, use_split_groups=False,
                              validate_meshes=True)
        new = [bpy.data.objects[n] for n in bpy.data.objects.keys() if n not in before]
        meshes = [o for o in new if o.type == "MESH"]
        if not meshes or not any(len(o.data.polygons) for o in meshes):
            raise RuntimeError(f"{mesh_path}: no faces")
        s = 1.0 / float(job.norm_scale)
        c = np.asarray(tuple(float(x) for x in job.norm_center), dtype=float)
        m = np.eye(4)
        m[:3, :3] *= s
        m[:3, 3] = -c * s
        for o in new:
            if o.parent is None:  # importer objects have identity transforms
                o.matrix_world = _matrix(m @ np.asarray(o.matrix_world))
        verts = []
        for o in meshes:
            _shade(o.data, plan.scene.shading, float(plan.scene.smooth_angle))
            co = np.empty(len(o.data.vertices) * 3, np.float32)
            o.data.vertices.foreach_get("co", co)
            mw = np.asarray(o.matrix_world, dtype=np.float64)
            verts.append(co.reshape(-1, 3).astype(np.float64) @ mw[:3, :3].T + mw[:3, 3])
        self.vertices = np.concatenate(verts) if verts else np.zeros((0, 3))
        mode = plan.scene.material.mode
        if mode == "lambertian":
            _assign_lambertian(meshes, plan.color)
        elif mode == "random_color":
            _assign_principled(meshes, plan.color, plan.specular_ior_level, plan.roughness)
        else:
            _jitter_materials(meshes, plan.specular_ior_level, plan.roughness)
        return san.warnings

    def load_gltf_object(self, plan: ObjectPlan, work_dir: Path) -> list[str]:
        """A glTF asset (.glb, .gltf) through Blender's glTF importer, with its own PBR materials
        as the scene's material mode decides (render/gltf.py); its own normals are kept."""
        from .gltf import assign_gltf_materials, import_gltf
        meshes, verts, warnings = import_gltf(plan, work_dir)
        self.vertices = verts
        assign_gltf_materials(plan, meshes)
        return warnings

    def clear_object(self) -> int:
        """Remove everything but the camera and lights, and purge the orphan data (meshes,
        materials, images) so a long-lived process does not grow; returns IDs purged."""
        self.vertices = np.zeros((0, 3))
        for o in list(bpy.data.objects):
            if o.name not in self.keep:
                bpy.data.objects.remove(o, do_unlink=True)
        return bpy.data.orphans_purge(do_local_ids=True, do_linked_ids=True, do_recursive=True)

    # ----------------------------------------------------------------------- rendering
    def render_view(self, plan: ObjectPlan, view: ViewPlan, exr_path: str
                    ) -> tuple[float, tuple[int, int, int, int] | None]:
        """Render one view to a multilayer EXR; return the seconds spent in Cycles and the pixel
        box rendered (None: the whole frame). With ``cycles.crop_to_object`` only the object's
        box is traced, denoised and written; the rest of the frame is empty (transparent film)."""
        self.set_camera(plan, view)
        self.set_light(view)
        scene = bpy.context.scene
        r = scene.render
        resolution = plan.camera.resolution
        box = crop_box(self.vertices, plan.K, view.world_to_camera, resolution) \
            if plan.scene.cycles.crop_to_object else None
        r.use_border = box is not None
        if box is not None:
            x0, y0, x1, y1 = box
            R = float(resolution)
            # Blender truncates border * size to whole pixels: aim half a pixel in; its y runs
            # from the bottom
            r.use_crop_to_border = True
            r.border_min_x, r.border_max_x = (x0 + 0.5) / R, (x1 + 0.5) / R
            r.border_min_y, r.border_max_y = (R - y1 + 0.5) / R, (R - y0 + 0.5) / R
        scene.render.filepath = exr_path
        t = time.perf_counter()
        bpy.ops.render.render(write_still=True)
        return time.perf_counter() - t, box


def _matrix(m: np.ndarray):
    return Matrix([list(map(float, row)) for row in np.asarray(m)])



def _shade(mesh, shading: str, smooth_angle: float) -> None:
    """Normals as the original set them up: the OBJ's stored normals (``vn``) cleared (they
    often disagree with the faces: black patches, bent Normal pass), then either the faces' own
    normals ("flat") or, as the original did, faces turned consistently outward and smooth
    shading ("smooth"), edges sharper than ``smooth_angle`` kept sharp in files that store
    normals (the 2.79 OBJ importer turned auto smooth on for them, at its default 30 degrees,
    and clearing the normals left it on). The Normal pass follows these normals;
    Cycles turns each hit's normal toward the viewer.

    Edges that are not contiguous (used by one face or by more than two, as ShapeNet's
    doubled faces leave them, or between faces wound opposite ways, which
    ``recalc_face_normals`` cannot avoid on such meshes) are marked sharp too. Blender's own
    corner normals already treat them as sharp, but Cycles 5.0 splits a mesh for its corner
    normals only along the *marked* sharp edges and then keeps one normal per vertex, so a
    vertex on an unmarked one took the normal of any face around it, and whole flat
    triangles were shaded toward the normals of other faces (a ShapeNet airplane: 41-47 % of
    the pixels inside flat regions more than 25 degrees from their face; 0 once marked)."""
    custom = mesh.attributes.get("custom_normal")
    if custom is not None:  # the importer makes them from vn lines only
        mesh.attributes.remove(custom)
    if shading == "flat":
        mesh.shade_flat()
        return
    bm = bmesh.new()
    bm.from_mesh(mesh)
    bmesh.ops.recalc_face_normals(bm, faces=bm.faces)
    # bm.to_mesh writes the edges in this order: the indices hold for the mesh after it
    bm.edges.index_update()
    seams = [e.index for e in bm.edges if not e.is_contiguous]
    bm.to_mesh(mesh)
    bm.free()
    mesh.shade_smooth()
    # 2.79's importer turned auto smooth on only for files with vn (ShapeNet's); files
    # without (ABC's) were smooth everywhere
    if custom is not None and smooth_angle < 180.0:
        mesh.set_sharp_from_angle(angle=float(np.radians(smooth_angle)))
    if seams:  # after set_sharp_from_angle, which resets the attribute
        _mark_sharp(mesh, np.asarray(seams, dtype=np.int64))


def _mark_sharp(mesh, edges: np.ndarray) -> None:
    """Add ``edges`` (indices into mesh.edges) to the mesh's sharp edges."""
    attr = mesh.attributes.get("sharp_edge")
    if attr is None:
        attr = mesh.attributes.new("sharp_edge", "BOOLEAN", "EDGE")
    sharp = np.zeros(len(mesh.edges), dtype=bool)
    attr.data.foreach_get("value", sharp)
    sharp[edges] = True
    attr.data.foreach_set("value", sharp)


def _assign_lambertian(meshes, color) -> None:
    mat = bpy.data.materials.new(LAMBERTIAN_MATERIAL)
    nt = mat.node_tree
    nt.nodes.clear()
    bsdf = nt.nodes.new("ShaderNodeBsdfDiffuse")
    bsdf.inputs["Color"].default_value = (*color, 1.0)
    bsdf.inputs["Roughness"].default_value = 0.0
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    nt.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    for o in meshes:
        o.data.materials.clear()
        o.data.materials.append(mat)


def _assign_principled(meshes, color, specular: float, roughness: float) -> None:
    """One Principled material of the given colour for every mesh (the original's ABC
    renders: ``add_principled_material``)."""
    mat = bpy.data.materials.new(PRINCIPLED_MATERIAL)
    nt = mat.node_tree
    bsdf = next(n for n in nt.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    bsdf.inputs["Base Color"].default_value = (*color, 1.0)
    bsdf.inputs["Specular IOR Level"].default_value = specular
    bsdf.inputs["Roughness"].default_value = roughness
    for o in meshes:
        o.data.materials.clear()
        o.data.materials.append(mat)


def _jitter_materials(meshes, specular: float, roughness: float) -> None:
    default = None
    for o in meshes:
        if not o.data.materials:
            o.data.materials.append(None)
        for i, mat in enumerate(o.data.materials):
            if mat is None:
                if default is None:
                    default = bpy.data.materials.new(DEFAULT_MATERIAL)
                mat = default
                o.data.materials[i] = mat
            for node in mat.node_tree.nodes if mat.node_tree else ():
                if node.bl_idname == "ShaderNodeBsdfPrincipled":
                    node.inputs["Specular IOR Level"].default_value = specular
                    node.inputs["Roughness"].default_value = roughness



# --------------------------------------------------------------------------- passes
def read_passes(exr_path: str) -> dict[str, np.ndarray]:
    """The passes of a multilayer EXR: 'Combined' (H,W,4), 'Depth' (H,W), 'Normal',
    'Diffuse Color' (H,W,3), float32, row 0 at the top."""
    out = {}
    with OpenEXR.File(exr_path, separate_channels=False) as f:
        for part in f.parts:
            for name, ch in part.channels.items():
                pass_name = name.split(".", 1)[1] if "." in name else name
                base = pass_name.split(".")[0]
                out.setdefault(base, {})[pass_name] = ch.pixels
    passes = {}
    for base, chans in out.items():
        if len(chans) == 1:
            passes[base] = next(iter(chans.values()))
        else:  # separate X, Y, Z channels
            keys = sorted(chans, key=lambda k: "XYZRGBA".find(k.rsplit(".", 1)[-1]))
            passes[base] = np.stack([chans[k] for k in keys], axis=-1)
    return passes


def temp_dir() -> str:
    """Scratch space for EXRs: RAM-backed where there is some."""
    shm = "/dev/shm"
    base = shm if os.path.isdir(shm) and os.access(shm, os.W_OK) else None
    # The pid in the name lets a later worker remove what a killed one left behind.
    return tempfile.mkdtemp(prefix=f"{TEMP_PREFIX}{os.getpid()}-", dir=base)


def rss_mb() -> float:
    """Resident memory of this process in MB."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3


__all__ = ["select_device", "reset_blender", "BlenderRenderer", "read_passes", "temp_dir",
           "rss_mb"]
