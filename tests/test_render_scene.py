"""The original's scene (issue 12): framing, lamps on the camera side, smooth shading with
consistent outward normals, the light record, and an independent reference render.

The reference (tests/reference_render.py) is a separate bpy script written from the original's
description: a fixed camera at (0, 0, 2.2), the object scaled to max |coordinate| 0.4 and
turned per view, the original's area lamp. Ours renders the same poses in normalized units with
the camera 2.75 away; the silhouettes and the object's brightness must agree.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import igl
import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image
from scipy import ndimage

from shapegen_data import camera as C
from shapegen_data.config import CameraConfig, PoseConfig, load_scene, replace
from shapegen_data.geometry.normalize import load_normalized
from shapegen_data.render import RenderJob, RenderWorker
from shapegen_data.shards import read_index

from conftest import REFERENCE, SHAPENET, fixture_path, make_tree  # noqa: E402

HERE = Path(__file__).resolve().parent
REFERENCE_OBJECTS = {  # car (29k faces), airplane (9k), bowl (stored normals pointing inward)
    "car": SHAPENET / "02958343/2cbe6850de4fa5a34a6a7ab072f22d7d/models/model_normalized.obj",
    "airplane": SHAPENET / "02691156/a0d3a490ee1b74762a4947824596dce3/models/model_normalized.obj",
    "bowl": SHAPENET / "02880940/1b74701440c4cf51cb1c3b5a0c6562bb/models/model_normalized.obj",
}
RES, VIEWS, SAMPLES = 128, 2, 8
#: OpenCV camera axes -> Blender camera axes (and back): the same diagonal
CV_TO_BL = np.diag([1.0, -1.0, -1.0])


pytestmark = pytest.mark.slow  # renders with Cycles or builds datasets

def job_for(path: Path, uid: str, root: Path = SHAPENET):
    mesh, center, scale = load_normalized(fixture_path(path))
    return RenderJob(uid, str(path), str(root), tuple(center), scale, 0), mesh


def luminance(rgb: np.ndarray) -> np.ndarray:
    return rgb[..., :3].astype(float) @ [0.2126, 0.7152, 0.0722]


@pytest.fixture(scope="module")
def reference_pair(tmp_path_factory):
    """Ours and the reference, same poses, for the three objects."""
    tmp = tmp_path_factory.mktemp("reference")
    scene = replace(load_scene("basic"), **{"cycles.samples": SAMPLES})
    ours = {}
    with RenderWorker(scene, CameraConfig(resolution=RES), PoseConfig(dof=2, views=VIEWS),
                      device="cpu", log_path=tmp / "blender.log") as w:
        for name, path in REFERENCE_OBJECTS.items():
            ours[name] = w.render(job_for(path, name)[0])
    jobs = {"resolution": RES, "samples": SAMPLES, "out": str(tmp), "objects": [
        {"name": name, "obj": str(path),
         # the original turns the object: R_world = (Blender camera axes) @ R(w2c)
         "rotations": [(CV_TO_BL @ w2c[:3, :3].astype(float)).tolist()
                       for w2c in ours[name]["world_to_camera"]]}
        for name, path in REFERENCE_OBJECTS.items()]}
    (tmp / "jobs.json").write_text(json.dumps(jobs))
    with open(tmp / "reference.log", "w") as log:
        subprocess.run([sys.executable, str(HERE / "reference_render.py"),
                        str(tmp / "jobs.json")], check=True, stdout=log, stderr=log,
                       timeout=600)
    ref = {name: np.stack([np.asarray(Image.open(tmp / f"{name}_{k}.png"))
                           for k in range(VIEWS)]) for name in REFERENCE_OBJECTS}
    return ours, ref


def reference_figures(ours: dict, ref: dict) -> dict:
    """Per object: silhouette IoU and the ratio of mean object luminance, ours / reference."""
    out = {}
    for name in ours:
        ious, ratios = [], []
        for k in range(VIEWS):
            m_ours = ours[name]["mask"][k]
            m_ref = ref[name][k][..., 3] >= 128
            ious.append((m_ours & m_ref).sum() / (m_ours | m_ref).sum())
            inner = ndimage.binary_erosion(m_ours & m_ref, iterations=1)
            ratios.append(luminance(ours[name]["rgb"][k])[inner].mean()
                          / luminance(ref[name][k])[inner].mean())
        out[name] = {"iou": float(np.min(ious)), "luminance_ratio": float(np.mean(ratios))}
    return out


@pytest.mark.slow
def test_silhouette_and_brightness_match_an_independent_reference(reference_pair):
    figures = reference_figures(*reference_pair)
    print(json.dumps(figures))
    for name, f in figures.items():
        assert f["iou"] >= 0.98, (name, f)
        assert abs(f["luminance_ratio"] - 1.0) <= 0.10, (name, f)


def test_framing_is_the_originals():
    """At the same pose the object covers the image as in the original: the camera sits 2.75
    normalized units away (2.2 to the object scaled to longest side 0.8), and a unit cube's
    corner projects where the original's 0.8-cube corner did at 2.2."""
    cam = CameraConfig()
    assert cam.distance == pytest.approx(2.2 / 0.8)
    K = C.intrinsics(cam)
    ours = C.project(np.array([[0.5, 0.5, 0.5]]), K, C.look_at(0.0, 0.0, cam.distance))[0]
    # the original: corner (0.4, 0.4, 0.4) seen from (0, 0, 2.2) with the same lens
    orig = K @ np.array([0.4, -0.4, 2.2 - 0.4])
    assert np.allclose(ours[:2], orig[:2] / orig[2])


