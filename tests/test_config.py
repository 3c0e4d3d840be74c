from pathlib import Path

import pytest

from conftest import REFERENCE  # shared/reference beside the checkout
from shapegen_data import config as c
from shapegen_data.errors import ConfigError


def test_paper_defaults():
    cfg = c.BuildConfig()
    assert cfg.camera.distance == 2.75          # the original's 2.2 to an object of side 0.8
    assert cfg.camera.focal_length_mm == 50.0 and cfg.camera.sensor_mm == 32.0
    assert cfg.camera.resolution == 256
    assert cfg.poses.views == 25 and cfg.poses.dof == 3
    assert cfg.poses.elevation_range == (-50.0, 50.0)
    assert cfg.poses.azimuth_range == (0.0, 360.0)
    assert cfg.geometry.offset == 0.003 and cfg.geometry.sdf_points == 100_000


def test_presets_load_and_follow_reference():
    basic, lrbg = c.load_scene("basic"), c.load_scene("lrbg")
    assert basic.name == "basic" and basic.material.mode == "lambertian"
    assert basic.background.mode == "color" and basic.background.color == (1.0, 1.0, 1.0)
    assert basic.lights.types == ("AREA",)
    assert lrbg.material.mode == "original"
    assert lrbg.material.specular_ior_level_range == (0.6, 0.9)
    assert lrbg.material.roughness_range == (0.1, 0.25)
    assert lrbg.lights.temperature_range == (5000.0, 7000.0)
    assert set(lrbg.lights.types) == {"AREA", "POINT"}
    assert lrbg.background.mode == "photos"
    assert lrbg.cycles.samples == 25 and lrbg.cycles.max_bounces == 2


@pytest.mark.parametrize("body, key", [
    ('[lights]\nbogus = 1\n', "lights.bogus"),
    ('[material]\nroughness_range = [0.5, 2.0]\n', "material.roughness_range"),
    ('[cycles]\nsamples = 0\n', "cycles.samples"),
    ('[background]\nmode = "sky"\n', "background.mode"),
    ('[cycles]\ndenoise = "yes"\n', "cycles.denoise"),
    ('[material]\nroughness_range = [0.3, 0.1]\n', "material.roughness_range"),
])
def test_invalid_scene_names_file_key_value(tmp_path: Path, body, key):
    p = tmp_path / "mine.toml"
    p.write_text(body)
    with pytest.raises(ConfigError) as e:
        c.load_scene(p)
    msg = str(e.value)
    assert str(p) in msg and key in msg


def test_unreadable_scene_and_unknown_preset(tmp_path: Path):
    p = tmp_path / "broken.toml"
    p.write_text("[cycles\nsamples = 3")
    with pytest.raises(ConfigError, match="broken.toml"):
        c.load_scene(p)
    with pytest.raises(ConfigError, match="no such scene preset"):
        c.load_scene("nonexistent")


def test_user_copy_of_preset_round_trips(tmp_path: Path):
    lrbg = c.load_scene("lrbg")
    p = tmp_path / "my_light.toml"
    p.write_text(c.scene_to_toml(c.replace(lrbg, **{"lights.area_strength_range": (10.0, 20.0)})))
    mine = c.load_scene(p)
    assert mine.lights.area_strength_range == (10.0, 20.0)
    assert mine.material == lrbg.material


def test_hash_changes_exactly_with_output_affecting_values():
    cfg = c.BuildConfig()
    scene = c.load_scene("lrbg")
    base_g, base_r = c.geometry_key(cfg), c.render_key(cfg, scene)
    # Not affecting output: names, workers, devices, shard size.
    assert c.render_key(cfg, c.replace(scene, name="other", description="x")) == base_r
    assert c.geometry_key(c.replace(cfg, workers=7, device="cpu", shard_size=3)) == base_g
    assert c.stable_hash(c.replace(cfg.camera, distance=2.750)) == c.stable_hash(cfg.camera)
    # Affecting output.
    assert c.geometry_key(c.replace(cfg, **{"geometry.offset": 0.004})) != base_g
    assert c.geometry_key(c.replace(cfg, seed=1)) != base_g
    assert c.render_key(cfg, c.replace(scene, **{"cycles.samples": 26})) != base_r
    assert c.render_key(c.replace(cfg, **{"poses.dof": 2}), scene) != base_r
    # Geometry does not depend on render settings and vice versa.
    assert c.geometry_key(c.replace(cfg, **{"camera.resolution": 64})) == base_g
    assert c.render_key(c.replace(cfg, **{"geometry.sdf_points": 5}), scene) == base_r


