"""glTF objects in Objaverse's layout (issue 27): the source, the split preset, the scene
geometry and the renders through Blender's glTF importer, on glTF assets generated at test time
(tests/gltf_assets.py: what each covers) and, where the developers' fixtures have them
(``objaverse/`` under ../shared/fixtures), on Khronos sample assets too. Real files, real
Cycles at tiny sizes."""

from __future__ import annotations

import gzip
import json
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner
from conftest import FIXTURES
from gltf_assets import PATHS, RIGGED_FACES, TRUCK_FACES, TRUCK_PARTS, UID, write_glb
from gltf_assets import objaverse_tree  # noqa: F401  (the session fixture)
from scipy import ndimage
from skimage.draw import polygon

from shapegen_data import camera as C
from shapegen_data import splits
from shapegen_data.cli import main
from shapegen_data.config import (BuildConfig, CameraConfig, GeometryConfig, PoseConfig,
                                  _hash_view, load_scene, replace)
from shapegen_data.errors import InputError, MeshError
from shapegen_data.geometry import compute_geometry
from shapegen_data.geometry.gltf import read_gltf, scene_faces, write_static_copy
from shapegen_data.geometry.normalize import load_mesh, load_normalized
from shapegen_data.geometry.sdf import unsigned_distance
from shapegen_data.render import RenderJob, RenderWorker
from shapegen_data.shards import open_dataset
from shapegen_data.shards.verify import verify_dataset
from shapegen_data.sources import discover

#: Khronos sample assets in the same layout, where the developers' fixtures hold them
KHRONOS = FIXTURES / "objaverse"
KHRONOS_GLBS = sorted(KHRONOS.glob("glbs/*/*.glb")) if KHRONOS.is_dir() else []


@pytest.fixture(scope="session")
def tree(objaverse_tree) -> Path:
    return objaverse_tree


def glb(tree: Path, name: str) -> Path:
    return tree / PATHS[UID[name]]


def objaverse_tree_of(src: Path, dest: Path, *names: str) -> Path:
    """A new Objaverse-layout tree at ``dest`` holding only the named generated assets."""
    for name in names:
        (dest / PATHS[UID[name]]).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(glb(src, name), dest / PATHS[UID[name]])
    return dest


def scene_parts(path: Path) -> dict[str, trimesh.Trimesh]:
    """Each mesh node instance (each primitive) of the scene, in the normalized frame of the
    whole scene."""
    _, center, scale = load_normalized(path)
    sc = trimesh.load(str(path), process=False)
    out = {}
    for node in sc.graph.nodes_geometry:
        T, g = sc.graph[node]
        m = sc.geometry[g].copy()
        m.apply_transform(T)
        out[node] = trimesh.Trimesh((m.vertices - center) / scale, m.faces, process=False)
    return out


# ----------------------------------------------------------------------------- the source
def test_the_generated_assets_are_deterministic(tmp_path, tree):
    from gltf_assets import write_tree
    again = write_tree(tmp_path / "again")
    for rel in [*PATHS.values(), "object-paths.json", "lvis-annotations.json"]:
        assert (again / rel).read_bytes() == (tree / rel).read_bytes(), rel


