"""Frozen configuration with the paper's defaults; TOML in, stable hash out.

Every stage reads one of these dataclasses. A stage's hash (`stable_hash`) covers exactly the
fields that change its output: fields marked ``hash=False`` (names, worker counts, devices) are
left out, so renaming a scene or adding workers never invalidates a finished shard.

Defaults come from the paper and the original project (50 mm lens, 32 mm sensor, 256 px, 25
views, elevation [-50, 50], azimuth [0, 360]; the camera 2.2 units from an object scaled to
longest side 0.8, i.e. 2.75 in the normalized units used here) and from the original project's
``shapenet_rendering_parameters.json`` (light, material and Cycles values).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w

from .errors import ConfigError

#: Bumped when a stage's code changes its output for the same configuration; part of the
#: keys that make builds incremental (issue: "keyed by source sha256, config hash, code version").
#: render 3: non-contiguous edges marked sharp, so Cycles shades (and the Normal pass holds)
#: the corner normals Blender computes on non-manifold meshes.
#: geometry 2: a stored mesh closed by its own indices but not once merged by position
#: (simplification pinches) takes pseudonormal signs, as any closed mesh does.
CODE_VERSIONS = {"geometry": 2, "render": 3}


def setting(default: Any = dataclasses.MISSING, *, lo: float | None = None,
            hi: float | None = None, choices: tuple | None = None, hash: bool = True,
            stored: bool = True, doc: str = "", default_factory: Any = dataclasses.MISSING
            ) -> Any:
    """A dataclass field that is a setting: its default (the one place it is written), its
    validation (range ``lo``..``hi`` or ``choices``), whether it enters the stage hash
    (``hash``) and the dataset's index (``stored``: False for what belongs to the machine a
    build ran on, not to the data), and ``doc``, the command line's help text for it."""
    meta = {"lo": lo, "hi": hi, "choices": choices, "hash": hash, "stored": stored, "doc": doc}
    if isinstance(default, (list, dict, set)):
        raise TypeError("use tuples for defaults")
    return field(default=default, default_factory=default_factory, metadata=meta)


# --------------------------------------------------------------------------- camera and poses
@dataclass(frozen=True)
class CameraConfig:
    """Pinhole camera looking at the origin (paper, supplement: 'Camera Parameters')."""

    distance: float = setting(2.75, lo=0.5, hi=100.0,
                              doc="camera distance from the origin in normalized units (longest "
                                  "side 1); the original's 2.2 to an object of longest side 0.8 is "
                                  "2.75")
    focal_length_mm: float = setting(50.0, lo=1.0, hi=1000.0, doc="lens focal length (mm)")
    sensor_mm: float = setting(32.0, lo=1.0, hi=200.0, doc="sensor width (mm), square images")
    resolution: int = setting(256, lo=8, hi=8192, doc="image size: width = height (px)")


@dataclass(frozen=True)
class PoseConfig:
    """Viewer-centred poses: 2-DOF (azimuth, elevation) or 3-DOF (object rotation first)."""

    dof: int = setting(3, choices=(2, 3), doc="2: azimuth/elevation views; 3: a random object "
                                              "rotation first")
    views: int = setting(25, lo=1, hi=10000, doc="views per object")
    elevation_range: tuple[float, float] = setting((-50.0, 50.0), lo=-90.0, hi=90.0)
    azimuth_range: tuple[float, float] = setting((0.0, 360.0), lo=-360.0, hi=720.0)
    rotation: str = setting("uniform", choices=("uniform", "original"),
                            doc="3-DOF object rotation: uniform over all rotations, or the "
                                "original's (azimuth [0, 360) about +y, then elevation "
                                "[-90, 90] about +x; what --profile paper sets)")


# --------------------------------------------------------------------------- geometry
#: glTF scenes above this many faces are simplified before the watertight step
GLTF_FACE_LIMIT = 1_000_000
#: ... and above this many are refused before loading (memory, and a stage of about a minute)
GLTF_MAX_FACES = 5_000_000