# --------------------------------------------------------------------------- shading
def write_sphere(path: Path, segments: int = 10, rings: int = 6, flip_every: int = 3) -> None:
    """A coarse UV sphere of radius 0.5 with shared vertices; every ``flip_every``-th face
    wound the other way (inconsistent normals, as many ShapeNet models)."""
    verts = [(0.0, 0.5, 0.0)]
    for i in range(1, rings):
        t = np.pi * i / rings
        for j in range(segments):
            p = 2 * np.pi * j / segments
            verts.append((0.5 * np.sin(t) * np.cos(p), 0.5 * np.cos(t),
                          0.5 * np.sin(t) * np.sin(p)))
    verts.append((0.0, -0.5, 0.0))
    faces = []
    ring = lambda i, j: 1 + (i - 1) * segments + j % segments  # noqa: E731
    for j in range(segments):
        faces.append((0, ring(1, j + 1), ring(1, j)))
        faces.append((len(verts) - 1, ring(rings - 1, j), ring(rings - 1, j + 1)))
    for i in range(1, rings - 1):
        for j in range(segments):
            a, b, c, d = ring(i, j), ring(i, j + 1), ring(i + 1, j + 1), ring(i + 1, j)
            faces += [(a, b, c), (a, c, d)]
    faces = [f[::-1] if k % flip_every == 0 else f for k, f in enumerate(faces)]
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        fh.writelines(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in verts)
        fh.writelines(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces)


