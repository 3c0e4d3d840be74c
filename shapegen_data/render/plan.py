"""What one object's renders look like, in plain Python: poses, lights, material draws and
background crops (kubric-style; no bpy here). ``blender.py`` turns a plan into bpy calls.

Every random draw derives from (seed, uid, stage, view) through ``seeding.rng_for``, so the same
seed gives the same images whatever the worker count or order.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass

import numpy as np

from ..camera import lamp_matrix_world, original_to_camera, sample_views, transform
from ..config import CameraConfig, PoseConfig, SceneConfig, to_dict
from ..seeding import rng_for
from .job import RenderJob
from .names import LAMPS


@dataclass(frozen=True)
class LightPlan:
    """One lamp that is on in a view, as rendered. type: the lamp (AREA or POINT);
    position: (3,) in the camera frame, normalized units; power: W (Blender 5.0), scaled to
    the render's units; size: area side or point radius, normalized units; strength and
    location: the drawn values in the preset's terms (the original's frame and units);
    matrix_world: (4, 4) in the normalized object frame (Blender's world)."""

    type: str
    location: tuple[float, float, float]
    strength: float
    position: tuple[float, float, float]
    power: float
    temperature: float
    size: float
    matrix_world: np.ndarray

    def attrs(self) -> dict:
        return {"type": self.type, "position": list(self.position), "power": self.power,
                "temperature": self.temperature, "size": self.size,
                "location": list(self.location), "strength": self.strength}


def _lamp(kind: str, loc, strength: float, temperature: float, size: float,
          world_to_camera: np.ndarray, scene: SceneConfig, distance: float) -> LightPlan:
    """A lamp drawn in the original's frame and units, placed and scaled for the render."""
    L = scene.lights
    s = distance / L.frame_distance
    loc = np.asarray(loc, dtype=float)
    pos = transform(original_to_camera(L.frame_distance, distance), loc[None])[0]
    return LightPlan(kind, tuple(float(x) for x in loc), float(strength),
                     tuple(float(x) for x in pos), float(strength) * s * s,
                     float(temperature), float(size) * s, lamp_matrix_world(world_to_camera, pos))


@dataclass(frozen=True)
class CropPlan:
    """A background: photo index into the worker's list and the crop box (x0, y0, x1, y1)."""

    photo: int
    box: tuple[int, int, int, int]


@dataclass(frozen=True)
class ViewPlan:
    index: int
    world_to_camera: np.ndarray      # (4, 4) normalized object frame -> OpenCV camera frame
    lights: tuple[LightPlan, ...]    # the lamps that are on, at most one per type
    background: CropPlan | None


@dataclass(frozen=True)
class ObjectPlan:
    """Everything the Blender side needs for one object (picklable): the job, the scene and
    the camera it is rendered with, and the random draws. Each value has one name: the mesh
    and its frame are ``job``'s (``plan.job.mesh_path``), the appearance ``scene``'s
    (``plan.scene.cycles``), the image size and lens ``camera``'s
    (``plan.camera.resolution``); the fields below are the plan's own draws."""

    job: RenderJob
    scene: SceneConfig
    camera: CameraConfig
    color: tuple[float, float, float]  # drawn for random_color, else the scene's
    specular_ior_level: float
    roughness: float
    K: np.ndarray                    # (3, 3)
    azimuth: np.ndarray              # (V,) degrees
    elevation: np.ndarray            # (V,) degrees
    object_rotation: np.ndarray      # (3, 3)
    views: tuple[ViewPlan, ...]


def draw_light(scene: SceneConfig, seed: int, uid: str, view: int,
               world_to_camera: np.ndarray, distance: float) -> LightPlan:
    """The view's single light (``light_jitter = "corrected"``). Unlike the original, only the
    drawn light is on (the original moved and re-powered every lamp) and an area light's
    strength comes from ``area_strength_range`` (the original used the point range)."""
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
    return _lamp(kind, loc, strength, temperature, size, world_to_camera, scene, distance)


#: The original made its point lamp at a corner jittered by this much (then 0.5 per view).
ORIGINAL_START_JITTER = 0.25


def draw_lights_original(scene: SceneConfig, seed: int, uid: str,
                         world_to_camera: np.ndarray, distance: float
                         ) -> list[tuple[LightPlan, ...]]:
    """Per view, the lamps as the original's jitter left them (``light_jitter = "original"``).

    The original made an area lamp at ``area_location`` and, when it jittered lights, a point
    lamp at a corner; per view it drew one type and then, for every lamp in turn: on a POINT
    draw, a new corner + jitter, a strength from the point range (whole watts), a
    temperature and a soft size; on an AREA draw, a strength from the point range and a
    temperature only (the lamps stay where the last POINT draw put them). Every lamp is on.
    An area lamp keeps its size and faces -z wherever it moves. With ``types = ["AREA"]``
    (Basic) the original did not jitter: the area lamp alone, its strength and temperature
    drawn from the scene's ranges. world_to_camera: (V, 4, 4).
    """
    L = scene.lights
    V = len(world_to_camera)
    if "POINT" not in L.types:  # no jitter in the original: its one area lamp
        return [(draw_light(scene, seed, uid, v, world_to_camera[v], distance),)
                for v in range(V)]
    rng0 = rng_for(seed, uid, "light", "original-start")
    start = np.asarray(L.point_locations[int(rng0.integers(len(L.point_locations)))], float)
    # [location, strength, temperature, size] of each lamp, carried from view to view
    state = {"AREA": [np.asarray(L.area_location, float), float(L.area_strength_range[0]),
                      float(L.temperature_range[0]), float(L.area_size)],
             "POINT": [start + rng0.uniform(-ORIGINAL_START_JITTER, ORIGINAL_START_JITTER, 3),
                       0.0, float(L.temperature_range[0]), 0.0]}
    lo_s, hi_s = (int(round(x)) for x in L.point_strength_range)
    lo_t, hi_t = (int(round(x)) for x in L.temperature_range)
    out = []
    for v in range(V):
        rng = rng_for(seed, uid, "light", v)
        kind = L.types[int(rng.integers(len(L.types)))]
        lamps = []
        for lamp in LAMPS:  # the original's lamp list: the area lamp first
            st = state[lamp]
            st[1] = float(rng.integers(lo_s, max(hi_s, lo_s + 1)))   # numpy randint: high open
            st[2] = float(rng.integers(lo_t, max(hi_t, lo_t + 1)))
            if kind == "POINT":
                corner = np.asarray(L.point_locations[int(rng.integers(len(L.point_locations)))],
                                    float)
                st[0] = corner + rng.uniform(-L.point_jitter, L.point_jitter, size=3)
                size = float(rng.uniform(*L.point_size_range))
                if lamp == "POINT":
                    st[3] = size             # an area lamp's soft size does nothing
            lamps.append(_lamp(lamp, st[0], st[1], st[2], st[3], world_to_camera[v], scene,
                               distance))
        out.append(tuple(lamps))
    return out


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
    color = tuple(scene.material.color)
    if scene.material.mode == "random_color":  # the original's add_principled_material
        h, sat, light = rng.uniform(), 0.5 + rng.uniform() / 2.0, 0.4 + rng.uniform() / 5.0
        color = tuple(float(x) for x in colorsys.hls_to_rgb(h, light, sat))
    photos = scene.background.mode == "photos"
    if photos and not photo_sizes:
        raise ValueError("scene wants photo backgrounds but none were given")
    if scene.light_jitter == "original":
        lights = draw_lights_original(scene, job.seed, job.uid, views.world_to_camera,
                                      camera.distance)
    else:
        lights = [(draw_light(scene, job.seed, job.uid, v, views.world_to_camera[v],
                              camera.distance),) for v in range(poses.views)]
    vplans = []
    for v in range(poses.views):
        w2c = views.world_to_camera[v]
        crop = draw_crop(job.seed, job.uid, v, photo_sizes, scene.background.min_crop) \
            if photos else None
        vplans.append(ViewPlan(v, w2c, lights[v], crop))
    return ObjectPlan(
        job=job, scene=scene, camera=camera, color=color, specular_ior_level=spec,
        roughness=rough, K=views.K, azimuth=views.azimuth, elevation=views.elevation,
        object_rotation=views.object_rotation, views=tuple(vplans))


def plan_attrs(plan: ObjectPlan) -> dict:
    """The draws of a plan as JSON-able attributes."""
    out = {"material": {"mode": plan.scene.material.mode, "color": list(plan.color),
                        "specular_ior_level": plan.specular_ior_level,
                        "roughness": plan.roughness},
           "lights": [[lp.attrs() for lp in v.lights] for v in plan.views],
           "cycles": to_dict(plan.scene.cycles)}
    if plan.views and plan.views[0].background is not None:
        out["backgrounds"] = [{"photo": v.background.photo, "box": list(v.background.box)}
                              for v in plan.views]
    return out


#: Pixels added around the projected bounding box (the pixel filter reaches 0.75 px beyond).
CROP_MARGIN_PX = 3


def crop_box(vertices: np.ndarray, K: np.ndarray, world_to_camera: np.ndarray,
             resolution: int, margin: int = CROP_MARGIN_PX) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1) pixel box (columns x0..x1-1, rows y0..y1-1 from the top) around the
    projected bounding box of ``vertices`` plus ``margin`` pixels, or None for the whole
    frame. A triangle in front of the camera projects inside the box of its projected
    corners, so nothing of the object lies outside."""
    pc = vertices @ world_to_camera[:3, :3].T + world_to_camera[:3, 3]
    if len(pc) == 0 or (pc[:, 2] <= 1e-6).any():  # empty, or reaching behind the camera
        return None
    uv = pc @ np.asarray(K, float).T
    x, y = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
    box = (int(np.floor(x.min())) - margin, int(np.floor(y.min())) - margin,
           int(np.ceil(x.max())) + margin, int(np.ceil(y.max())) + margin)
    x0, y0 = max(box[0], 0), max(box[1], 0)
    x1, y1 = min(box[2], resolution), min(box[3], resolution)
    if x1 - x0 < 1 or y1 - y0 < 1:
        return None
    if (x0, y0, x1, y1) == (0, 0, resolution, resolution):
        return None
    return x0, y0, x1, y1


def light_record(plan: ObjectPlan) -> dict[str, np.ndarray]:
    """The per-view light record of the render group: one slot per lamp of ``LAMPS`` (0 the
    area lamp, 1 the point lamp). light_on (V, 2) bool; light_position (V, 2, 3) float32 in the
    camera frame (normalized units); light_power (V, 2) float32 W; light_temperature (V, 2)
    float32 K; light_size (V, 2) float32 (area side, point radius; normalized units). Slots
    of lamps that are off hold zeros."""
    V, n = len(plan.views), len(LAMPS)
    on = np.zeros((V, n), bool)
    pos = np.zeros((V, n, 3), np.float32)
    power, temp, size = (np.zeros((V, n), np.float32) for _ in range(3))
    for v, view in enumerate(plan.views):
        for lp in view.lights:
            k = LAMPS.index(lp.type)
            on[v, k] = True
            pos[v, k] = lp.position
            power[v, k], temp[v, k], size[v, k] = lp.power, lp.temperature, lp.size
    return {"light_on": on, "light_position": pos, "light_power": power,
            "light_temperature": temp, "light_size": size}


__all__ = ["CROP_MARGIN_PX", "crop_box", "light_record", "draw_lights_original",
           "LightPlan", "CropPlan", "ViewPlan", "ObjectPlan", "draw_light", "draw_crop",
           "plan_object", "plan_attrs"]