def test_objaverse_tree_is_read_with_and_without_object_paths(tmp_path, tree):
    recs = discover(tree, "objaverse")
    assert [r.uid for r in recs] == sorted(UID.values())
    assert {r.category for r in recs} == {"objaverse"} and {r.dataset for r in recs} == {
        "objaverse"}
    r = next(r for r in recs if r.uid == UID["truck"])
    assert r.model_id == UID["truck"] and r.rel_path == PATHS[UID["truck"]]
    # without object-paths.json the glbs/ tree is listed; a listed file not downloaded is
    # skipped (object-paths.json names all of Objaverse)
    bare = tmp_path / "bare"
    shutil.copytree(tree / "glbs", bare / "glbs")
    assert [r.uid for r in discover(bare, "objaverse")] == [r.uid for r in recs]
    (bare / "object-paths.json").write_text(json.dumps(
        {UID["box"]: PATHS[UID["box"]], "f" * 32: "glbs/000-009/" + "f" * 32 + ".glb"}))
    assert [r.uid for r in discover(bare, "objaverse")] == [UID["box"]]
    # Objaverse's cache keeps both files gzipped
    gz = tmp_path / "gz"
    shutil.copytree(tree / "glbs", gz / "glbs")
    with gzip.open(gz / "object-paths.json.gz", "wt") as f:
        json.dump({UID["truck"]: PATHS[UID["truck"]]}, f)
    with gzip.open(gz / "lvis-annotations.json.gz", "wt") as f:
        json.dump({"truck": [UID["truck"]]}, f)
    assert [(r.uid, r.category) for r in discover(gz, "objaverse",
                                                   gz / "lvis-annotations.json.gz")] == [
        (UID["truck"], "truck")]
    with pytest.raises(InputError, match="not an Objaverse tree"):
        discover(tmp_path / "bare" / "glbs", "objaverse")


def test_lvis_categories_name_and_choose_the_objects(tmp_path, tree):
    lvis = tree / "lvis-annotations.json"
    recs = discover(tree, "objaverse", lvis)
    cats = {r.uid: r.category for r in recs}
    assert cats == {UID["box"]: "box", UID["emissive"]: "box", UID["truck"]: "truck",
                    UID["alpha"]: "signboard", UID["rigged"]: "cylinder"}
    some = tmp_path / "some.json"
    some.write_text(json.dumps({"truck": [UID["truck"], "0" * 32]}))
    assert [(r.uid, r.category) for r in discover(tree, "objaverse", some)] == [
        (UID["truck"], "truck")]                       # the file chooses the set
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"truck": UID["truck"]}))
    with pytest.raises(InputError, match=r"bad\.json: not a category file"):
        discover(tree, "objaverse", bad)
    with pytest.raises(InputError, match="category file not found"):
        discover(tree, "objaverse", tmp_path / "missing.json")
    with pytest.raises(InputError, match="only the objaverse source"):
        discover(tree, "folder", lvis)


def test_objaverse_counts_split_is_by_uid_hash_and_keeps_categories(tree):
    recs = discover(tree, "objaverse", tree / "lvis-annotations.json")
    assert splits.DEFAULT_PRESET["objaverse"] == "objaverse-counts"
    sp = splits.make_split(recs, "objaverse-counts")
    named = {(c, i) for s in splits.SUBSETS for c, ids in sp[s].items() for i in ids}
    assert named == {(r.category, r.model_id) for r in recs}       # each in its category
    assert splits.make_split(list(reversed(recs)), "objaverse-counts") == sp
    assigned = splits.resolve_split(recs, "objaverse", None)
    assert set(assigned) == {r.uid for r in recs}
    # proportions on a larger set: 80 / 10 / 10 by exact counts
    many = [replace_record(recs[0], f"{k:032x}") for k in range(200)]
    big = splits.make_split(many, "objaverse-counts")
    assert {s: sum(map(len, big[s].values())) for s in splits.SUBSETS} == {
        "train": 160, "val": 20, "test": 20}


def replace_record(rec, uid):
    from dataclasses import replace as dc_replace
    return dc_replace(rec, uid=uid, model_id=uid)


def test_a_category_split_file_assigns_by_category_and_uid(tmp_path, tree):
    recs = discover(tree, "objaverse", tree / "lvis-annotations.json")
    f = tmp_path / "split.json"
    f.write_text(json.dumps({"train": {"box": [UID["box"], UID["emissive"]]},
                             "test": {"truck": [UID["truck"]], "box": [UID["truck"]]}}))
    got = splits.resolve_split(recs, "objaverse", str(f))
    # the truck is named under "box" too, where it is not: only (truck, uid) matches
    assert got == {UID["box"]: "train", UID["emissive"]: "train", UID["truck"]: "test"}