def test_values_a_scene_never_uses_leave_its_hash_alone():
    basic = c.load_scene("basic")  # area light only, flat background, Lambertian
    h = c.stable_hash(basic)
    assert c.stable_hash(c.replace(basic, **{"lights.point_strength_range": (1.0, 2.0)})) == h
    assert c.stable_hash(c.replace(basic, **{"background.directory": "/photos"})) == h
    assert c.stable_hash(c.replace(basic, **{"material.roughness_range": (0.2, 0.3)})) == h
    assert c.stable_hash(c.replace(basic, **{"lights.area_strength_range": (1.0, 2.0)})) != h
    assert c.stable_hash(c.replace(basic, **{"material.color": (0.5, 0.5, 0.5)})) != h
    lrbg = c.load_scene("lrbg")
    h = c.stable_hash(lrbg)
    assert c.stable_hash(c.replace(lrbg, **{"lights.point_strength_range": (1.0, 2.0)})) != h
    assert c.stable_hash(c.replace(lrbg, **{"material.color": (0.1, 0.1, 0.1)})) == h
    assert c.stable_hash(c.replace(lrbg, **{"background.color": (0.0, 0.0, 0.0)})) == h
    # adaptive sampling: its minimum counts only where adaptive sampling is on and the
    # minimum is set (0 is Cycles' own choice, as before the field existed)
    assert lrbg.cycles.adaptive_threshold > 0 and lrbg.cycles.adaptive_min_samples > 0
    assert c.stable_hash(c.replace(lrbg, **{"cycles.adaptive_min_samples": 8})) != h
    off = c.replace(lrbg, **{"cycles.adaptive_threshold": 0.0})
    assert off.cycles.unused_fields() == {"adaptive_min_samples"}
    assert c.stable_hash(c.replace(off, **{"cycles.adaptive_min_samples": 8})) == \
        c.stable_hash(off)
    auto = c.replace(lrbg, **{"cycles.adaptive_min_samples": 0})
    assert "adaptive_min_samples" not in c._hash_view(auto)["cycles"]


def test_replace_checked_validates_values_and_nested_configs():
    from shapegen_data.config import BuildConfig, RenderWorkerConfig, replace_checked
    cfg = replace_checked(BuildConfig(), "cli", **{"camera.resolution": 64, "seed": 3})
    assert cfg.camera.resolution == 64 and cfg.seed == 3
    with pytest.raises(ConfigError, match="camera.resolution"):
        replace_checked(BuildConfig(), "cli", **{"camera.resolution": 2})
    with pytest.raises(ConfigError, match="render_worker.threads"):
        replace_checked(BuildConfig(), "cli", render_worker=RenderWorkerConfig(threads=-1))
    with pytest.raises(ConfigError, match="unknown key 'camera.colour'"):
        replace_checked(BuildConfig(), "cli", **{"camera.colour": 1})


# --------------------------------------------------------------------------- --profile paper


@pytest.mark.parametrize("name,json_name", [
    ("basic", "shapenet_rendering_parameters.json"),
    ("lrbg", "shapenet_rendering_parameters.json"),
    ("abc-basic", "abc_rendering_parameters.json"),
    ("abc-lrbg", "abc_rendering_parameters.json")])
def test_paper_profile_resolves_to_the_originals_choices(name, json_name):
    """Every value the paper profile owns equals the original's: written out here from the
    original's JSON and scripts, not from the profile's table."""
    import json
    if not (REFERENCE / json_name).is_file():
        pytest.skip("reference JSONs not found")
    rp = json.loads((REFERENCE / json_name).read_text())["render_parameters"]
    preset = c.load_scene(name)
    got = c.profile_scene(preset, "paper")
    bounces = rp["max_bounces"]
    want = c.replace(preset, light_jitter="original", shading="smooth", smooth_angle=30.0,
                     cycles=c.CyclesConfig(
                         samples=rp["render_samples"],            # fixed: no adaptive stop
                         adaptive_threshold=0.0,
                         max_bounces=bounces, diffuse_bounces=bounces,
                         glossy_bounces=rp["glossy_bounces"],
                         transmission_bounces=rp["transmission_bounces"],
                         transparent_max_bounces=rp["transparent_max_bounces"],
                         denoise=rp["use_denoising"],
                         # 2.79's feature-guided denoiser -> OIDN on the same features at
                         # full quality
                         denoiser_quality="HIGH", denoise_prefilter="ACCURATE",
                         denoise_guides="RGB_ALBEDO_NORMAL", light_tree=False,
                         crop_to_object=preset.cycles.crop_to_object))
    assert got == want
    assert c.stable_hash(got) == c.stable_hash(want)
    assert got.cycles.samples == (25 if json_name.startswith("shapenet") else 20)
    # the presets alone keep our corrections: the profile is what changes them
    assert c.stable_hash(preset) != c.stable_hash(got)
    assert preset.light_jitter == "corrected" and preset.cycles.adaptive_threshold > 0
    build = c.replace(c.BuildConfig(), **{"poses.rotation": c.profile_pose_mode("paper", None)})
    assert build.poses.rotation == "original"
    assert c.render_key(build, got) != c.render_key(c.BuildConfig(), got)