@pytest.fixture(scope="module")
def spheres(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sphere")
    root = tmp / "root"
    path = root / "00000000" / "sphere" / "models" / "model_normalized.obj"
    write_sphere(path)
    out = {}
    for shading in ("smooth", "flat"):
        scene = replace(load_scene("basic"), **{"cycles.samples": 2, "shading": shading})
        with RenderWorker(scene, CameraConfig(resolution=48), PoseConfig(dof=2, views=2),
                          device="cpu", log_path=tmp / "blender.log") as w:
            out[shading] = w.render(job_for(path, "sphere", root)[0])
    return out, job_for(path, "sphere", root)[1]


@pytest.mark.slow
def test_smooth_shading_follows_the_true_surface_flat_the_faces(spheres):
    """The Normal pass follows the shading normals: smooth (normals made consistent first,
    although a third of the faces are wound inward) is close to the sphere's radial normal,
    flat equals the faces' own normals, which are coarser."""
    renders, mesh = spheres
    for shading, r in renders.items():
        K = r["K"].astype(float)
        for v in range(2):
            w2c = r["world_to_camera"][v].astype(float)
            m = ndimage.binary_erosion(r["mask"][v], iterations=1)
            n = r["normal"][v][m].astype(float)
            pts = C.back_project(np.where(m, r["depth"][v], 0), K, w2c)
            radial = pts / np.linalg.norm(pts, axis=1, keepdims=True) @ w2c[:3, :3].T
            _, tri, _ = igl.point_mesh_squared_distance(pts, np.asarray(mesh.vertices, float),
                                                        np.asarray(mesh.faces, np.int64))
            face = mesh.face_normals[tri] @ w2c[:3, :3].T
            cos_radial = np.sum(n * radial, axis=1)             # outward: signs matter
            cos_face = np.abs(np.sum(n * face, axis=1))
            if shading == "smooth":
                assert np.median(cos_radial) > 0.995, np.median(cos_radial)
                assert cos_radial.min() > 0.9, cos_radial.min()
            else:
                assert np.median(cos_face) > 0.999, np.median(cos_face)
                assert np.median(np.abs(cos_radial)) < 0.995
    # smooth shading changes the image of a low-poly model, too
    assert np.abs(renders["smooth"]["rgb"].astype(int) - renders["flat"]["rgb"]).max() > 20


def write_faceted(path: Path, fin: bool) -> None:
    """A box (1 x 0.6 x 0.8, 8 shared vertices) with ``vn`` lines, every corner given its
    face's normal, as ShapeNet files store them. ``fin``: a diagonal wall inside it from one
    long edge to the opposite one, so those two edges have three faces (non-manifold, as
    ShapeNet's doubled and internal faces leave many edges)."""
    v = [(x, y, z) for x in (-0.5, 0.5) for y in (-0.3, 0.3) for z in (-0.4, 0.4)]
    idx = {p: i + 1 for i, p in enumerate(v)}
    faces, normals = [], []
    for ax in range(3):
        for s in (-1.0, 1.0):
            n = np.zeros(3)
            n[ax] = s
            quad = [p for p in v if np.sign(p[ax]) == s]
            o = [a for a in range(3) if a != ax]
            quad.sort(key=lambda p: np.arctan2(p[o[1]], p[o[0]]))
            a, b, c = (np.array(quad[i]) for i in range(3))
            if np.dot(np.cross(b - a, c - a), n) < 0:
                quad = quad[::-1]
            normals.append(n)
            q = [idx[p] for p in quad]
            faces += [(q[0], q[1], q[2], len(normals)), (q[0], q[2], q[3], len(normals))]
    if fin:  # corners (-.5,-.3,z) -> (.5,.3,z): vertices 1, 2 and 7, 8
        n = np.array([0.6, -1.0, 0.0]) / np.linalg.norm([0.6, -1.0])
        normals.append(n)
        faces += [(1, 7, 8, len(normals)), (1, 8, 2, len(normals))]
    with open(path, "w") as fh:
        fh.writelines(f"v {x} {y} {z}\n" for x, y, z in v)
        fh.writelines(f"vn {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in normals)
        fh.writelines(f"f {a}//{k} {b}//{k} {c}//{k}\n" for a, b, c, k in faces)


@pytest.fixture(scope="module")
def faceted(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("faceted")
    root = tmp / "root"
    scene = replace(load_scene("basic"), **{"cycles.samples": 4})
    out = {}
    with RenderWorker(scene, CameraConfig(resolution=64), PoseConfig(dof=3, views=3),
                      device="cpu", log_path=tmp / "blender.log") as w:
        for name, fin in (("box", False), ("fin", True)):
            path = root / "00000000" / name / "models" / "model_normalized.obj"
            path.parent.mkdir(parents=True)
            write_faceted(path, fin)
            job, mesh = job_for(path, name, root)
            out[name] = w.render(job), mesh
    return out


@pytest.mark.slow
@pytest.mark.parametrize("name", ["box", "fin"])
def test_normal_pass_is_the_face_normal_on_flat_faces(faceted, name):
    """Files with vn keep 30-degree sharp edges, so on a box every pixel inside a face
    shows that face's normal. With the fin the two edges it meets are non-manifold; Cycles
    split the mesh for its corner normals only along marked sharp edges, so the 4 corners on
    them took one arbitrary face's normal, and 9 % of one view's pixels inside faces were
    shaded up to 89 degrees off; the pass must follow the faces on both."""
    r, mesh = faceted[name]
    K = r["K"].astype(float)
    checked = 0
    for v in range(3):
        w2c = r["world_to_camera"][v].astype(float)
        m = r["mask"][v]
        pts = C.back_project(r["depth"][v], K, w2c)
        _, tri, _ = igl.point_mesh_squared_distance(pts, np.asarray(mesh.vertices, float),
                                                    np.asarray(mesh.faces, np.int64))
        face = np.zeros(m.shape + (3,))
        face[m] = mesh.face_normals[tri] @ w2c[:3, :3].T
        # inside a face: the pixel and its 8 neighbours all on (coplanar) faces of one normal
        inside = m.copy()
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                near = np.roll(face, (dy, dx), axis=(0, 1))
                inside &= np.abs(np.sum(near * face, axis=-1)) > 0.9999
        cos = np.abs(np.sum(r["normal"][v].astype(float) * face, axis=-1))[inside]
        checked += cos.size
        # here within 1.4 degrees (float16 storage, the pixel filter at a face's border)
        assert cos.min() > np.cos(np.radians(5)), (v, np.degrees(np.arccos(cos.min())))
    assert checked > 500, checked


# --------------------------------------------------------------------------- presets and CLI
def test_presets_for_both_datasets_follow_their_json():
    ref = fixture_path(REFERENCE)
    for names, fname in ((("basic", "lrbg"), "shapenet_rendering_parameters.json"),
                         (("abc-basic", "abc-lrbg"), "abc_rendering_parameters.json")):
        if not (ref / fname).is_file():
            pytest.skip("reference JSONs not found")
        j = json.loads((ref / fname).read_text())
        lp, rp, cam = j["light_parameters"], j["render_parameters"], j["camera"]
        basic, lrbg = (load_scene(n) for n in names)
        for s in (basic, lrbg):
            assert s.lights.area_location == tuple(lp["area_light_location"])
            assert s.lights.frame_distance == cam["distance_units"]
            assert s.cycles.samples == rp["render_samples"]
            assert s.lights.area_size == lp["area_size_x"]
            assert s.shading == "smooth"
        assert basic.lights.area_strength_range == (lp["area_strength_default"],) * 2
        assert lrbg.lights.area_strength_range == tuple(lp["area_strength_range"])
        assert lrbg.lights.point_strength_range == tuple(lp["point_strength_range"])
        assert lrbg.lights.point_size_range == tuple(lp["point_size_range"])
        assert [list(p) for p in lrbg.lights.point_locations] == lp["point_light_locations"]
        assert lrbg.lights.temperature_range == tuple(lp["light_temperature_range"])
        if names[0] == "abc-basic":
            # the ABC script never applies the JSON's camera block (35 mm): empty_scene.blend's
            # 50 mm on a 32 mm sensor stood; the JSON's render settings did apply
            assert cam["focal_length_mm"] == 35
            for s in (basic, lrbg):
                assert s.camera.focal_length_mm == 50.0
                assert s.camera.resolution == rp["resolution"] == 224
            cc = lrbg.render_camera(CameraConfig())
            assert (cc.focal_length_mm, cc.sensor_mm, cc.resolution) == (50.0, 32.0, 224)
        else:
            assert basic.render_camera(CameraConfig()) == CameraConfig()


@pytest.mark.slow
def test_abc_renders_carry_the_50_mm_lens_in_their_K(tmp_path):
    """An ABC build with abc-basic: 224 px whatever --resolution says, and K's focal length
    that of empty_scene.blend's camera, f = 50 / 32 * 224 = 350 px (the JSON's unused 35 mm
    gave 245), principal point at the image centre."""
    from shapegen_data.pipeline import build_dataset
    from shapegen_data.shards import open_dataset
    from conftest import ABC
    fixture_path(ABC)
    out = tmp_path / "abc"
    from shapegen_data.config import build_config
    cfg = build_config(views=1, resolution=32, sdf_points=500, surface_points=500,
                       iou_points=500, grid_resolution=32, workers=1, dof=2)
    code = build_dataset(ABC, out, cfg, source="abc", scenes=("abc-basic",), limit=1,
                         samples=1, echo=lambda s: None)
    assert code == 0, (out / "failures.jsonl").read_text()
    ds = open_dataset(out)
    view = ds.view(ds.uids[0], "abc-basic", 0)
    assert view["rgb"].shape == (224, 224, 3)
    K = view["K"].astype(float)
    assert np.allclose(K, [[350.0, 0.0, 112.0], [0.0, 350.0, 112.0], [0.0, 0.0, 1.0]])
    assert view["mask"].any()


@pytest.mark.slow
def test_build_flags_reach_the_config_and_the_stage_hash(tmp_path):
    from shapegen_data.cli import main
    from shapegen_data.config import BuildConfig, from_dict, geometry_key, render_key
    tree = make_tree(tmp_path / "tree", models=("03797390/f7fe99a57f62e816c4f5edb6ec6503e9",))
    args = ["build", str(tree), "--stages", "geometry", "--grid-resolution", "32",
            "--sdf-points", "500", "--surface-points", "500", "--iou-points", "500",
            "--workers", "1"]
    r = CliRunner().invoke(main, args + ["--out", str(tmp_path / "a"), "--pose-mode",
                                         "original", "--sdf-layout", "sdfnet-code",
                                         "--watertight-offset", "0.005"])
    assert r.exit_code == 0, r.output
    cfg = read_index(tmp_path / "a")["config"]
    assert cfg["poses"]["rotation"] == "original"
    assert cfg["geometry"]["sdf_layout"] == "sdfnet-code"
    assert cfg["geometry"]["offset"] == 0.005
    built = from_dict(BuildConfig, cfg, "index.sqlite")
    key = geometry_key(built)
    assert geometry_key(replace(built, **{"geometry.offset": 0.003})) != key
    assert geometry_key(replace(built, **{"geometry.sdf_layout": "paper"})) != key
    scene = load_scene("basic")
    assert render_key(replace(built, **{"poses.rotation": "uniform"}), scene) \
        != render_key(built, scene)
    bad = CliRunner().invoke(main, args + ["--out", str(tmp_path / "b"), "--pose-mode", "x"])
    assert bad.exit_code == 2


# --------------------------------------------------------------------------- the light record
@pytest.mark.slow
def test_render_shards_hold_the_lights_of_every_view(tiny_dataset):
    from shapegen_data.shards import open_dataset
    from shapegen_data.shards.verify import verify_dataset
    assert verify_dataset(tiny_dataset, pixels=200) == []
    ds = open_dataset(tiny_dataset)
    for scene in ("basic", "lrbg"):
        cfg = load_scene(scene)
        s = CameraConfig().distance / cfg.lights.frame_distance
        for uid in ds.uids:
            g = ds._render_group(uid, scene)
            on = g["light_on"][()]
            assert (on.sum(axis=1) == 1).all()                 # corrected jitter: one lamp
            if scene == "basic":
                assert on[:, 0].all()                          # the area lamp only
            pos, power = g["light_position"][()], g["light_power"][()]
            assert (pos[on][:, 2] < 0).all()                   # the camera's side
            assert (power[~on] == 0).all() and (power[on] > 0).all()
            area = on[:, 0]
            assert np.allclose(pos[area, 0], [0, 0, -(3.5 - 2.2) * s], atol=1e-5)
            assert np.allclose(g["light_size"][()][area, 0], 10.0 * s)
            v = ds.view(uid, scene, 0)
            assert v["light_on"].shape == (2,) and v["light_position"].shape == (2, 3)


# --------------------------------------------------------------------------- the crop
def test_crop_box_holds_every_projected_vertex():
    from shapegen_data.render.plan import CROP_MARGIN_PX, crop_box
    mesh, _, _ = load_normalized(fixture_path(REFERENCE_OBJECTS["car"]))
    v = np.asarray(mesh.vertices, float)
    cam = CameraConfig(resolution=128)
    K = C.intrinsics(cam)
    for az, el in ((0, 0), (90, 30), (200, -45)):
        w2c = C.look_at(az, el, cam.distance)
        x0, y0, x1, y1 = crop_box(v, K, w2c, 128)
        uvz = C.project(v, K, w2c)
        assert uvz[:, 0].min() - x0 >= CROP_MARGIN_PX - 1 and x1 - uvz[:, 0].max() >= \
            CROP_MARGIN_PX - 1
        assert uvz[:, 1].min() - y0 >= CROP_MARGIN_PX - 1 and y1 - uvz[:, 1].max() >= \
            CROP_MARGIN_PX - 1
    assert crop_box(v, K, C.look_at(0, 0, 0.3), 128) is None   # reaching behind the camera
    assert crop_box(v * 10, K, C.look_at(0, 0, cam.distance), 128) is None  # fills the frame


@pytest.mark.slow
def test_the_crop_changes_no_data_pass_and_no_background_pixel(tmp_path):
    """Rendering only the object's box gives the same mask, depth and normals as the whole
    frame, the same background around it, and the same object up to denoiser noise."""
    out = {}
    for crop in (False, True):
        scene = replace(load_scene("lrbg"), **{"cycles.samples": 2,
                                               "cycles.crop_to_object": crop})
        with RenderWorker(scene, CameraConfig(resolution=64), PoseConfig(dof=3, views=3),
                          device="cpu", log_path=tmp_path / "blender.log") as w:
            out[crop] = w.render(job_for(REFERENCE_OBJECTS["car"], "car")[0])
    a, b = out[False], out[True]
    for k in ("mask", "depth", "normal"):
        assert np.array_equal(a[k], b[k]), k
    far = ~ndimage.binary_dilation(a["mask"], iterations=2, axes=(1, 2))
    assert np.array_equal(a["rgb"][far], b["rgb"][far])
    diff = np.abs(a["rgb"].astype(int) - b["rgb"])[a["mask"]]
    assert diff.mean() < 3, diff.mean()
