"""The names shapegen gives what it makes in Blender and on disk while rendering, in one place
and without bpy, so the bpy modules, the tests and the benchmarks that look those things up
all read the same spelling.
"""

from __future__ import annotations

from types import MappingProxyType

#: Blender object (and light datablock) name of each lamp type (read-only).
LAMP_OBJECTS = MappingProxyType({"AREA": "shapegen_area", "POINT": "shapegen_point"})

#: The lamp types of the scene, one lamp of each; also the order of the per-view light
#: record's slots (0 the area lamp, 1 the point lamp) and the original's lamp list.
LAMPS = tuple(LAMP_OBJECTS)

#: Blender object (and camera datablock) name of the camera.
CAMERA_OBJECT = "shapegen_camera"

#: The world made when the scene has none.
WORLD = "shapegen_world"

#: Materials the renderer makes: one colour for every mesh under the Lambertian and the
#: random-colour modes, and the Principled stand-in for a mesh slot that has no material.
LAMBERTIAN_MATERIAL = "shapegen_lambertian"
PRINCIPLED_MATERIAL = "shapegen_principled"
DEFAULT_MATERIAL = "shapegen_default"

#: A render child's scratch folder for EXRs is ``<TEMP_PREFIX><pid>-<random>``; the pid
#: lets a later child remove what a killed one left behind.
TEMP_PREFIX = "shapegen-render-"

__all__ = ["LAMPS", "LAMP_OBJECTS", "CAMERA_OBJECT", "WORLD", "LAMBERTIAN_MATERIAL",
           "PRINCIPLED_MATERIAL", "DEFAULT_MATERIAL", "TEMP_PREFIX"]