# ----------------------------------------------------------------------------- geometry
def test_the_scene_loads_every_mesh_node_with_its_transform_and_instances(tree):
    truck = glb(tree, "truck")
    gltf, _ = read_gltf(truck)
    assert scene_faces(gltf) == TRUCK_FACES         # the wheel mesh is used by two nodes
    mesh = load_mesh(truck)
    assert len(mesh.faces) == TRUCK_FACES
    # the nodes' transforms compose: the root's scale 0.5 and translation (0.3, -0.1, 0.2)
    # over the body's (0, 0.3, 0) and the wheels' turn onto z (wheels 0.9 long, chassis 0.8
    # wide: the wheels set the z extent)
    assert np.allclose(mesh.bounds, [[-0.2, -0.1, -0.025], [0.8, 0.55, 0.425]], atol=1e-6)
    parts = scene_parts(truck)
    wheel_sets = [m for m in parts.values() if len(m.faces) == TRUCK_PARTS["wheel"]]
    assert len(wheel_sets) == 2
    # the two instances sit at their own nodes' places (front and rear axle, along x)
    cx = sorted(float(m.vertices[:, 0].mean()) for m in wheel_sets)
    assert cx[1] - cx[0] > 0.4
    v = np.concatenate([m.vertices for m in parts.values()])
    assert np.allclose((v.min(0) + v.max(0)) / 2, 0, atol=1e-9)
    assert np.isclose((v.max(0) - v.min(0)).max(), 1.0)
    # the loader and trimesh agree on every vertex
    mine, _, _ = load_normalized(truck)
    assert np.allclose(np.sort(mine.vertices, 0), np.sort(v, 0), atol=1e-6)


def test_a_skinned_mesh_loads_in_its_bind_pose_at_its_skeleton(tree):
    """The rest (bind) pose: the cylinder straight, 2 long along the Rig node's turned y axis
    from the Rig's origin, although the second joint's node bends it."""
    mesh = load_mesh(glb(tree, "rigged"))
    assert len(mesh.faces) == RIGGED_FACES
    a = np.radians(30.0)
    axis = np.array([-np.sin(a), np.cos(a), 0.0])
    along = (mesh.vertices - [0.4, -0.3, 0.1]) @ axis
    assert np.isclose(along.min(), 0.0, atol=1e-6) and np.isclose(along.max(), 2.0, atol=1e-6)
    radial = np.linalg.norm((mesh.vertices - [0.4, -0.3, 0.1]) - along[:, None] * axis, axis=1)
    assert radial.max() < 0.2 + 1e-6