@dataclass(frozen=True)
class GeometryConfig:
    """Watertight surface and the samples taken from it."""

    watertight: str = setting("udf", choices=("udf", "alpha_wrap", "none"),
                              doc="udf: offset surface of the unsigned distance; alpha_wrap: "
                                  "pymeshlab's alpha wrap; none: use the mesh as is (must be "
                                  "closed)")
    offset: float = setting(0.003, lo=0.0005, hi=0.05,
                            doc="offset of the watertight surface (normalized units; the "
                                "original's 0.003 isosurface)")
    grid_resolution: int = setting(256, lo=32, hi=1024,
                                   doc="marching-cubes resolution of the watertight surface "
                                       "(cells along the box)")
    face_budget: int = setting(100_000, lo=1000, hi=10_000_000, doc="simplify above this many "
                                                                    "faces")
    sdf_points: int = setting(100_000, lo=1, hi=100_000_000,
                              doc="SDF samples stored per object (sdf_points, sdf_values)")
    sdf_layout: str = setting("paper", choices=("paper", "sdfnet-code"),
                              doc="SDF samples: the paper's (50% within 0.03 of the surface, "
                                  "30% within 0.1, 20% uniform) or the original code's 256^3 "
                                  "grid bins")
    surface_points: int = setting(100_000, lo=1, hi=100_000_000,
                                  doc="points (with normals) sampled on the watertight surface "
                                      "per object")
    iou_points: int = setting(100_000, lo=1, hi=100_000_000,
                              doc="points for volumetric IoU per object, with their occupancy")
    gltf_face_limit: int = setting(GLTF_FACE_LIMIT, lo=1000, hi=100_000_000,
                                   doc="glTF scenes with more faces are simplified to this many "
                                       "(quadric) for the watertight step; normalization and "
                                       "renders keep the whole scene")
    gltf_max_faces: int = setting(GLTF_MAX_FACES, lo=1000, hi=1_000_000_000,
                                  doc="glTF scenes with more faces fail as an input error before "
                                      "they are loaded (memory)")

    def unused_fields(self) -> set[str]:
        """The glTF limits at their defaults are left out of the hash: they change nothing
        for other sources, so datasets built before they existed keep their hash."""
        return {k for k, d in (("gltf_face_limit", GLTF_FACE_LIMIT),
                               ("gltf_max_faces", GLTF_MAX_FACES)) if getattr(self, k) == d}


# --------------------------------------------------------------------------- scenes
@dataclass(frozen=True)
class MaterialConfig:
    """How surfaces look. 'lambertian' replaces every material; 'original' keeps the model's;
    'random_color' replaces every material by one Principled material of a random colour (hue
    uniform, saturation [0.5, 1), lightness [0.4, 0.6), drawn per object) with the specular and
    roughness ranges below, as the original's ABC renders (``add_principled_material``)."""

    mode: str = setting("original", choices=("lambertian", "original", "random_color"))
    color: tuple[float, float, float] = setting((0.8, 0.8, 0.8), lo=0.0, hi=1.0,
                                                doc="base colour of the lambertian material")
    specular_ior_level_range: tuple[float, float] = setting((0.5, 0.5), lo=0.0, hi=1.0,
                                                            doc="Principled 'Specular IOR Level', "
                                                                "drawn per object")
    roughness_range: tuple[float, float] = setting((0.5, 0.5), lo=0.0, hi=1.0,
                                                   doc="Principled roughness, drawn per object")
    pbr: str = setting("keep", choices=("keep", "jitter"),
                       doc="mode 'original' on glTF objects: keep their PBR materials as they are, "
                           "or jitter specular and roughness as ShapeNet's")
    alpha_threshold: float = setting(0.5, lo=0.0, hi=1.0,
                                     doc="glTF objects: a surface enters the mask, depth and "
                                         "normals where its alpha is at least this (0: wherever "
                                         "there is geometry, as for OBJ sources)")

    def unused_fields(self) -> set[str]:
        """Fields that cannot change the renders in this mode (left out of the hash); ``pbr``
        and ``alpha_threshold`` at their defaults too (they act on glTF objects only), so
        scenes made before them keep their hash."""
        out = {"pbr"} if self.mode != "original" or self.pbr == "keep" else set()
        if self.alpha_threshold == 0.5:
            out.add("alpha_threshold")
        if self.mode == "lambertian":
            return out | {"specular_ior_level_range", "roughness_range"}
        return out | {"color"}  # original: the model's own; random_color: drawn


