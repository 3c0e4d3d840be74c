"""glTF objects into the scene through Blender's own importer (bpy's bundled io_scene_gltf2),
as Objaverse's and kubric's renderers do, with the asset's PBR materials. Checked against
bpy 5.0.1. Imported only in the render worker's child process, from
``blender.BlenderRenderer.load_object``.

The importer turns glTF's +y-up frame into Blender's +z-up one (x, y, z) -> (x, -z, y) on
every node; the roots are turned back and normalized here, so Blender's world is the
normalized object frame the geometry stage wrote, +y up, as for every other source. The
importer gets a static copy of the file (``geometry.gltf.write_static_copy``: no animations,
cameras or lights), and armatures are put in their rest pose, so every node sits where the
geometry stage's loader put it.

What each material mode keeps of the asset (``[material] mode`` of the scene preset):
- ``original``: the asset's materials as the importer builds them (base colour, metallic,
  roughness, normal map, emission, alpha blend and mask); ``pbr = "jitter"`` sets the
  Principled specular and roughness as for ShapeNet, ``"keep"`` (default) leaves them.
- ``lambertian`` and ``random_color``: every Principled BSDF becomes the preset's surface
  (white Lambertian: no specular, metal, coat, sheen, transmission or emission; or the drawn
  colour with the drawn specular and roughness), keeping the asset's alpha (its cut-outs) and
  normal maps (its surface detail).
In every mode the masks, depth and normals follow alpha: a surface counts where its alpha is
at least ``[material] alpha_threshold`` (0.5; Cycles' ``pass_alpha_threshold``), so a mask
cut-out or a blended surface under half opacity shows what lies behind it (0: every surface
counts, as for OBJ sources). The Normal pass carries the shading normal Cycles used,
normal maps included.
"""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix  # bpy's

from ..geometry.gltf import write_static_copy
from .names import LAMBERTIAN_MATERIAL, PRINCIPLED_MATERIAL
from .plan import ObjectPlan

#: glTF (x, y, z) -> Blender (x, -z, y): the importer's conversion, undone on the roots.
GLTF_TO_BLENDER = np.array([[1.0, 0, 0, 0], [0, 0, -1.0, 0], [0, 1.0, 0, 0], [0, 0, 0, 1.0]])
#: The renderer's scene must fill the normalized box as the geometry stage's did: its centre
#: at the origin and its longest side 1, to this (normalized units; float32 round-off).
FRAME_TOLERANCE = 1e-3

#: Principled inputs set for a replaced surface, so the BSDF is the preset's alone.
_PLAIN = {"Metallic": 0.0, "Coat Weight": 0.0, "Sheen Weight": 0.0,
          "Transmission Weight": 0.0, "Subsurface Weight": 0.0, "Emission Strength": 0.0,
          "Specular Tint": (1.0, 1.0, 1.0, 1.0), "Anisotropic": 0.0, "Thin Film Thickness": 0.0}


def _unlink(nt, socket) -> None:
    for link in list(socket.links):
        nt.links.remove(link)


def _set(nt, bsdf, name: str, value) -> None:
    sock = bsdf.inputs.get(name)
    if sock is None:
        return
    _unlink(nt, sock)
    sock.default_value = value


def _replace_surfaces(meshes, color, specular: float, roughness: float,
                      fallback_name: str) -> None:
    """Every Principled BSDF of the meshes' materials made the preset's surface, alpha and
    normal inputs kept; a slot without a Principled BSDF (or without a material) gets a plain
    one."""
    plain = None
    done = set()
    for o in meshes:
        if not o.data.materials:
            o.data.materials.append(None)
        for i, mat in enumerate(o.data.materials):
            bsdfs = [n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled"
                     ] if mat is not None and mat.node_tree else []
            if not bsdfs:
                if plain is None:
                    plain = bpy.data.materials.new(fallback_name)
                    bsdfs_plain = [n for n in plain.node_tree.nodes
                                   if n.bl_idname == "ShaderNodeBsdfPrincipled"]
                    _plain_bsdf(plain.node_tree, bsdfs_plain[0], color, specular, roughness)
                o.data.materials[i] = plain
                continue
            if mat.name in done:
                continue
            done.add(mat.name)
            for b in bsdfs:
                _plain_bsdf(mat.node_tree, b, color, specular, roughness)


def _plain_bsdf(nt, bsdf, color, specular: float, roughness: float) -> None:
    _set(nt, bsdf, "Base Color", (*color, 1.0))
    _set(nt, bsdf, "Specular IOR Level", float(specular))
    _set(nt, bsdf, "Roughness", float(roughness))
    for name, value in _PLAIN.items():
        _set(nt, bsdf, name, value)


def _jitter(meshes, specular: float, roughness: float) -> None:
    """pbr = "jitter": the Principled specular and roughness set as on ShapeNet's materials
    (a roughness texture, where the asset has one, is replaced by the drawn value)."""
    for o in meshes:
        for mat in o.data.materials:
            if mat is None or not mat.node_tree:
                continue
            for b in mat.node_tree.nodes:
                if b.bl_idname == "ShaderNodeBsdfPrincipled":
                    _set(mat.node_tree, b, "Specular IOR Level", float(specular))
                    _set(mat.node_tree, b, "Roughness", float(roughness))


