"""Render stage, LRBg condition, 3-DOF: photo backgrounds, own textures, jittered lights and
materials. One worker process serves the module."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from shapegen_data import camera as C
from shapegen_data.config import CameraConfig, PoseConfig, load_scene, replace
from shapegen_data.geometry.normalize import load_normalized
from shapegen_data.geometry.sdf import unsigned_distance
from shapegen_data.render import RenderJob, RenderWorker
from shapegen_data.render.backgrounds import PhotoCache, list_photos
from shapegen_data.render.plan import draw_light, draw_lights_original
from shapegen_data.render.post import composite

from conftest import FIXTURES as FIX, SHAPENET, fixture_path  # noqa: E402
SOFA = SHAPENET / "04256520/756f665c27b349f705d26c901a1a5fe2/models/model_normalized.obj"
TABLE = SHAPENET / "04379243/120a3539deb2490aed22a3276032af87/models/model_normalized.obj"
PHOTOS = list_photos(FIX / "backgrounds")
RES, VIEWS = 64, 4
CAM = CameraConfig(resolution=RES)
SCENE = replace(load_scene("lrbg"), **{"cycles.samples": 4, "albedo": True})


pytestmark = pytest.mark.slow  # renders with Cycles or builds datasets

def job_for(path: Path, uid: str, root: Path = SHAPENET, seed: int = 0):
    mesh, center, scale = load_normalized(fixture_path(path))
    return RenderJob(uid, str(path), str(root), tuple(center), scale, seed), mesh


@pytest.fixture(scope="module")
def worker(tmp_path_factory):
    fixture_path(FIX / "backgrounds")  # PHOTOS lists it
    w = RenderWorker(SCENE, CAM, PoseConfig(dof=3, views=VIEWS), device="cpu",
                     backgrounds=PHOTOS, timeout_s=120,
                     log_path=tmp_path_factory.mktemp("lrbg") / "blender.log")
    yield w
    w.close()


@pytest.fixture(scope="module")
def sofa(worker):
    job, mesh = job_for(SOFA, "sofa")
    return worker.render(job), mesh


def test_3dof_depth_back_projects_onto_the_rotated_mesh(sofa):
    r, mesh = sofa
    assert not np.allclose(r["object_rotation"], np.eye(3), atol=0.1)
    for v in range(VIEWS):
        assert r["mask"][v].sum() > 50
        pts = C.back_project(r["depth"][v], r["K"].astype(float),
                             r["world_to_camera"][v].astype(float))
        assert unsigned_distance(mesh.vertices, mesh.faces, pts).max() < 0.01


def test_3dof_poses_cover_rotations_2dof_poses_do_not():
    """2-DOF cameras keep the object's +y up in the image and elevation within [-50, 50];
    3-DOF ones (rotation first) see the object from every side and upside down."""
    def up_and_elevation(poses):
        ups, elev = [], []
        for i in range(40):
            w2c = C.sample_views(0, f"o{i}", poses, CAM).world_to_camera
            ups.append(-w2c[:, 1, 1])                          # image-up . object +y
            centre = np.linalg.inv(w2c)[:, :3, 3] / CAM.distance
            elev.append(np.degrees(np.arcsin(np.clip(centre[:, 1], -1, 1))))
        return np.concatenate(ups), np.concatenate(elev)
    up2, el2 = up_and_elevation(PoseConfig(dof=2, views=10))
    up3, el3 = up_and_elevation(PoseConfig(dof=3, views=10))
    assert (up2 >= 0).all() and (np.abs(el2) <= 50 + 1e-6).all()
    assert (up3 < -0.5).any() and (np.abs(el3) > 70).any()


def test_lrbg_backgrounds_come_from_the_photos(sofa):
    r, _ = sofa
    photos = PhotoCache(PHOTOS)
    crops = r["attrs"]["backgrounds"]
    assert r["attrs"]["background_photos"] == [PHOTOS[c["photo"]].name for c in crops]
    for v in range(VIEWS):
        expected = composite(np.zeros((RES, RES, 4), np.float32),
                             photos.crop(crops[v]["photo"], tuple(crops[v]["box"]), RES))
        far = ~ndimage.binary_dilation(r["mask"][v], iterations=2)
        diff = np.abs(r["rgb"][v][far].astype(int) - expected[far])
        assert diff.max() <= 1
        assert expected[far].std() > 5                         # a photo, not a flat colour


def test_greyscale_photos_become_rgb():
    fixture_path(FIX / "backgrounds")  # PHOTOS lists it
    grey = [i for i, p in enumerate(PHOTOS) if Image.open(p).mode == "L"]
    assert grey
    crop = PhotoCache(PHOTOS).crop(grey[0], (0, 0, 100, 100), 16)
    assert crop.shape == (16, 16, 3)
    assert np.allclose(crop[..., 0], crop[..., 2]) and crop.std() > 0


def test_textures_load(sofa):
    r, _ = sofa
    assert r["attrs"]["warnings"] == []
    fab = np.asarray(Image.open(SOFA.parents[1] / "images" / "texture0.jpg"), float)
    obj = r["rgb"][r["mask"]].astype(float)
    # the fabric's hue (red - blue) shows through the lights' jittered colour temperature
    assert np.sign(obj[:, 0].mean() - obj[:, 2].mean()) == \
        np.sign(fab[..., 0].mean() - fab[..., 2].mean())


def test_material_jitter_within_ranges(sofa):
    m = sofa[0]["attrs"]["material"]
    assert 0.6 <= m["specular_ior_level"] <= 0.9 and 0.1 <= m["roughness"] <= 0.25


def test_lights_one_per_view_with_its_own_ranges():
    L = SCENE.lights
    s = 2.75 / L.frame_distance
    seen = set()
    for v in range(200):
        lp = draw_light(SCENE, 0, "x", v, np.eye(4), 2.75)
        seen.add(lp.type)
        assert 5000 <= lp.temperature <= 7000
        assert lp.power == pytest.approx(lp.strength * s * s)  # scaled to normalized units
        if lp.type == "AREA":     # the original drew the area strength from the point range
            assert L.area_strength_range[0] <= lp.strength <= L.area_strength_range[1]
            assert lp.location == tuple(L.area_location)
            assert lp.size == pytest.approx(L.area_size * s)
        else:
            corner = min(L.point_locations, key=lambda c: np.linalg.norm(np.subtract(c, lp.location)))
            assert np.abs(np.subtract(lp.location, corner)).max() <= L.point_jitter
            assert L.point_strength_range[0] <= lp.strength <= L.point_strength_range[1]
    assert seen == {"AREA", "POINT"}
    assert draw_light(SCENE, 0, "x", 3, np.eye(4), 2.75).strength == \
        draw_light(SCENE, 0, "x", 3, np.eye(4), 2.75).strength


def test_original_light_jitter_moves_and_powers_every_lamp():
    """light_jitter = "original": one type per view applied to every lamp, both on, whole-watt
    strengths from the point range for both, lamps staying where the last POINT draw left
    them."""
    sc = replace(SCENE, light_jitter="original")
    L = sc.lights
    w2c = np.repeat(np.eye(4)[None], 60, axis=0)
    views = draw_lights_original(sc, 0, "x", w2c, 2.75)
    moved_area = False
    for v, lamps in enumerate(views):
        assert [lp.type for lp in lamps] == ["AREA", "POINT"]
        for lp in lamps:
            assert L.point_strength_range[0] <= lp.strength < L.point_strength_range[1]
            assert lp.strength == int(lp.strength)
        area = lamps[0]
        if area.location != tuple(L.area_location):
            moved_area = True                              # a POINT draw moved the area lamp
            corner = min(L.point_locations,
                         key=lambda c: np.linalg.norm(np.subtract(c, area.location)))
            assert np.abs(np.subtract(area.location, corner)).max() <= L.point_jitter
        if v and lamps[0].location != views[v - 1][0].location:
            assert lamps[1].location != views[v - 1][1].location   # both moved together
    assert moved_area
    # the record holds both lamps
    from shapegen_data.render.plan import light_record, plan_object
    job, _ = job_for(SOFA, "sofa")
    plan = plan_object(job, sc, CAM, PoseConfig(dof=3, views=VIEWS), [(100, 100)] * len(PHOTOS))
    rec = light_record(plan)
    assert rec["light_on"].all() and rec["light_position"].shape == (VIEWS, 2, 3)


def test_lights_sit_on_the_camera_side_in_the_original_places(sofa):
    """The lamps keep the original's place relative to the camera (its frame turns with the
    view), behind the camera (negative z in the camera frame), and the record says where."""
    r, _ = sofa
    s = CAM.distance / SCENE.lights.frame_distance
    for v in range(VIEWS):
        w2c = r["world_to_camera"][v].astype(float)
        lp = draw_light(SCENE, 0, "sofa", v, w2c, CAM.distance)
        k = 0 if lp.type == "AREA" else 1
        assert r["light_on"][v].tolist() == [k == 0, k == 1]
        in_camera = C.transform(w2c, lp.matrix_world[None, :3, 3])[0]
        x, y, z = lp.location                                  # the original's frame
        expected = s * np.array([x, -y, SCENE.lights.frame_distance - z])
        assert np.allclose(in_camera, expected) and np.allclose(r["light_position"][v, k],
                                                                expected, atol=1e-5)
        assert in_camera[2] < 0                                # the camera's side
        assert r["light_power"][v, k] == pytest.approx(lp.strength * s * s, rel=1e-5)
        assert r["light_power"][v, 1 - k] == 0 and not r["light_on"][v, 1 - k]


def test_texture_outside_root_is_not_used(worker, tmp_path):
    root = tmp_path / "root"
    model = root / "04379243" / "x" / "models"
    model.mkdir(parents=True)
    shutil.copy(fixture_path(TABLE), model / "model_normalized.obj")
    Image.new("RGB", (8, 8), (255, 0, 0)).save(tmp_path / "red.png")   # outside the root
    (model / "model_normalized.mtl").write_text(
        "newmtl material_0\nKd 0.1 0.1 0.9\nmap_Kd ../../../../red.png\n")
    r = worker.render(job_for(model / "model_normalized.obj", "outside", root=root)[0])
    assert any("outside the dataset root" in w for w in r["attrs"]["warnings"])
    obj = r["rgb"][r["mask"]].astype(float)
    assert obj[:, 2].mean() > obj[:, 0].mean() + 20            # the flat blue Kd, not red


def test_albedo_is_the_texture_colour_on_the_object_only(sofa):
    r, _ = sofa
    alb = r["albedo"]
    assert alb.shape == r["rgb"].shape and alb.dtype == np.uint8
    assert (alb[~r["mask"]] == 0).all()
    fab = np.asarray(Image.open(SOFA.parents[1] / "images" / "texture0.jpg"), float)
    obj = alb[r["mask"]].astype(float)
    # unlit: the albedo's mean is close to the fabric's mean colour, whatever the light
    assert np.abs(obj.mean(0) - fab.reshape(-1, 3).mean(0)).max() < 25