@dataclass(frozen=True)
class LightConfig:
    """Lights, given in the original's scene frame: the camera at (0, 0, frame_distance)
    looking down -z with +y up, the object at the origin (``empty_scene.blend``). The original
    turned the object in front of that fixed camera and lights, so the lights keep their place
    relative to the camera whatever the view. Positions and sizes are in the original's units;
    the renderer scales them by ``s = camera.distance / frame_distance`` and the powers by
    ``s**2`` (the same light reaches the object as in the original: irradiance ~ P / d**2).

    Powers are Blender 5.0 light powers in W. Blender 2.79 Cycles lamp strengths (the Emission
    node's Strength on a lamp) carry over unchanged: Blender's own versioning code converts a
    2.79 Cycles lamp with nodes by ``light.energy = emission_strength`` (blender/blender,
    ``source/blender/blenloader/intern/versioning_280.cc``, ``light_emission_unify``), and
    Cycles kept that unit since; so the JSON's numbers go in as they are.

    ``light_jitter`` (SceneConfig) decides how the lamps are drawn per view.
    """

    types: tuple[str, ...] = setting(("AREA",), choices=("AREA", "POINT"))
    frame_distance: float = setting(2.2, lo=0.01, hi=100.0,
                                    doc="the camera's distance in the frame the light positions "
                                        "are given in (the original's 2.2)")
    area_location: tuple[float, float, float] = setting((0.0, 0.0, 3.5), lo=-100.0, hi=100.0)
    area_size: float = setting(10.0, lo=0.01, hi=100.0)
    area_strength_range: tuple[float, float] = setting((400.0, 400.0), lo=0.0, hi=1e6,
                                                       doc="watts, drawn per view")
    point_locations: tuple[tuple[float, float, float], ...] = setting(
        ((2.5, 2.5, 3.0), (-2.5, 2.5, 3.0), (2.5, -2.5, 3.0), (-2.5, -2.5, 3.0)),
        lo=-100.0, hi=100.0, doc="one corner is drawn per view")
    point_jitter: float = setting(0.5, lo=0.0, hi=10.0, doc="uniform jitter of the point light")
    point_strength_range: tuple[float, float] = setting((150.0, 300.0), lo=0.0, hi=1e6)
    point_size_range: tuple[float, float] = setting((0.05, 0.1), lo=0.0, hi=10.0,
                                                    doc="soft-shadow radius of the point light")
    temperature_range: tuple[float, float] = setting((6000.0, 6000.0), lo=1000.0, hi=20000.0,
                                                     doc="colour temperature (K), drawn per view")
    ambient: float = setting(0.0509, lo=0.0, hi=100.0,
                             doc="grey world light from all sides (the world colour of the "
                                 "original's empty_scene.blend, read with bpy 5.0.1); the film is "
                                 "transparent, so it never shows")

    def unused_fields(self) -> set[str]:
        """Fields of light types that are never drawn (left out of the hash)."""
        out = set()
        if "AREA" not in self.types:
            out |= {"area_location", "area_size", "area_strength_range"}
        if "POINT" not in self.types:
            out |= {"point_locations", "point_jitter", "point_strength_range",
                    "point_size_range"}
        return out


@dataclass(frozen=True)
class SceneCameraConfig:
    """Camera values a scene may fix (the original's ABC renders: 224 px, and
    empty_scene.blend's 50 mm lens); 0 keeps the build's (``--resolution`` and the 50 mm
    default)."""

    focal_length_mm: float = setting(0.0, lo=0.0, hi=1000.0, doc="0: the build's lens")
    resolution: int = setting(0, lo=0, hi=8192, doc="0: the build's image size")


@dataclass(frozen=True)
class BackgroundConfig:
    """What lies behind the object: a flat colour, or random crops of photos (SUN-style)."""

    mode: str = setting("color", choices=("color", "photos"))
    color: tuple[float, float, float] = setting((1.0, 1.0, 1.0), lo=0.0, hi=1.0)
    directory: str = setting("", doc="folder of photos; empty: --backgrounds, else the bundled "
                                     "ones")
    min_crop: float = setting(0.5, lo=0.05, hi=1.0, doc="smallest crop side, as a share of the "
                                                        "photo's shorter side")

    def unused_fields(self) -> set[str]:
        return {"directory", "min_crop"} if self.mode == "color" else {"color"}


@dataclass(frozen=True)
class CyclesConfig:
    """Cycles settings (original: 25 samples, 2 bounces, denoising on, transparent film)."""

    samples: int = setting(25, lo=1, hi=100_000)
    max_bounces: int = setting(2, lo=0, hi=1024)
    diffuse_bounces: int = setting(2, lo=0, hi=1024)
    glossy_bounces: int = setting(2, lo=0, hi=1024)
    transmission_bounces: int = setting(2, lo=0, hi=1024)
    transparent_max_bounces: int = setting(2, lo=0, hi=1024)
    denoise: bool = setting(True)
    denoiser_quality: str = setting("FAST", choices=("HIGH", "BALANCED", "FAST"),
                                    doc="OIDN quality; FAST costs a fraction of HIGH on the CPU")
    denoise_prefilter: str = setting("FAST", choices=("NONE", "FAST", "ACCURATE"))
    denoise_guides: str = setting("RGB_ALBEDO_NORMAL", choices=("RGB", "RGB_ALBEDO",
                                                                "RGB_ALBEDO_NORMAL"),
                                  doc="OIDN guide passes")
    adaptive_threshold: float = setting(0.0, lo=0.0, hi=1.0, doc="0 turns adaptive sampling off")
    adaptive_min_samples: int = setting(0, lo=0, hi=100_000,
                                        doc="samples every pixel takes before adaptive sampling "
                                            "may stop it; 0: Cycles' own choice")
    pixel_filter_width: float = setting(1.5, lo=0.01, hi=10.0)
    light_tree: bool = setting(False, doc="Cycles' light tree: with the one or two lamps of a "
                                          "scene it only costs time (about 10 %)")
    crop_to_object: bool = setting(True, doc="trace and denoise only the object's projected "
                                             "bounding box (plus a margin) of each view; the film "
                                             "is transparent, so nothing else shows")

    def unused_fields(self) -> set[str]:
        """adaptive_min_samples without adaptive sampling, or at 0 (Cycles' own choice, what
        renders made before the field existed used): left out of the hash, so those scenes
        keep theirs."""
        if self.adaptive_threshold == 0 or self.adaptive_min_samples == 0:
            return {"adaptive_min_samples"}
        return set()