def world_vertices(meshes) -> np.ndarray:
    """(N, 3) float64: the meshes' vertices as Cycles renders them (modifiers applied, the
    rest pose), in Blender's world."""
    dg = bpy.context.evaluated_depsgraph_get()
    out = []
    for o in meshes:
        e = o.evaluated_get(dg)
        m = e.to_mesh()
        try:
            co = np.empty(len(m.vertices) * 3, np.float32)
            m.vertices.foreach_get("co", co)
        finally:
            e.to_mesh_clear()
        mw = np.asarray(e.matrix_world, dtype=np.float64)
        out.append(co.reshape(-1, 3).astype(np.float64) @ mw[:3, :3].T + mw[:3, 3])
    return np.concatenate(out) if out else np.zeros((0, 3))


def import_gltf(plan: ObjectPlan, work_dir: Path) -> tuple[list, np.ndarray, list[str]]:
    """Import the asset in the normalized object frame -> (mesh objects, their vertices
    (N, 3) in that frame, warnings). RuntimeError (an input failure) names the file when the
    importer fails or drops every face, or when the imported scene does not fill the
    normalized box as the geometry stage's did (depth would not land on its mesh)."""
    job = plan.job
    src = Path(str(job.mesh_path))
    try:
        copy, warnings = write_static_copy(src, str(job.root), work_dir)
    except Exception as e:  # noqa: BLE001 - MeshError from the container check
        raise RuntimeError(str(e)) from e
    before = set(bpy.data.objects.keys())
    try:
        result = bpy.ops.import_scene.gltf(filepath=str(copy), loglevel=50,
                                           disable_bone_shape=True,
                                           import_select_created_objects=False,
                                           # into the scene's own collection: a collection
                                           # per object would outlive clear_object
                                           import_scene_as_collection=False,
                                           guess_original_bind_pose=True,
                                           import_shading="NORMALS")
    except Exception as e:  # noqa: BLE001 - the importer raises what its parser meets
        raise RuntimeError(f"{src}: Blender's glTF importer failed "
                           f"({type(e).__name__}: {str(e).strip().splitlines()[-1:]})") from e
    if "FINISHED" not in result:
        raise RuntimeError(f"{src}: Blender's glTF importer did not finish ({result})")
    new = [bpy.data.objects[n] for n in bpy.data.objects.keys() if n not in before]
    for o in list(new):  # the preset's camera and lamps are the only ones
        if o.type in {"CAMERA", "LIGHT"}:
            bpy.data.objects.remove(o, do_unlink=True)
            new.remove(o)
    for o in new:
        if o.type == "ARMATURE":
            o.data.pose_position = "REST"
    meshes = [o for o in new if o.type == "MESH" and o.name in bpy.context.scene.objects]
    if not meshes or not any(len(o.data.polygons) for o in meshes):
        raise RuntimeError(f"{src}: no faces (Blender's glTF importer made no mesh)")
    s = 1.0 / float(job.norm_scale)
    n = np.eye(4)
    n[:3, :3] *= s
    n[:3, 3] = -np.asarray(tuple(float(x) for x in job.norm_center), dtype=float) * s
    to_frame = n @ GLTF_TO_BLENDER.T  # Blender world -> glTF frame -> normalized frame
    for o in new:
        if o.parent is None:
            m = to_frame @ np.asarray(o.matrix_world, dtype=np.float64)
            o.matrix_world = Matrix([list(map(float, row)) for row in m])
    bpy.context.view_layer.update()
    verts = world_vertices(meshes)
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    off = max(float(np.abs((lo + hi) / 2).max()), abs(float((hi - lo).max()) - 1.0))
    if not np.isfinite(off) or off > FRAME_TOLERANCE:
        raise RuntimeError(f"{src}: the scene Blender imports is not the geometry stage's "
                           f"(its box is off the normalized one by {off:.3g}; a skin whose "
                           f"bind pose differs from its stored mesh, or morph targets)")
    bpy.context.scene.view_layers[0].pass_alpha_threshold = float(
        plan.scene.material.alpha_threshold)
    return meshes, verts, warnings


def assign_gltf_materials(plan: ObjectPlan, meshes) -> None:
    """The scene preset's material mode applied to the asset's materials (module docstring)."""
    mode = plan.scene.material.mode
    if mode == "lambertian":
        # Principled with specular, metal and the rest at 0 is Lambertian (Blender 4+)
        _replace_surfaces(meshes, plan.color, 0.0, 1.0, LAMBERTIAN_MATERIAL)
    elif mode == "random_color":
        _replace_surfaces(meshes, plan.color, plan.specular_ior_level, plan.roughness,
                          PRINCIPLED_MATERIAL)
    elif plan.scene.material.pbr == "jitter":
        _jitter(meshes, plan.specular_ior_level, plan.roughness)


__all__ = ["GLTF_TO_BLENDER", "import_gltf", "assign_gltf_materials",
           "world_vertices"]
