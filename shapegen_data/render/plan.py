"""What one object's renders look like, in plain Python: poses, lights, material draws and
background crops (kubric-style; no bpy here). ``blender.py`` turns a plan into bpy calls.

Every random draw derives from (seed, uid, stage, view) through ``seeding.rng_for``, so the same
seed gives the same images whatever the worker count or order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..camera import rig_to_camera, sample_views
from ..config import CameraConfig, CyclesConfig, PoseConfig, SceneConfig, to_dict
from ..seeding import rng_for
from .job import RenderJob


@dataclass(frozen=True)
class LightPlan:
    """The one light of a view. location: (3,) in the camera rig frame; matrix_world: (4, 4)
    in the normalized object frame (Blender's world). size: area side or point radius."""

    type: str
    location: tuple[float, float, float]
    strength: float
    temperature: float
    size: float
    matrix_world: np.ndarray

    def attrs(self) -> dict:
        return {"type": self.type, "location": list(self.location),
                "strength": self.strength, "temperature": self.temperature, "size": self.size}


@dataclass(frozen=True)
class CropPlan:
    """A background: photo index into the worker's list and the crop box (x0, y0, x1, y1)."""

    photo: int
    box: tuple[int, int, int, int]


@dataclass(frozen=True)
class ViewPlan:
    index: int
    world_to_camera: np.ndarray      # (4, 4) normalized object frame -> OpenCV camera frame
    light: LightPlan
    background: CropPlan | None


@dataclass(frozen=True)
class ObjectPlan:
    """Everything the Blender side needs for one object (picklable)."""

    uid: str
    mesh_path: str
    root: str
    norm_center: tuple[float, float, float]
    norm_scale: float
    material_mode: str               # "lambertian" | "original"
    color: tuple[float, float, float]
    specular_ior_level: float
    roughness: float
    ambient: float
    resolution: int
    focal_length_mm: float
    sensor_mm: float
    K: np.ndarray                    # (3, 3)
    azimuth: np.ndarray              # (V,) degrees
    elevation: np.ndarray            # (V,) degrees
    object_rotation: np.ndarray      # (3, 3)
    views: tuple[ViewPlan, ...]
    cycles: CyclesConfig
    albedo: bool
    background_color: tuple[float, float, float]


def draw_light(scene: SceneConfig, seed: int, uid: str, view: int,
               world_to_camera: np.ndarray, distance: float) -> LightPlan:
    """The view's single light. Unlike the original, only the drawn light is on (the original
    moved and re-powered every lamp) and an area light's strength comes from
    ``area_strength_range`` (the original used the point range)."""
    L = scene.lights
    rng = rng_for(seed, uid, "light", view)
    kind = L.types[int(rng.integers(len(L.types)))]
    if kind == "AREA":
        loc = np.asarray(L.area_location, dtype=float)
        strength = float(rng.uniform(*L.area_strength_range))
        size = float(L.area_size)
    else:
        corner = np.asarray(L.point_locations[int(rng.integers(len(L.point_locations)))], float)
        loc = corner + rng.uniform(-L.point_jitter, L.point_jitter, size=3)
        strength = float(rng.uniform(*L.point_strength_range))
        size = float(rng.uniform(*L.point_size_range))
    temperature = float(rng.uniform(*L.temperature_range))
    # rig -> camera -> world; in the rig frame the light keeps its default orientation, so an
    # area light (emitting along its local -z) faces down the rig's z axis.
    local = np.eye(4)
    local[:3, 3] = loc
    m = np.linalg.inv(world_to_camera) @ rig_to_camera(distance) @ local
    return LightPlan(kind, tuple(float(x) for x in loc), strength, temperature, size, m)


def draw_crop(seed: int, uid: str, view: int, sizes: list[tuple[int, int]],
              min_crop: float) -> CropPlan:
    """A random square crop of a random photo; sizes: (width, height) of each photo."""
    rng = rng_for(seed, uid, "background", view)
    i = int(rng.integers(len(sizes)))
    w, h = sizes[i]
    side = max(1, int(round(min(w, h) * rng.uniform(min_crop, 1.0))))
    x0 = int(rng.integers(0, w - side + 1))
    y0 = int(rng.integers(0, h - side + 1))
    return CropPlan(i, (x0, y0, x0 + side, y0 + side))


def plan_object(job: RenderJob, scene: SceneConfig, camera: CameraConfig, poses: PoseConfig,
                photo_sizes: list[tuple[int, int]] | None = None) -> ObjectPlan:
    """The full description of one object's renders."""
    views = sample_views(job.seed, job.uid, poses, camera)
    rng = rng_for(job.seed, job.uid, "material")
    spec = float(rng.uniform(*scene.material.specular_ior_level_range))
    rough = float(rng.uniform(*scene.material.roughness_range))
    photos = scene.background.mode == "photos"
    if photos and not photo_sizes:
        raise ValueError("scene wants photo backgrounds but none were given")
    vplans = []
    for v in range(poses.views):
        w2c = views.world_to_camera[v]
        light = draw_light(scene, job.seed, job.uid, v, w2c, camera.distance)
        crop = draw_crop(job.seed, job.uid, v, photo_sizes, scene.background.min_crop) \
            if photos else None
        vplans.append(ViewPlan(v, w2c, light, crop))
    return ObjectPlan(
        uid=job.uid, mesh_path=str(job.mesh_path), root=str(job.root),
        norm_center=tuple(float(x) for x in job.norm_center),
        norm_scale=float(job.norm_scale),
        material_mode=scene.material.mode, color=tuple(scene.material.color),
        specular_ior_level=spec, roughness=rough, ambient=float(scene.lights.ambient),
        resolution=camera.resolution, focal_length_mm=camera.focal_length_mm,
        sensor_mm=camera.sensor_mm, K=views.K, azimuth=views.azimuth,
        elevation=views.elevation, object_rotation=views.object_rotation,
        views=tuple(vplans), cycles=scene.cycles, albedo=scene.albedo,
        background_color=tuple(scene.background.color))


def plan_attrs(plan: ObjectPlan) -> dict:
    """The draws of a plan as JSON-able attributes."""
    out = {"material": {"mode": plan.material_mode,
                        "specular_ior_level": plan.specular_ior_level,
                        "roughness": plan.roughness},
           "lights": [v.light.attrs() for v in plan.views],
           "cycles": to_dict(plan.cycles)}
    if plan.views and plan.views[0].background is not None:
        out["backgrounds"] = [{"photo": v.background.photo, "box": list(v.background.box)}
                              for v in plan.views]
    return out


__all__ = ["LightPlan", "CropPlan", "ViewPlan", "ObjectPlan", "draw_light", "draw_crop",
           "plan_object", "plan_attrs"]