@dataclass(frozen=True)
class SceneConfig:
    """A render condition (Basic, LRBg, or a user's own), as in ``blender_scenes/*.toml``."""

    name: str = setting("custom", hash=False)
    description: str = setting("", hash=False)
    material: MaterialConfig = field(default_factory=MaterialConfig, metadata={"hash": True})
    lights: LightConfig = field(default_factory=LightConfig, metadata={"hash": True})
    background: BackgroundConfig = field(default_factory=BackgroundConfig,
                                         metadata={"hash": True})
    cycles: CyclesConfig = field(default_factory=CyclesConfig, metadata={"hash": True})
    camera: SceneCameraConfig = field(default_factory=SceneCameraConfig,
                                      metadata={"hash": True})
    albedo: bool = setting(False, doc="also write the albedo (diffuse colour) pass")
    shading: str = setting("smooth", choices=("smooth", "flat"),
                           doc="smooth: as the original (custom normals cleared, normals made "
                               "consistent outward, smooth shading with edges sharper than "
                               "smooth_angle kept sharp); flat: the faces' own normals")
    smooth_angle: float = setting(30.0, lo=0.0, hi=180.0,
                                  doc="degrees; edges between faces further apart stay sharp (the "
                                      "2.79 OBJ importer's auto smooth, 30); 180: smooth "
                                      "everywhere")
    light_jitter: str = setting("corrected", choices=("corrected", "original"),
                                doc="corrected: per view one light type is drawn and only that "
                                    "lamp is on, each type with its own strength range; original: "
                                    "the original's jitter (one type drawn, applied to every lamp, "
                                    "the point strength range for both), for exact reproduction")

    def unused_fields(self) -> set[str]:
        return {"smooth_angle"} if self.shading == "flat" else set()

    def render_camera(self, camera: "CameraConfig") -> "CameraConfig":
        """The build's camera with the values this scene fixes."""
        c = self.camera
        return dataclasses.replace(
            camera, focal_length_mm=c.focal_length_mm or camera.focal_length_mm,
            resolution=c.resolution or camera.resolution)


# --------------------------------------------------------------------------- the whole build
@dataclass(frozen=True)
class RenderWorkerConfig:
    """How a persistent render worker runs (not what it renders: never hashed)."""

    recycle_every: int = setting(50, lo=1, hi=1_000_000, hash=False,
                                 doc="start a fresh Blender process after this many objects")
    memory_limit_mb: int = setting(4000, lo=100, hi=10_000_000, hash=False,
                                   doc="... or when the process grew past this")
    timeout_s: float = setting(600.0, lo=1.0, hi=1e6, hash=False,
                               doc="per object; the process is killed and replaced after it")
    threads: int = setting(0, lo=0, hi=4096, hash=False, doc="Cycles threads, 0: every core")


#: The environment variable that chooses `BuildConfig.geometry_threads`' default: a property
#: of the machine (as OMP_NUM_THREADS is), so a cluster's set-up can fix it for every build.
GEOMETRY_THREADS_ENV = "SHAPEGEN_GEOMETRY_THREADS"


def geometry_threads_default() -> int:
    """SHAPEGEN_GEOMETRY_THREADS where set (an integer >= 1), else 0 (the executor's share of
    the cores); a value that is not is a ConfigError naming the variable, raised when the
    config is made, so a bad setting fails once, before any object."""
    env = os.environ.get(GEOMETRY_THREADS_ENV, "").strip()
    if not env:
        return 0
    try:
        n = int(env)
    except ValueError:
        raise ConfigError(f"{GEOMETRY_THREADS_ENV}={env!r} is not an integer") from None
    if n < 1:
        raise ConfigError(f"{GEOMETRY_THREADS_ENV}={env!r} must be >= 1")
    return n


@dataclass(frozen=True)
class BuildConfig:
    """Everything `shapegen build` needs beside the source tree."""

    seed: int = setting(0, lo=0, hi=2**63 - 1,
                        doc="seed of the build's random draws (poses, lights, samples)")
    geometry: GeometryConfig = field(default_factory=GeometryConfig, metadata={"hash": True})
    camera: CameraConfig = field(default_factory=CameraConfig, metadata={"hash": True})
    poses: PoseConfig = field(default_factory=PoseConfig, metadata={"hash": True})
    shard_size: int = setting(128, lo=1, hi=1_000_000, hash=False, doc="objects per shard")
    workers: int = setting(0, lo=0, hi=4096, hash=False,
                           doc="worker processes (0: one per core)")
    device: str = setting("auto", choices=("auto", "cpu", "gpu"), hash=False,
                          doc="render device")
    geometry_threads: int = setting(default_factory=geometry_threads_default, lo=0, hi=4096,
                                    hash=False, stored=False,
                                    doc="threads of each geometry process's distance queries (0: "
                                        "the executor's share of the cores; the outputs are the "
                                        "same for any number)")
    render_worker: RenderWorkerConfig = field(default_factory=RenderWorkerConfig,
                                              metadata={"hash": False})