@pytest.mark.parametrize("how", ["truncated", "not-a-glb", "bad-json"])
def test_a_broken_glb_is_an_input_error_naming_the_file(tmp_path, tree, how):
    data = glb(tree, "box").read_bytes()
    bad = tmp_path / "broken.glb"
    if how == "truncated":
        bad.write_bytes(data[:len(data) // 2])
    elif how == "not-a-glb":
        bad.write_bytes(b"PK\x03\x04" + data[4:])
    else:
        bad.write_bytes(data[:20] + b"{" * (struct.unpack_from("<I", data, 12)[0])
                        + data[20 + struct.unpack_from("<I", data, 12)[0]:])
    with pytest.raises(MeshError, match=r"broken\.glb: (truncated|not a GLB|unreadable glTF)"):
        load_mesh(bad)


def test_a_scene_above_the_face_limit_is_refused_before_it_loads(tree):
    with pytest.raises(MeshError, match=rf"{TRUCK_FACES} faces in the scene, above the limit "
                                        rf"of 1000"):
        load_mesh(glb(tree, "truck"), max_faces=1000)


def test_a_scene_above_the_simplify_limit_is_simplified_for_the_watertight_step(tree):
    truck = glb(tree, "truck")
    cfg = GeometryConfig(grid_resolution=48, sdf_points=2000, surface_points=1000,
                         iou_points=1000, gltf_face_limit=1000)
    arrays, attrs = compute_geometry(truck, cfg, seed=0, uid="t")
    assert attrs["source_faces"] == TRUCK_FACES and attrs["source_faces_simplified"] <= 1000
    _, center, scale = load_normalized(truck)    # the whole scene's frame, as rendered
    assert np.allclose(attrs["norm_center"], center) and attrs["norm_scale"] == scale
    # the watertight surface still wraps the whole scene: within the offset and one grid
    # cell of the full-resolution mesh everywhere
    full, _, _ = load_normalized(truck)
    d = unsigned_distance(full.vertices, full.faces, arrays["surface_points"])
    assert d.max() < attrs["watertight_offset"] + attrs["grid_spacing"]


def test_the_new_options_stay_out_of_existing_hashes():
    """Datasets built before these options keep their geometry and render keys."""
    assert not {"gltf_face_limit", "gltf_max_faces"} & set(_hash_view(BuildConfig().geometry))
    for name in ("basic", "lrbg", "abc-basic", "abc-lrbg"):
        assert not {"pbr", "alpha_threshold"} & set(_hash_view(load_scene(name).material))
    assert _hash_view(replace(load_scene("basic"), **{"material.alpha_threshold": 0.0})
                      .material)["alpha_threshold"] == 0
    assert "gltf_face_limit" in _hash_view(GeometryConfig(gltf_face_limit=5000))
    jitter = replace(load_scene("lrbg"), **{"material.pbr": "jitter"})
    assert _hash_view(jitter.material)["pbr"] == "jitter"


def test_the_static_copy_drops_animations_cameras_and_lights(tmp_path, tree):
    copy, warnings = write_static_copy(glb(tree, "truck"), tree, tmp_path)
    g, blob = read_gltf(copy)
    src, src_blob = read_gltf(glb(tree, "truck"))
    assert "animations" in src and "animations" not in g and not warnings
    assert blob[:len(src_blob)] == src_blob and g["nodes"] == src["nodes"]
    # a camera node and a mesh node no scene names (Blender would import both)
    g, blob = read_gltf(glb(tree, "box"))
    g["cameras"] = [{"type": "perspective", "perspective": {"yfov": 0.8, "znear": 0.1}}]
    g["nodes"] += [{"camera": 0, "translation": [0, 0, 5]}, {"mesh": 0, "translation": [9, 0, 0]}]
    g["scenes"][0]["nodes"].append(len(g["nodes"]) - 2)
    src = write_glb(tmp_path / "extra" / "box.glb", g, blob)
    copy, _ = write_static_copy(src, tmp_path, tmp_path / "b")
    g, _ = read_gltf(copy)
    assert "cameras" not in g and not any("camera" in n for n in g["nodes"])
    assert "mesh" not in g["nodes"][-1] and scene_faces(g) == 12
    assert np.allclose(load_mesh(src).bounds, load_mesh(glb(tree, "box")).bounds)  # unread


def test_gpu_instancing_places_and_counts_every_instance(tmp_path, tree):
    """EXT_mesh_gpu_instancing (Blender's importer reads it): three boxes along x from one
    node, counted before loading and placed by their own translations."""
    g, blob = read_gltf(glb(tree, "box"))
    view = len(g["bufferViews"])
    t = np.array([[0, 0, 0], [2, 0, 0], [4, 0, 0]], np.float32).tobytes()
    g["bufferViews"].append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(t)})
    g["accessors"].append({"bufferView": view, "componentType": 5126, "count": 3,
                           "type": "VEC3"})
    g["buffers"][0]["byteLength"] = len(blob) + len(t)
    g["extensionsUsed"] = ["EXT_mesh_gpu_instancing"]
    node = next(n for n in g["nodes"] if "mesh" in n)
    node["extensions"] = {"EXT_mesh_gpu_instancing": {
        "attributes": {"TRANSLATION": len(g["accessors"]) - 1}}}
    path = write_glb(tmp_path / "three.glb", g, blob + t)
    assert scene_faces(read_gltf(path)[0]) == 36
    mesh = load_mesh(path)
    assert len(mesh.faces) == 36
    assert np.allclose(mesh.bounds, [[-0.5, -0.5, -0.5], [4.5, 0.5, 0.5]])