def test_paper_profile_and_explicit_flags():
    """--pose-mode beside --profile paper: the same value is fine, the other one an error
    naming both; without the profile the flag (or uniform) stands. The scene's lights,
    materials and camera are not the profile's: a user's TOML keeps them."""
    assert c.profile_pose_mode(None, None) == "uniform"
    assert c.profile_pose_mode(None, "original") == "original"
    assert c.profile_pose_mode("paper", None) == "original"
    assert c.profile_pose_mode("paper", "original") == "original"
    with pytest.raises(ConfigError, match="--pose-mode uniform.*--profile paper"):
        c.profile_pose_mode("paper", "uniform")
    with pytest.raises(ConfigError, match="--profile 'dusk'"):
        c.profile_scene(c.load_scene("basic"), "dusk")
    mine = c.replace(c.load_scene("lrbg"), **{"lights.area_strength_range": (10.0, 20.0),
                                               "cycles.samples": 64})
    got = c.profile_scene(mine, "paper")
    assert got.lights == mine.lights and got.cycles.samples == 64
    assert c.profile_scene(mine, None) is mine


# --------------------------------------------------------------------------- build options
def test_build_config_sets_the_named_options_and_leaves_the_rest_at_the_defaults():
    """`build_config` takes the command line's option names; each lands on its field (the
    watertight offset on geometry.offset, like its siblings), validated as a preset value;
    every other field keeps the dataclass default (the one place defaults are written)."""
    cfg = c.build_config(views=2, watertight_offset=0.005, sdf_layout="sdfnet-code", dof=2,
                         shard_size=4)
    assert (cfg.poses.views, cfg.geometry.offset, cfg.geometry.sdf_layout, cfg.poses.dof,
            cfg.shard_size) == (2, 0.005, "sdfnet-code", 2, 4)
    base = c.BuildConfig()
    back = c.replace(cfg, **{"poses.views": base.poses.views, "poses.dof": base.poses.dof,
                             "geometry.offset": base.geometry.offset, "shard_size": 128,
                             "geometry.sdf_layout": base.geometry.sdf_layout})
    assert back == base
    assert c.build_config() == base
    with pytest.raises(ConfigError, match=r"geometry\.offset.*out of range"):
        c.build_config(watertight_offset=1.0)
    with pytest.raises(ConfigError, match="unknown build option 'offset'"):
        c.build_config(offset=0.01)


def test_build_config_under_the_paper_profile():
    """The profile's build values are set; an option that contradicts one is an error naming
    both, the same value is fine."""
    assert c.build_config("paper").poses.rotation == "original"
    assert c.build_config("paper", pose_mode="original", views=3).poses.views == 3
    with pytest.raises(ConfigError, match="--pose-mode uniform contradicts --profile paper"):
        c.build_config("paper", pose_mode="uniform")
    assert c.profile_build(c.BuildConfig(), "paper") == c.build_config("paper")
    assert c.profile_build(c.BuildConfig(), None) == c.BuildConfig()


def test_geometry_threads_default_comes_from_the_environment_and_stays_out_of_the_index(
        monkeypatch):
    """SHAPEGEN_GEOMETRY_THREADS only chooses the field's default (0: the executor's share of
    the cores); the value is the machine's, so neither the index's config nor the hash
    holds it, and a config read back from an index takes this machine's default."""
    monkeypatch.delenv(c.GEOMETRY_THREADS_ENV, raising=False)
    assert c.BuildConfig().geometry_threads == 0
    monkeypatch.setenv(c.GEOMETRY_THREADS_ENV, "3")
    cfg = c.BuildConfig()
    assert cfg.geometry_threads == 3
    assert c.replace(cfg, geometry_threads=1).geometry_threads == 1
    assert "geometry_threads" not in c.to_dict(cfg)
    assert c.stable_hash(cfg) == c.stable_hash(c.replace(cfg, geometry_threads=1))
    assert c.from_dict(c.BuildConfig, c.to_dict(cfg), "index").geometry_threads == 3
    for bad in ("0", "zero"):
        monkeypatch.setenv(c.GEOMETRY_THREADS_ENV, bad)
        with pytest.raises(ConfigError, match=f"SHAPEGEN_GEOMETRY_THREADS='{bad}'"):
            c.BuildConfig()