# --------------------------------------------------------------------------- profiles
#: ``--profile paper``: every choice of the original project at once, over whatever the scene
#: presets and flags say (they keep our corrections). The values a scene gets:
#: - light_jitter "original": one type drawn per view and applied to both lamps, both on, the
#:   point strength range for both (Rendering/ShapeNet/generate.py, render_utils.py);
#: - adaptive sampling off, so every pixel takes the scene's samples (25 on ShapeNet, 20 on
#:   ABC: both JSONs' render_samples, which the presets already hold);
#: - the denoiser as near as Cycles 5 has the original's: 2.79's feature-guided NLM denoiser
#:   (use_denoising, radius 5) is gone; OIDN guided by the same features (albedo and normal),
#:   at its full quality (HIGH) with the accurate prefilter (Blender's own defaults) is the
#:   nearest, where our presets choose FAST for speed; the radius has no counterpart;
#: - 2 bounces of every kind and no light tree (2.79 had none), smooth shading with 30-degree
#:   sharp edges, as the presets;
#: and the build gets the original's 3-DOF object rotation (``--pose-mode original``). Photo
#: backgrounds must be the SUN397 scenes (``--backgrounds``), checked by the build.
PROFILES = ("paper",)
PAPER_SCENE = {
    "light_jitter": "original",
    "cycles.adaptive_threshold": 0.0,
    "cycles.adaptive_min_samples": 0,
    "cycles.denoise": True,
    "cycles.denoiser_quality": "HIGH",
    "cycles.denoise_prefilter": "ACCURATE",
    "cycles.denoise_guides": "RGB_ALBEDO_NORMAL",
    "cycles.max_bounces": 2,
    "cycles.diffuse_bounces": 2,
    "cycles.glossy_bounces": 2,
    "cycles.transmission_bounces": 2,
    "cycles.transparent_max_bounces": 2,
    "cycles.light_tree": False,
    "shading": "smooth",
    "smooth_angle": 30.0,
}
PAPER_BUILD = {"poses.rotation": "original"}


def _check_profile(profile: str | None) -> None:
    if profile is not None and profile not in PROFILES:
        raise ConfigError(f"--profile {profile!r}: expected one of {', '.join(PROFILES)}")


def profile_scene(scene: SceneConfig, profile: str | None) -> SceneConfig:
    """The scene under ``profile`` (None: unchanged). ``paper`` sets every value in
    ``PAPER_SCENE`` whatever the preset or TOML said; the lights, materials, backgrounds,
    samples and camera stay the scene's (the presets hold the original JSONs' values)."""
    _check_profile(profile)
    if profile is None:
        return scene
    return replace_checked(scene, f"--profile {profile}", **PAPER_SCENE)


def profile_pose_mode(profile: str | None, pose_mode: str | None) -> str:
    """The 3-DOF rotation (``--pose-mode``) under ``profile``: the profile's when the flag is
    not given (None), the flag's when it agrees; a flag that contradicts the profile is a
    ConfigError naming both (a profile that silently lost a choice would not reproduce)."""
    _check_profile(profile)
    if profile is None:
        return pose_mode or "uniform"
    want = PAPER_BUILD["poses.rotation"]
    if pose_mode not in (None, want):
        raise ConfigError(f"--pose-mode {pose_mode} contradicts --profile {profile} (which "
                          f"sets --pose-mode {want}); drop one of them")
    return want


# --------------------------------------------------------------------------- report
#: ReportOptions.objects, the object pages by default, from benchmarks/report.py's costs: a page is
#: about 40 CPU ms and 170 kB at 6 views of 128 px in two scenes, about 100 CPU ms and 330 kB at
#: the paper's 25 views; the overview's pass over every object is about 0.7 CPU ms each (12 CPU
#: minutes at 1M objects). 5,000 pages at 25 views are then 8 CPU minutes and 1.7 GB, so a
#: 1M-object report stays under 10 minutes on 8 cores (about 2.5) and its pages under 2 GB; twice
#: as many pages would pass 2 GB at 25 views.
@dataclass(frozen=True)
class ReportOptions:
    """What a report shows (the command line's options are made from these fields)."""

    tile: int = setting(96, lo=8, doc="Pixels per image in the view sheets.")
    mesh_faces: int = setting(10_000, lo=1, doc="Faces per mesh in the 3D view (decimated "
                                                "for display only).")
    points: int = setting(4000, lo=0, doc="Surface points in the 3D view.")
    page_size: int = setting(200, lo=1, doc="Objects per listing page.")
    source: bool = setting(True, doc="Show the source meshes in the 3D view.")
    objects: int = setting(5000, lo=0, doc=(
        "Object pages: a sample stratified by category, split and failure (0: every object). "
        "Counts, histograms and failures cover every object whatever it is."))