# ----------------------------------------------------------------------------- renders
RES = 64


def worker_for(scene: str, res: int = RES, views: int = 2, azimuth=(0.0, 360.0),
               elevation=(-50.0, 50.0), **settings) -> RenderWorker:
    return RenderWorker(replace(load_scene(scene), **{"cycles.samples": 4, **settings}),
                        CameraConfig(resolution=res),
                        PoseConfig(dof=2, views=views, azimuth_range=azimuth,
                                   elevation_range=elevation),
                        device="cpu", timeout_s=300)


def job_for(path: Path, uid: str, root: Path) -> RenderJob:
    _, center, scale = load_normalized(path)
    return RenderJob(uid, str(path), str(root), tuple(center), scale, 0)


def assert_depth_on_mesh(r, path: Path, views: int = 2, tol: float = 0.01) -> None:
    mesh, _, _ = load_normalized(path)
    for v in range(views):
        assert r["mask"][v].sum() > 20, (path.name, v)
        assert ((r["depth"][v] > 0) == r["mask"][v]).all()
        pts = C.back_project(r["depth"][v], r["K"].astype(float),
                             r["world_to_camera"][v].astype(float))
        d = unsigned_distance(mesh.vertices, mesh.faces, pts)
        assert d.max() < tol, (path.name, v, d.max())


@pytest.fixture(scope="module")
def basic():
    w = worker_for("basic")
    yield w
    w.close()


@pytest.fixture(scope="module")
def lrbg():
    w = worker_for("lrbg")
    yield w
    w.close()


@pytest.mark.slow
@pytest.mark.parametrize("name", ["box", "truck", "alpha", "rigged"])
def test_depth_back_projects_onto_the_normalized_scene_mesh(basic, tree, name):
    assert_depth_on_mesh(basic.render(job_for(glb(tree, name), name, tree)), glb(tree, name))


@pytest.mark.slow
@pytest.mark.parametrize("path", KHRONOS_GLBS or [pytest.param(None, marks=pytest.mark.skip(
    reason=f"no Khronos sample assets at {KHRONOS}"))],
    ids=[p.parent.name + "/" + p.stem[:8] for p in KHRONOS_GLBS] or ["none"])
def test_khronos_sample_assets_load_and_render_onto_their_scene(basic, path):
    """The same checks on real exporters' files, where the developers' fixtures have them
    (``objaverse/glbs/<shard>/<uid>.glb`` under the fixtures folder)."""
    assert len(load_mesh(path).faces) == scene_faces(read_gltf(path)[0])
    assert_depth_on_mesh(basic.render(job_for(path, path.stem, KHRONOS)), path)


@pytest.mark.slow
def test_a_skinned_mesh_is_placed_by_its_skeleton_not_its_own_node(basic, tree, tmp_path):
    """glTF ignores a skinned mesh node's own transform (its joints place it), and so does
    Blender's importer: the rigged cylinder with a transform on its mesh node loads and
    renders where the unmoved one does, in its rest pose (straight: the bent joint's node
    transform is not applied)."""
    g, blob = read_gltf(glb(tree, "rigged"))
    node = next(n for n in g["nodes"] if "skin" in n)
    node["translation"] = [5.0, 0.0, 0.0]
    moved = write_glb(tmp_path / "moved.glb", g, blob)
    assert np.allclose(load_mesh(moved).bounds, load_mesh(glb(tree, "rigged")).bounds)
    assert_depth_on_mesh(basic.render(job_for(moved, "rigged", tmp_path)), moved)


