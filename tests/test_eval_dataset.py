"""Evaluation against datasets on disk: `shapegen floor`, a mesh against a dataset object, and
the visible / occluded split of a stored view."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from shapegen_data.camera import look_at
from shapegen_data.cli import main
from shapegen_data.eval import score_against_object, score_view_parts
from shapegen_data.eval.volume import sample_near_surface
from shapegen_data.geometry.sdf import contains, signed_distance
from shapegen_data.geometry.surface import sample_surface
from shapegen_data.shards import open_dataset
from shapegen_data.shards.index import DatasetState
from shapegen_data.shards.writer import ShardWriter

RADIUS = 0.4
SIZE, FOCAL = 64, 100.0


def _meshes():
    s = trimesh.creation.icosphere(subdivisions=4, radius=RADIUS)
    b = trimesh.creation.box(extents=(1.0, 0.5, 0.3))
    return {"sphere": (np.asarray(s.vertices), np.asarray(s.faces)),
            "box": (np.asarray(b.vertices), np.asarray(b.faces))}


def _geometry(v, f, rng):
    pts, nrm = sample_surface(v, f, 20_000, rng)
    sdf_pts = sample_near_surface(v, f, 4000, rng)
    iou_pts = rng.uniform(-0.6, 0.6, (2000, 3))
    return {"sdf_points": sdf_pts.astype(np.float32),
            "sdf_values": signed_distance(v, f, sdf_pts).astype(np.float32),
            "surface_points": pts.astype(np.float32), "surface_normals": nrm.astype(np.float32),
            "iou_points": iou_pts.astype(np.float32), "iou_occupancy": contains(v, f, iou_pts),
            "mesh_vertices": v.astype(np.float32), "mesh_faces": f.astype(np.int32)}


def _sphere_render(views=((30.0, 20.0), (200.0, -35.0))):
    """Analytic renders of the sphere (planar depth, 0 off the object)."""
    K = np.array([[FOCAL, 0, SIZE / 2], [0, FOCAL, SIZE / 2], [0, 0, 1.0]])
    r, c = np.mgrid[0:SIZE, 0:SIZE]
    rays = np.stack([c + 0.5, r + 0.5, np.ones_like(c, dtype=float)], -1) @ np.linalg.inv(K).T
    depths, w2cs = [], []
    for az, el in views:
        w2c = look_at(az, el, 2.2)
        centre = w2c[:3, 3]
        a = (rays ** 2).sum(-1)
        b = -2 * rays @ centre
        disc = b * b - 4 * a * (centre @ centre - RADIUS ** 2)
        t = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0.0)
        depths.append(t * rays[..., 2])
        w2cs.append(w2c)
    depth = np.asarray(depths, dtype=np.float32)
    n = len(views)
    return {"rgb": np.zeros((n, SIZE, SIZE, 3), np.uint8), "depth": depth,
            "normal": np.zeros((n, SIZE, SIZE, 3), np.float16), "mask": depth > 0,
            "K": K.astype(np.float32), "world_to_camera": np.asarray(w2cs, np.float32),
            "azimuth": np.float32([v[0] for v in views]),
            "elevation": np.float32([v[1] for v in views]),
            "object_rotation": np.eye(3, dtype=np.float32)}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    rng = np.random.default_rng(0)
    out = tmp_path_factory.mktemp("evalds") / "ds"
    geo = {u: _geometry(v, f, rng) for u, (v, f) in _meshes().items()}
    ren = {"sphere": _sphere_render()}
    with DatasetState(out) as st:
        for kind, data, rel in [("geometry", geo, "geometry/shard-00000.h5"),
                                ("render", ren, "renders/basic/shard-00000.h5")]:
            w = ShardWriter(out / rel, kind=kind, key="k", per_view=kind == "render")
            for uid, arrays in data.items():
                w.add(uid, arrays, {"dataset": "test", "category": "c"})
            entry = w.close()
            entry["path"] = rel
            st.add_shard(entry)
        for uid in geo:
            st.objects[uid] = {"split": "test", "geometry": "geometry/shard-00000.h5",
                               "renders": {"basic": "renders/basic/shard-00000.h5"}
                               if uid in ren else {}}
        st.index["renders"]["basic"] = {"scene": {}, "scene_hash": ""}
        st.save()
    return out


def test_floor_cli_json_and_plot(dataset, tmp_path):
    png = tmp_path / "floor.png"
    r = CliRunner().invoke(main, ["floor", str(dataset), "--samples", "1000,8000",
                                  "--plot", str(png), "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert list(out) == ["floor"] and sorted(out["floor"]) == ["1000", "8000"]
    keys = {"fs@0.5", "fs@1", "fs@2", "fs@5", "fs@10", "fs@20", "cd", "nc"}
    for level in out["floor"].values():
        assert set(level) == {"mean", "worst"}
        assert set(level["mean"]) == keys == set(level["worst"])
    lo, hi = out["floor"]["1000"], out["floor"]["8000"]
    assert hi["mean"]["fs@1"] > lo["mean"]["fs@1"] and hi["mean"]["cd"] < lo["mean"]["cd"]
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_floor_cli_text_limit_and_bad_input(dataset, tmp_path):
    r = CliRunner().invoke(main, ["floor", str(dataset), "--samples", "500", "--limit", "1"])
    assert r.exit_code == 0, r.output
    assert "1 object(s)" in r.stdout and "worst" in r.stdout
    r = CliRunner().invoke(main, ["floor", str(tmp_path / "nowhere")])
    assert r.exit_code == 2
    r = CliRunner().invoke(main, ["floor", str(dataset), "--samples", "10,-3"])
    assert r.exit_code == 2


def test_mesh_against_a_stored_object(dataset):
    v, f = _meshes()["box"]
    ds = open_dataset(dataset)
    g = ds.geometry("box")
    kw = dict(pred_points=30_000, iou_points=30_000)
    same = score_against_object(v, f, g, uid="box", **kw)
    assert same["fs@2"] > 0.99 and same["iou_near"] > 0.98 and same["iou_uniform"] > 0.98
    thinner = score_against_object(v * [1, 1, 0.8], f, g, uid="box", **kw)
    assert thinner["iou_uniform"] == pytest.approx(0.8, abs=0.03)
    assert thinner["iou_near"] < thinner["iou_uniform"] < same["iou_uniform"]


def test_visible_and_occluded_parts_of_a_stored_view(dataset):
    v, f = _meshes()["sphere"]
    ds = open_dataset(dataset)
    g = ds.geometry("sphere")
    for i in range(2):
        view = ds.view("sphere", "basic", i)
        parts = score_view_parts(v, f, g, view, pred_points=40_000, uid="sphere")
        assert 0.3 < parts["visible"]["fraction"] < 0.5
        for name in ("visible", "occluded", "all"):
            assert parts[name]["fs@2"] > 0.99, name
    # a prediction of the visible half only misses the occluded part
    view = ds.view("sphere", "basic", 0)
    cam = np.linalg.inv(view["world_to_camera"].astype(np.float64))[:3, 3]
    centroids = v[f].mean(1)
    front = f[((cam - centroids) * centroids).sum(1) > 0]
    parts = score_view_parts(v, front, g, view, pred_points=40_000, uid="sphere")
    assert parts["visible"]["recall@2"] > 0.97 and parts["occluded"]["recall@2"] < 0.15