# --------------------------------------------------------------------------- build options
#: `shapegen build`'s options that set a BuildConfig value: option name -> field path. The
#: command line's options are made from these fields (type, choices, default, the field's
#: doc as help), so each default is written once, in the dataclass.
BUILD_OPTIONS = {
    "dof": "poses.dof", "pose_mode": "poses.rotation", "views": "poses.views",
    "resolution": "camera.resolution", "sdf_points": "geometry.sdf_points",
    "surface_points": "geometry.surface_points", "iou_points": "geometry.iou_points",
    "grid_resolution": "geometry.grid_resolution", "sdf_layout": "geometry.sdf_layout",
    "watertight_offset": "geometry.offset", "shard_size": "shard_size", "workers": "workers",
    "seed": "seed", "device": "device",
}


def setting_field(cls: type, path: str) -> tuple[dataclasses.Field, Any]:
    """The dataclass field at ``path`` ('geometry.offset': nested with dots) of config class
    ``cls`` -> (the field, its type hint); KeyError for a path that names no field."""
    head, _, rest = path.partition(".")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hint = typing.get_type_hints(cls)[head]
    if rest:
        return setting_field(hint, rest)
    return fields[head], hint


def setting_default(f: dataclasses.Field) -> Any:
    """A field's default value (its factory's, where it has one)."""
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory()


def profile_build(cfg: BuildConfig, profile: str | None) -> BuildConfig:
    """The build config under ``profile`` (None: unchanged): ``paper`` sets every value in
    ``PAPER_BUILD`` whatever ``cfg`` says, as `profile_scene` does for a scene."""
    _check_profile(profile)
    if profile is None:
        return cfg
    return replace_checked(cfg, f"--profile {profile}", **PAPER_BUILD)


def build_config(profile: str | None = None, **options: Any) -> BuildConfig:
    """A BuildConfig from `shapegen build`'s option names (``views=2``,
    ``watertight_offset=0.005``: the keys of BUILD_OPTIONS; the others keep the dataclass
    defaults), each validated as a preset value is (ConfigError names the key and value),
    under ``profile`` (`profile_build`). An option that contradicts the profile is a
    ConfigError naming both (a profile that silently lost a choice would not reproduce)."""
    _check_profile(profile)
    unknown = sorted(set(options) - set(BUILD_OPTIONS))
    if unknown:
        raise ConfigError(f"unknown build option '{unknown[0]}' "
                          f"(known: {', '.join(sorted(BUILD_OPTIONS))})")
    wants = PAPER_BUILD if profile is not None else {}
    for name, value in options.items():
        want = wants.get(BUILD_OPTIONS[name], value)
        if value != want:
            flag = f"--{name.replace('_', '-')}"
            raise ConfigError(f"{flag} {value} contradicts --profile {profile} (which sets "
                              f"{flag} {want}); drop one of them")
    cfg = replace_checked(BuildConfig(), "command line",
                          **{BUILD_OPTIONS[k]: v for k, v in options.items()})
    return profile_build(cfg, profile)


# --------------------------------------------------------------------------- hashing
def to_dict(obj: Any) -> Any:
    """Plain JSON-able form of a config dataclass (tuples become lists), as the index stores
    it: fields marked ``stored=False`` (the machine's, e.g. the geometry thread count) are
    left out, so the same data built on two machines has the same index."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)
                if f.metadata.get("stored", True)}
    if isinstance(obj, (tuple, list)):
        return [to_dict(v) for v in obj]
    return obj


def _hash_view(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        unused = obj.unused_fields() if hasattr(obj, "unused_fields") else set()
        return {f.name: _hash_view(getattr(obj, f.name)) for f in dataclasses.fields(obj)
                if f.metadata.get("hash", True) and f.name not in unused}
    if isinstance(obj, (tuple, list)):
        return [_hash_view(v) for v in obj]
    if isinstance(obj, float) and obj.is_integer():
        return int(obj)  # 2.2 vs 2.20 vs 400 vs 400.0 hash the same
    return obj


def stable_hash(*parts: Any) -> str:
    """A 16-hex-digit hash of config dataclasses and plain values, stable across machines.

    Fields marked ``hash=False`` are left out, so the hash changes exactly when a value that
    affects the output changes.
    """
    blob = json.dumps([_hash_view(p) for p in parts], sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def geometry_key(cfg: BuildConfig) -> str:
    """Hash of what the geometry stage's output depends on (besides the source bytes)."""
    return stable_hash("geometry", CODE_VERSIONS["geometry"], cfg.seed, cfg.geometry)


def render_key(cfg: BuildConfig, scene: SceneConfig) -> str:
    """Hash of what a render set depends on (besides the source bytes and backgrounds)."""
    return stable_hash("render", CODE_VERSIONS["render"], cfg.seed, cfg.camera, cfg.poses,
                       scene)