@pytest.mark.slow
def test_every_part_of_a_multi_node_asset_appears(tree):
    # from its side (the truck is long along x): both axles show
    w = worker_for("basic", res=96, views=2, azimuth=(-15.0, 15.0), elevation=(0.0, 15.0))
    try:
        r = w.render(job_for(glb(tree, "truck"), "truck", tree))
    finally:
        w.close()
    parts = scene_parts(glb(tree, "truck"))
    # the body's three primitives (chassis, cabin, windows) and the two wheel instances
    assert sorted(len(m.faces) for m in parts.values()) == sorted(
        [*TRUCK_PARTS.values(), TRUCK_PARTS["wheel"]])
    hits = np.zeros(len(parts), int)
    for v in range(2):
        pts = C.back_project(r["depth"][v], r["K"].astype(float),
                             r["world_to_camera"][v].astype(float))
        near = np.stack([unsigned_distance(m.vertices, m.faces, pts) for m in parts.values()])
        hits += np.bincount(near.argmin(0)[near.min(0) < 0.005], minlength=len(parts))
    assert (hits > 20).all(), dict(zip(parts, hits))


def _planes(tree: Path, tmp_path: Path) -> Path:
    """The alpha asset's opaque, blend and mask test planes alone (the panel that stands
    behind them removed), so what alpha hides shows the background."""
    g, blob = read_gltf(glb(tree, "alpha"))
    names = [n.get("name") for n in g["nodes"]]
    root = next(n for n in g["nodes"] if n.get("children"))
    root["children"] = [names.index(k) for k in ("TestOpaque", "TestBlend", "TestMask")]
    return write_glb(tmp_path / "planes.glb", g, blob)


@pytest.mark.slow
def test_the_mask_follows_alpha_blend_and_clip(tree, tmp_path):
    path = _planes(tree, tmp_path)
    res = 160
    w = worker_for("basic", res=res, views=1, azimuth=(0.0, 0.0), elevation=(0.0, 0.0))
    try:
        r = w.render(job_for(path, "planes", tmp_path))
    finally:
        w.close()
    K, w2c = r["K"].astype(float), r["world_to_camera"][0].astype(float)
    mask, rgb = r["mask"][0], r["rgb"][0].astype(int)
    parts = scene_parts(path)
    assert sorted(parts) == ["TestBlend", "TestMask", "TestOpaque"]
    covered = {}
    for name, m in parts.items():
        ref = np.zeros((res, res), bool)
        uvz = C.project(m.vertices, K, w2c)
        for f in m.faces:
            rr, cc = polygon(uvz[f, 1] - 0.5, uvz[f, 0] - 0.5, shape=ref.shape)
            ref[rr, cc] = True
        inner = ndimage.binary_erosion(ref, iterations=2)
        assert inner.sum() > 100, name
        covered[name] = mask[inner].mean()
        if name != "TestOpaque":
            # where alpha hides the plane the pixel is the background (Basic: white), away
            # from the pixel filter's reach of what stays
            hidden = inner & ~ndimage.binary_dilation(mask, iterations=2)
            assert hidden.sum() > 20 and (rgb[hidden] >= 250).all(), name
    assert covered["TestOpaque"] == 1.0            # OPAQUE ignores the texture's alpha
    assert covered["TestBlend"] < 0.9 and covered["TestMask"] < 0.9, covered
    assert covered["TestBlend"] > 0.1 and covered["TestMask"] > 0.1, covered
    # alpha_threshold = 0: every surface enters the mask, whatever its alpha (the RGB still
    # shows the cut-outs)
    w = worker_for("basic", res=res, views=1, azimuth=(0.0, 0.0), elevation=(0.0, 0.0),
                   **{"material.alpha_threshold": 0.0})
    try:
        r0 = w.render(job_for(path, "planes", tmp_path))
    finally:
        w.close()
    assert (r0["mask"][0] >= mask).all() and r0["mask"][0].sum() > mask.sum() + 100
    assert np.abs(r0["rgb"][0].astype(int) - r["rgb"][0]).mean() < 3


