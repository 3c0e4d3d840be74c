"""Render stage, Basic condition, 2-DOF: real Cycles at tiny sizes on fixture meshes.

One worker process serves the whole module (it is restarted only by the crash and timeout
tests, which is what they check).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import igl
import numpy as np
import pytest
import trimesh
from scipy import ndimage
from skimage.draw import polygon

from shapegen_data import camera as C
from shapegen_data.config import CameraConfig, PoseConfig, load_scene, replace
from shapegen_data.errors import MeshError, RenderError
from shapegen_data.geometry.normalize import load_normalized
from shapegen_data.geometry.sdf import unsigned_distance
from shapegen_data.render import RenderJob, RenderWorker
from shapegen_data.render.materials import sanitize_obj

from conftest import SHAPENET, fixture_path  # noqa: E402
CAR = SHAPENET / "02958343/2cbe6850de4fa5a34a6a7ab072f22d7d/models/model_normalized.obj"
BOWL = SHAPENET / "02880940/1b74701440c4cf51cb1c3b5a0c6562bb/models/model_normalized.obj"
TABLE = SHAPENET / "04379243/120a3539deb2490aed22a3276032af87/models/model_normalized.obj"
RES, VIEWS = 64, 3
CAM = CameraConfig(resolution=RES)
POSES = PoseConfig(dof=2, views=VIEWS)


pytestmark = pytest.mark.slow  # renders with Cycles or builds datasets

def job_for(path: Path, uid: str, root: Path = SHAPENET, seed: int = 0):
    mesh, center, scale = load_normalized(fixture_path(path))
    return RenderJob(uid, str(path), str(root), tuple(center), scale, seed), mesh


@pytest.fixture(scope="module")
def log_path(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("render") / "blender.log"


@pytest.fixture(scope="module")
def worker(log_path):
    scene = replace(load_scene("basic"), **{"cycles.samples": 4})
    os.environ["SHAPEGEN_RENDER_FAULTS"] = "crash:crash-me,hang:hang-me"  # read by the child
    w = RenderWorker(scene, CAM, POSES, device="auto", log_path=log_path, timeout_s=120)
    yield w
    w.close()
    os.environ.pop("SHAPEGEN_RENDER_FAULTS", None)


@pytest.fixture(scope="module")
def car(worker):
    job, mesh = job_for(CAR, "car")
    return worker.render(job), mesh


@pytest.fixture(scope="module")
def bowl(worker):
    job, mesh = job_for(BOWL, "bowl")
    return worker.render(job), mesh


def test_output_shapes_and_types(car):
    r, _ = car
    assert r["rgb"].shape == (VIEWS, RES, RES, 3) and r["rgb"].dtype == np.uint8
    assert r["depth"].shape == (VIEWS, RES, RES) and r["depth"].dtype == np.float32
    assert r["normal"].shape == (VIEWS, RES, RES, 3)
    assert r["mask"].dtype == bool and r["K"].shape == (3, 3)
    assert r["world_to_camera"].shape == (VIEWS, 4, 4)
    assert r["azimuth"].shape == r["elevation"].shape == (VIEWS,)
    assert np.allclose(r["object_rotation"], np.eye(3))        # 2-DOF
    assert (r["elevation"] >= -50).all() and (r["elevation"] <= 50).all()
    assert r["attrs"]["warnings"] == []
    import json
    json.dumps(r["attrs"])                                     # JSON-able


@pytest.mark.parametrize("name", ["car", "bowl"])
def test_depth_back_projects_onto_the_mesh(name, request):
    r, mesh = request.getfixturevalue(name)
    for v in range(VIEWS):
        assert r["mask"][v].sum() > 100
        assert ((r["depth"][v] > 0) == r["mask"][v]).all()     # mask consistent with depth
        pts = C.back_project(r["depth"][v], r["K"].astype(float),
                             r["world_to_camera"][v].astype(float))
        d = unsigned_distance(mesh.vertices, mesh.faces, pts)
        assert d.max() < 0.01, (v, d.max())


def test_normals_agree_with_the_mesh_and_face_the_camera(car):
    r, mesh = car
    K = r["K"].astype(float)
    for v in range(VIEWS):
        w2c = r["world_to_camera"][v].astype(float)
        m = r["mask"][v]
        n = r["normal"][v][m].astype(float)
        assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=2e-3)
        assert (r["normal"][v][~m] == 0).all()
        rows, cols = np.nonzero(m)
        rays = np.column_stack([cols + 0.5, rows + 0.5, np.ones_like(rows)]) @ np.linalg.inv(K).T
        assert (np.sum(n * rays, axis=1) <= 1e-3).all()        # faces the camera
        pts = C.back_project(r["depth"][v], K, w2c)
        _, tri, _ = igl.point_mesh_squared_distance(pts, np.asarray(mesh.vertices, float),
                                                    np.asarray(mesh.faces, np.int64))
        face_n = mesh.face_normals[tri] @ w2c[:3, :3].T        # camera frame
        cos = np.abs(np.sum(face_n * n, axis=1))               # up to sign: a polygon soup
        assert np.median(cos) > 0.97, np.median(cos)
        assert np.mean(cos > 0.8) > 0.85, np.mean(cos > 0.8)


def test_stored_normals_pointing_inward_do_not_darken_or_bend(bowl):
    """The bowl's OBJ normals (vn) disagree with its faces on many faces: shading and the
    Normal pass must follow the faces themselves, not those normals."""
    r, mesh = bowl
    K = r["K"].astype(float)
    for v in range(VIEWS):
        w2c = r["world_to_camera"][v].astype(float)
        m = r["mask"][v]
        pts = C.back_project(r["depth"][v], K, w2c)
        _, tri, _ = igl.point_mesh_squared_distance(pts, np.asarray(mesh.vertices, float),
                                                    np.asarray(mesh.faces, np.int64))
        face_n = mesh.face_normals[tri] @ w2c[:3, :3].T
        cos = np.abs(np.sum(face_n * r["normal"][v][m].astype(float), axis=1))
        assert np.mean(cos > 0.95) > 0.95, np.mean(cos > 0.95)  # was about 0.4 with the vn


def rasterize(mesh: trimesh.Trimesh, K: np.ndarray, w2c: np.ndarray, res: int) -> np.ndarray:
    """(res, res) bool: pixels whose centre a projected triangle covers."""
    out = np.zeros((res, res), bool)
    uvz = C.project(mesh.vertices, K, w2c)
    for f in mesh.faces:
        # skimage's pixel (r, c) has its centre at (r, c); ours at (r + 0.5, c + 0.5)
        rr, cc = polygon(uvz[f, 1] - 0.5, uvz[f, 0] - 0.5, shape=out.shape)
        out[rr, cc] = True
    return out


def test_mask_is_the_silhouette_of_the_projected_mesh(bowl):
    r, mesh = bowl
    for v in range(VIEWS):
        ref = rasterize(mesh, r["K"].astype(float), r["world_to_camera"][v].astype(float), RES)
        m = r["mask"][v]
        edge = ndimage.binary_dilation(ref) & ~ndimage.binary_erosion(ref)
        assert ((m ^ ref) & ~edge).sum() == 0                  # disagreements only on edges
        assert (m & ref).sum() / (m | ref).sum() > 0.9


def test_K_matches_lens_and_sensor(car):
    K = car[0]["K"]
    f = CAM.focal_length_mm / CAM.sensor_mm * RES
    assert np.allclose(K, [[f, 0, RES / 2], [0, f, RES / 2], [0, 0, 1]])


def test_camera_sits_at_the_distance_looking_at_the_origin(car):
    for w2c in car[0]["world_to_camera"].astype(float):
        centre = np.linalg.inv(w2c)[:3, 3]
        assert abs(np.linalg.norm(centre) - 2.75) < 1e-5        # the original's 2.2 / 0.8
        assert np.allclose(w2c @ [0, 0, 0, 1], [0, 0, 2.75, 1], atol=1e-5)


def test_basic_background_is_white_and_the_object_is_not(car):
    r, _ = car
    for v in range(VIEWS):
        m = r["mask"][v]
        far = ~ndimage.binary_dilation(m, iterations=2)
        assert (r["rgb"][v][far] == 255).all()
        assert r["rgb"][v][m].mean() < 230                     # shaded, not background


def test_basic_material_is_lambertian_white_whatever_the_textures(worker):
    job, _ = job_for(TABLE, "table")                          # a wood-textured table
    r = worker.render(job)
    obj = r["rgb"][r["mask"]].astype(float)
    from PIL import Image
    wood = np.asarray(Image.open(TABLE.parents[1] / "images" / "texture0.jpg"), float)
    assert wood[..., 0].mean() - wood[..., 2].mean() > 30     # the texture is brown
    # grey (a 6000 K light tints it a little warm): the texture would make red exceed blue
    assert abs(obj[:, 0].mean() - obj[:, 2].mean()) < 10


def test_blender_log_goes_to_the_file_not_the_terminal(car, log_path, capfd):
    text = log_path.read_text()
    assert "render device: " in text and "Saved:" in text
    out, err = capfd.readouterr()
    assert "Saved:" not in out + err and "Fra:" not in out + err


def dataset_with_textures(tmp: Path, mtl_maps: str) -> tuple[Path, Path]:
    """A one-object ShapeNet-style root whose MTL holds ``mtl_maps`` lines."""
    root = tmp / "root"
    model = root / "04379243" / "x" / "models"
    model.mkdir(parents=True)
    shutil.copy(fixture_path(TABLE), model / "model_normalized.obj")
    (model / "model_normalized.mtl").write_text(
        "newmtl material_0\nKd 0.2 0.6 0.2\n" + mtl_maps + "\n")
    return root, model / "model_normalized.obj"


def test_missing_texture_gives_a_warning_not_a_failure(worker, tmp_path):
    root, obj = dataset_with_textures(tmp_path, "map_Kd ../images/missing.jpg")
    job, _ = job_for(obj, "missing-texture", root=root)
    r = worker.render(job)
    assert r["mask"].sum() > 100
    assert any("missing texture" in w and "missing.jpg" in w for w in r["attrs"]["warnings"])


def test_texture_outside_the_root_is_refused_and_never_handed_on(tmp_path):
    secret = tmp_path / "secret.png"
    secret.write_bytes(b"not for reading")
    inside_link = tmp_path / "root" / "04379243" / "x" / "images"
    root, obj = dataset_with_textures(
        tmp_path, "map_Kd ../../../../secret.png\nmap_d -clamp on ../images/link.png")
    inside_link.mkdir(parents=True)
    (inside_link / "link.png").symlink_to(secret)              # a link leading outside
    work = tmp_path / "work"
    work.mkdir()
    san = sanitize_obj(obj, root, work, "x")
    assert len([w for w in san.warnings if "outside the dataset root" in w]) == 2
    assert san.textures == []
    for mtl in work.glob("*.mtl"):
        assert "secret" not in mtl.read_text() and "link.png" not in mtl.read_text()
    assert "materials_0.mtl" in san.obj_path.read_text()


def test_material_library_outside_the_root_is_refused(tmp_path):
    root = tmp_path / "root"
    root.mkdir()
    (tmp_path / "evil.mtl").write_text("newmtl m\nmap_Kd /etc/passwd\n")
    obj = root / "m.obj"
    obj.write_text("mtllib ../evil.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    work = tmp_path / "work"
    work.mkdir()
    san = sanitize_obj(obj, root, work, "m")
    assert any("outside the dataset root" in w for w in san.warnings)
    assert "evil" not in san.obj_path.read_text()


def test_every_map_statement_and_the_default_library_are_checked(tmp_path):
    """map_refl and friends name files too; an OBJ without mtllib gets <stem>.mtl read by
    Blender on its own: both must go through the sanitizer."""
    secret = tmp_path / "secret.png"
    secret.write_bytes(b"not for reading")
    root = tmp_path / "root"
    root.mkdir()
    obj = root / "m.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl a\nf 1 2 3\n")
    (root / "m.mtl").write_text("newmtl a\nKd 1 0 0\nmap_refl ../secret.png\n"
                                "map_Pr ../secret.png\nrefl -type sphere ../secret.png\n")
    work = tmp_path / "work"
    work.mkdir()
    san = sanitize_obj(obj, root, work, "m")
    assert san.obj_path.parent == work  # Blender looks for its default library in work/
    assert len([w for w in san.warnings if "outside the dataset root" in w]) == 3
    assert "secret" not in (work / "model.mtl").read_text()
    assert "Kd 1 0 0" in (work / "model.mtl").read_text()


def test_a_child_that_died_while_idle_is_replaced(worker, car):
    import signal
    worker.render(job_for(TABLE, "before-idle-death")[0])
    pid = worker.info["pid"]
    os.kill(pid, signal.SIGKILL)
    import time
    time.sleep(0.5)
    r = worker.render(job_for(TABLE, "after-idle-death")[0])
    assert worker.info["pid"] != pid and r["mask"].sum() > 100


def test_a_crash_costs_that_object_only(worker, car):
    pid = worker.info["pid"]
    job, _ = job_for(TABLE, "crash-me")
    with pytest.raises(RenderError, match="crash-me.*died"):
        worker.render(job)
    job, mesh = job_for(TABLE, "after-crash")
    r = worker.render(job)
    assert worker.info["pid"] != pid and r["mask"].sum() > 100


def test_a_hang_times_out_and_the_next_object_renders(worker):
    job, _ = job_for(TABLE, "hang-me")
    old = worker.timeout_s
    worker.timeout_s = 5.0
    try:
        with pytest.raises(RenderError, match="hang-me.*timed out"):
            worker.render(job)
    finally:
        worker.timeout_s = old
    r = worker.render(job_for(TABLE, "after-hang")[0])
    assert r["mask"].sum() > 100


def test_bad_mesh_raises_mesh_error_and_worker_goes_on(worker, tmp_path):
    """An object Blender cannot load is an input failure (MeshError, remembered by the
    build), not a render failure, and the same child renders the next object."""
    bad = tmp_path / "empty.obj"
    bad.write_text("# nothing\n")
    with pytest.raises(MeshError, match="no faces"):
        worker.render(RenderJob("empty", str(bad), str(tmp_path), (0, 0, 0), 1.0, 0))
    pid = worker.info["pid"]  # the child that met the bad mesh
    r = worker.render(job_for(TABLE, "after-bad")[0])
    assert worker.info["pid"] == pid and r["mask"].sum() > 100


def test_recycles_every_n_objects_and_purges_between_objects():
    scene = replace(load_scene("basic"), **{"cycles.samples": 1, "cycles.denoise": False})
    with RenderWorker(scene, CameraConfig(resolution=16), PoseConfig(dof=2, views=1),
                      device="cpu", recycle_every=2) as w:
        pids = []
        for i in range(3):
            r = w.render(job_for(TABLE, f"t{i}")[0])
            pids.append(w.info["pid"])
            assert r["attrs"]["timing"]["cycles_s"] > 0
        assert pids[0] == pids[1] != pids[2]


def test_same_seed_same_images_other_seed_other_views(worker, car):
    job, _ = job_for(CAR, "car")
    again = worker.render(job)
    assert np.array_equal(again["world_to_camera"], car[0]["world_to_camera"])
    assert np.array_equal(again["mask"], car[0]["mask"])
    assert np.abs(again["rgb"].astype(int) - car[0]["rgb"]).mean() < 1.0
    other = worker.render(RenderJob(job.uid, job.mesh_path, job.root, job.norm_center,
                                    job.norm_scale, seed=1))
    assert not np.allclose(other["azimuth"], car[0]["azimuth"])


def test_auto_device_falls_back_to_cpu_and_says_so(car, worker):
    assert car[0]["attrs"]["device"] in ("CPU", "GPU")
    assert worker.info["log"].startswith("render device: ")
    if car[0]["attrs"]["device"] == "CPU":
        assert "no OPTIX, CUDA or HIP" in worker.info["log"]


def test_gpu_device_without_a_gpu_is_an_error_not_a_silent_cpu_render():
    scene = replace(load_scene("basic"), **{"cycles.samples": 1, "cycles.denoise": False})
    with RenderWorker(scene, CameraConfig(resolution=16), PoseConfig(dof=2, views=1),
                      device="gpu") as w:
        try:
            r = w.render(job_for(TABLE, "gpu")[0])
        except RenderError as e:
            assert "no OPTIX, CUDA or HIP device" in str(e)
        else:  # a machine with a GPU
            assert r["attrs"]["device"] == "GPU"