# --------------------------------------------------------------------------- validation
def _check_value(where: str, key: str, value: Any, tp: Any, meta: dict) -> Any:
    """Coerce ``value`` to the field type ``tp`` and check range/choices; ConfigError if not."""

    def bad(why: str) -> ConfigError:
        return ConfigError(f"{where}: key '{key}' = {value!r}: {why}")

    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise bad("expected a list")
        if len(args) == 2 and args[1] is Ellipsis:
            items = [_check_value(where, key, v, args[0], meta) for v in value]
            if not items:
                raise bad("expected a non-empty list")
            return tuple(items)
        if len(value) != len(args):
            raise bad(f"expected a list of {len(args)} values")
        items = tuple(_check_value(where, key, v, a, meta) for v, a in zip(value, args))
        if (len(items) == 2 and all(isinstance(i, (int, float)) for i in items)
                and key.endswith("_range") and items[0] > items[1]):
            raise bad("a range's low end is above its high end")
        return items
    if tp is bool:
        if not isinstance(value, bool):
            raise bad("expected true or false")
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad("expected a whole number")
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad("expected a number")
        value = float(value)
    elif tp is str:
        if not isinstance(value, str):
            raise bad("expected a string")
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise bad(f"expected one of {', '.join(map(str, choices))}")
    lo, hi = meta.get("lo"), meta.get("hi")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if value != value or (lo is not None and value < lo) or (hi is not None and value > hi):
            raise bad(f"out of range [{lo}, {hi}]")
    return value