@pytest.mark.slow
def test_a_textured_asset_shows_its_texture_and_basic_does_not(basic, lrbg, tree):
    """The box's texture is a checker of sky blue and green cells on white."""
    for w, textured in ((lrbg, True), (basic, False)):
        r = w.render(job_for(glb(tree, "box"), "box", tree))
        inner = ndimage.binary_erosion(r["mask"], structure=np.ones((1, 3, 3), bool))
        px = r["rgb"][inner].astype(int)
        blue = (px[:, 2] > px[:, 0] + 40).sum()
        green = ((px[:, 1] > px[:, 0] + 30) & (px[:, 1] > px[:, 2] + 10)).sum()
        if textured:
            assert blue > 20 and green > 20, (blue, green)
        else:
            assert blue == 0 and green == 0, (blue, green)


@pytest.mark.slow
def test_emission_is_kept(lrbg, tree):
    """The same box (same uid: same views and lamps) with its texture also emissive."""
    plain = lrbg.render(job_for(glb(tree, "box"), "box", tree))
    lit = lrbg.render(job_for(glb(tree, "emissive"), "box", tree))
    assert (plain["mask"] == lit["mask"]).all()
    m = plain["mask"]
    assert lit["rgb"][m].mean() > plain["rgb"][m].mean() + 15


@pytest.mark.slow
def test_normal_maps_shape_the_shading_and_the_normal_pass(tree, tmp_path):
    """The alpha asset's panel has a normal map: without it (the same file with
    normalTexture removed) the normal pass changes on the panel and nowhere else."""
    src = glb(tree, "alpha")
    g, blob = read_gltf(src)
    assert sum("normalTexture" in m for m in g["materials"]) == 1
    for m in g["materials"]:
        m.pop("normalTexture", None)
    flat = write_glb(tmp_path / "flat.glb", g, blob)
    _, center, scale = load_normalized(src)
    w = worker_for("basic", res=96, views=2, azimuth=(-20.0, 20.0), elevation=(0.0, 20.0))
    try:
        a = w.render(job_for(src, "alpha", tree))
        b = w.render(RenderJob("alpha", str(flat), str(tmp_path), tuple(center), scale, 0))
    finally:
        w.close()
    assert (a["mask"] == b["mask"]).all()
    panel = scene_parts(src)["Panel"]
    changed = []
    for v in range(2):
        m = a["mask"][v]
        pts = C.back_project(a["depth"][v], a["K"].astype(float),
                             a["world_to_camera"][v].astype(float))
        on_panel = np.zeros(m.shape, bool)
        on_panel[m] = unsigned_distance(panel.vertices, panel.faces, pts) < 1e-3
        assert on_panel.sum() > 100
        cos = np.ones(m.shape)
        cos[m] = np.sum(a["normal"][v][m].astype(float) * b["normal"][v][m].astype(float), 1)
        bent = cos < np.cos(np.radians(3))
        # the planes in front, a pixel away from every panel pixel (out of the pixel
        # filter's reach of the panel's normals)
        planes = m & ~ndimage.binary_dilation(on_panel)
        assert planes.sum() > 50
        changed.append((bent[on_panel].mean(), bent[m & ~on_panel].mean(), bent[planes].mean()))
    # the planes change only where a pixel's filter reaches the panel
    assert all(on > 0.5 and off < on / 3 and far < 0.02 for on, off, far in changed), changed