def from_dict(cls: type, data: dict, where: str, prefix: str = "") -> Any:
    """Build dataclass ``cls`` from a dict, validating every key; unknown keys are errors."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: '{prefix.rstrip('.') or 'top level'}' must be a table")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown key '{prefix}{unknown[0]}' "
                          f"(known: {', '.join(sorted(fields))})")
    kwargs = {}
    for name, value in data.items():
        tp = hints[name]
        if dataclasses.is_dataclass(tp):
            kwargs[name] = from_dict(tp, value, where, f"{prefix}{name}.")
        else:
            kwargs[name] = _check_value(where, prefix + name, value, tp,
                                        dict(fields[name].metadata))
    return cls(**kwargs)


def replace(obj: Any, **changes: Any) -> Any:
    """dataclasses.replace with nested 'a.b' keys: replace(cfg, **{'geometry.offset': 0.01})."""
    direct: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    for k, v in changes.items():
        head, _, rest = k.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = v
        else:
            direct[head] = v
    for head, sub in nested.items():
        direct[head] = replace(getattr(obj, head), **sub)
    return dataclasses.replace(obj, **direct)


def replace_checked(obj: Any, where: str, **changes: Any) -> Any:
    """`replace` that validates (and coerces: 2 -> 2.0) each changed value as a preset value
    is validated (type, range, choices), without a round trip through a dict; ConfigError
    names ``where``, the key and the value."""
    return replace(obj, **{k: _checked(obj, where, k, v) for k, v in changes.items()})


def _checked(obj: Any, where: str, key: str, value: Any, prefix: str = "") -> Any:
    hints = typing.get_type_hints(type(obj))
    fields = {f.name: f for f in dataclasses.fields(obj)}
    head, _, rest = key.partition(".")
    if head not in fields:
        raise ConfigError(f"{where}: unknown key '{prefix}{head}' "
                          f"(known: {', '.join(sorted(fields))})")
    if rest:
        return _checked(getattr(obj, head), where, rest, value, f"{prefix}{head}.")
    if dataclasses.is_dataclass(hints[head]):
        if not isinstance(value, hints[head]):
            raise ConfigError(f"{where}: key '{prefix}{head}' must be a "
                              f"{hints[head].__name__}")
        for f in dataclasses.fields(value):  # every value of it, as a preset's would be
            _checked(value, where, f.name, getattr(value, f.name), f"{prefix}{head}.")
        return value
    return _check_value(where, prefix + head, value, hints[head], dict(fields[head].metadata))


# --------------------------------------------------------------------------- split presets
@dataclass(frozen=True)
class SubsetFractions:
    train: float = setting(0.7, lo=0.0, hi=1.0)
    val: float = setting(0.1, lo=0.0, hi=1.0)
    test: float = setting(0.2, lo=0.0, hi=1.0)


@dataclass(frozen=True)
class SubsetCounts:
    train: int = setting(0, lo=0, hi=10**9)
    val: int = setting(0, lo=0, hi=10**9)
    test: int = setting(0, lo=0, hi=10**9)


@dataclass(frozen=True)
class SplitPreset:
    """A split preset, as in ``splits/*.toml`` (see `splits.py` for how it assigns models).

    kind "categories": ``seen`` categories split per category by ``fractions``, ``unseen``
    ones all to test; kind "counts": every model pooled and cut by ``counts``.
    """

    name: str = setting("custom")
    kind: str = setting("categories", choices=("categories", "counts"))
    source: str = setting("shapenet", choices=("shapenet", "abc", "folder", "objaverse"),
                          doc="the source layout the preset is meant for")
    fractions: SubsetFractions = field(default_factory=SubsetFractions)
    counts: SubsetCounts = field(default_factory=SubsetCounts)
    seen: tuple[str, ...] = setting(())
    unseen: tuple[str, ...] = setting(())


def _shipped_presets(kind: str) -> Path:
    """``shapegen_data/presets/<kind>``: in a checkout (and an editable install) a link to the
    top-level folder (``splits/``, ``blender_scenes/``), the one copy; a wheel or sdist holds
    the linked files themselves (setuptools follows the link when it collects package data)."""
    return Path(__file__).resolve().parent / "presets" / kind


def splits_dir() -> Path:
    """Folder of the shipped split presets (``splits/`` of the checkout)."""
    return _shipped_presets("splits")


def split_preset_names() -> list[str]:
    return sorted(p.stem for p in splits_dir().glob("*.toml"))


def load_split_preset(name_or_path: str | os.PathLike) -> SplitPreset:
    """A split preset from its name (``shapenet-13-42``, ``abc-30k``) or a TOML file of the
    same form. ConfigError names the file, key and value for anything that does not
    validate (fractions must add up to 1; a category cannot be both seen and unseen)."""
    path = _preset_path(name_or_path, splits_dir(), "split preset", split_preset_names)
    data = _read_toml(path, "split preset")
    data.setdefault("name", path.stem)
    preset = from_dict(SplitPreset, data, str(path))
    if preset.kind == "categories":
        f = preset.fractions
        if abs(f.train + f.val + f.test - 1.0) > 1e-9:
            raise ConfigError(f"{path}: key 'fractions' = {to_dict(f)}: must add up to 1")
        if not preset.seen:
            raise ConfigError(f"{path}: key 'seen': a categories preset needs seen categories")
        both = sorted(set(preset.seen) & set(preset.unseen))
        if both:
            raise ConfigError(f"{path}: key 'unseen': {both[0]} is also in 'seen'")
    elif sum(dataclasses.astuple(preset.counts)) == 0:
        raise ConfigError(f"{path}: key 'counts': a counts preset needs counts above 0")
    return preset


def _preset_path(name_or_path: str | os.PathLike, folder: Path, what: str, names) -> Path:
    s = str(name_or_path)
    path = Path(s)
    if not (s.endswith(".toml") or os.sep in s or path.exists()):
        path = folder / f"{s}.toml"
        if not path.is_file():
            raise ConfigError(f"{s}: no such {what} (presets: {', '.join(names())}; or give "
                              f"a path to a .toml file)")
    if not path.is_file():
        raise ConfigError(f"{path}: {what} file not found")
    return path


def _read_toml(path: Path, what: str) -> dict:
    try:
        return tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"{path}: cannot read {what} file: {e}") from e


# --------------------------------------------------------------------------- scene presets
def scenes_dir() -> Path:
    """Folder of the shipped scene presets (``blender_scenes/`` of the checkout)."""
    env = os.environ.get("SHAPEGEN_SCENES_DIR")
    if env:
        return Path(env)
    return _shipped_presets("scenes")


def preset_names() -> list[str]:
    return sorted(p.stem for p in scenes_dir().glob("*.toml"))


def load_scene(name_or_path: str | os.PathLike) -> SceneConfig:
    """A scene from a preset name (``basic``, ``lrbg``) or a TOML file of the same form.

    Raises ConfigError naming the file, key and value for anything that does not validate.
    """
    path = _preset_path(name_or_path, scenes_dir(), "scene preset", preset_names)
    data = _read_toml(path, "scene")
    data.setdefault("name", path.stem)
    return from_dict(SceneConfig, data, str(path))


def scene_to_toml(scene: SceneConfig) -> str:
    return tomli_w.dumps(to_dict(scene))


__all__ = ["ReportOptions", 
    "CODE_VERSIONS", "CameraConfig", "PoseConfig", "GeometryConfig", "MaterialConfig",
    "LightConfig", "SceneCameraConfig", "BackgroundConfig", "CyclesConfig", "SceneConfig",
    "RenderWorkerConfig", "BuildConfig", "stable_hash", "geometry_key", "render_key",
    "to_dict", "from_dict", "replace", "replace_checked",
    "load_scene", "scene_to_toml", "scenes_dir", "preset_names", "SplitPreset",
    "SubsetFractions", "SubsetCounts", "load_split_preset", "splits_dir",
    "split_preset_names", "PROFILES", "PAPER_SCENE", "PAPER_BUILD", "profile_scene",
    "profile_pose_mode", "profile_build", "BUILD_OPTIONS", "build_config", "setting",
    "setting_field", "setting_default", "GEOMETRY_THREADS_ENV", "geometry_threads_default",
]