@pytest.mark.slow
def test_a_broken_glb_fails_as_input_and_the_build_goes_on(tmp_path, tree):
    src, tree = tree, objaverse_tree_of(tree, tmp_path / "objaverse", "box")
    bad = tree / "glbs" / "000-002" / ("e" * 32 + ".glb")
    bad.parent.mkdir(parents=True)
    bad.write_bytes(glb(src, "truck").read_bytes()[:5000])
    cats = tmp_path / "lvis.json"
    cats.write_text(json.dumps({"box": [UID["box"]], "truck": ["e" * 32]}))
    out = tmp_path / "out"
    r = CliRunner().invoke(main, [
        "build", str(tree), "--out", str(out), "--source", "objaverse", "--categories",
        str(cats), "--scene", "basic", "--views", "2", "--resolution", "32", "--samples", "2",
        "--grid-resolution", "48", "--sdf-points", "1000", "--surface-points", "500",
        "--iou-points", "500", "--workers", "1", "--subset", "all"])
    assert r.exit_code == 1, r.output
    fails = [json.loads(line) for line in (out / "failures.jsonl").read_text().splitlines()]
    # both stages read the file; each records an input failure naming it
    assert sorted((f["uid"], f["stage"], f["class"]) for f in fails) == [
        ("e" * 32, "geometry", "input"), ("e" * 32, "render:basic", "input")]
    assert all("000-002/" + "e" * 32 + ".glb: truncated" in f["error"] for f in fails)
    ds = open_dataset(out)
    assert ds.uids == [UID["box"]] and ds.info(UID["box"])["category"] == "box"
    assert ds.scenes == ["basic"] and verify_dataset(out) == []


@pytest.mark.slow
def test_a_gltf_with_external_files_in_a_folder_source_renders_its_texture(tmp_path, tree):
    """The folder source's .gltf: JSON beside its .bin and image files, found through the
    static copy's absolute paths; a file outside the root is refused with a warning."""
    g, blob = read_gltf(glb(tree, "box"))
    root = tmp_path / "root"
    (root / "boxes").mkdir(parents=True)
    image = g["images"][0]
    view = g["bufferViews"][image.pop("bufferView")]
    png = blob[view.get("byteOffset", 0):view.get("byteOffset", 0) + view["byteLength"]]
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    (root / "boxes" / "checker texture.png").write_bytes(png)
    image["uri"] = "checker%20texture.png"
    image.pop("mimeType", None)
    (root / "boxes" / "box.bin").write_bytes(blob)
    g["buffers"] = [{"uri": "box.bin", "byteLength": len(blob)}]
    (root / "boxes" / "box.gltf").write_text(json.dumps(g))
    recs = discover(root, "folder")
    assert [(r.category, r.rel_path) for r in recs] == [("boxes", "boxes/box.gltf")]
    w = worker_for("lrbg")
    try:
        r = w.render(job_for(recs[0].path, "box", root))
        px = r["rgb"][r["mask"]].astype(int)
        assert (px[:, 2] > px[:, 0] + 40).sum() > 20           # the checker's sky blue
        assert_depth_on_mesh(r, recs[0].path, views=1)
    finally:
        w.close()
    # the texture moved outside the root: refused, never handed to Blender
    outside = tmp_path / "checker.png"
    (root / "boxes" / "checker texture.png").rename(outside)
    g["images"][0]["uri"] = "../../checker.png"
    (root / "boxes" / "box.gltf").write_text(json.dumps(g))
    copy, warnings = write_static_copy(root / "boxes" / "box.gltf", root, tmp_path / "copy")
    assert len(warnings) == 1 and "leads outside the dataset root" in warnings[0]
    assert "uri" not in read_gltf(copy)[0]["images"][0]


@pytest.mark.slow
def test_the_report_shows_gltf_objects_with_their_source_scene(tmp_path, tree):
    tree = objaverse_tree_of(tree, tmp_path / "objaverse", "truck")
    out = tmp_path / "out"
    r = CliRunner().invoke(main, [
        "build", str(tree), "--out", str(out), "--source", "objaverse", "--scene", "basic",
        "--views", "1", "--resolution", "32", "--samples", "2", "--grid-resolution", "48",
        "--sdf-points", "1000", "--surface-points", "500", "--iou-points", "500",
        "--workers", "1", "--subset", "all"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(main, ["report", str(out), "--out", str(tmp_path / "rep"),
                                  "--workers", "1"])
    assert r.exit_code == 0, r.output
    page = (tmp_path / "rep" / "objects" / f"{UID['truck']}.html").read_text()
    assert f"source {TRUCK_FACES:,} of {TRUCK_FACES:,}" in page and "unreadable" not in page
