"""Evaluation: metrics in the paper's and Occupancy Networks' conventions, empty predictions,
the visible / occluded split, the sampling floor and the `metrics` command line."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from conftest import ABC

from shapegen_data.camera import look_at
from shapegen_data.cli import main
from shapegen_data.eval import (DEFAULT_THRESHOLDS, EmptyPredictionWarning, floor_summary,
                                is_watertight, parse_thresholds, plot_floor,
                                sample_near_surface, sampling_floor, score_against_object,
                                score_meshes, score_point_clouds, score_visible_occluded,
                                threshold_key, visible_mask)
from shapegen_data.geometry.normalize import load_normalized
from shapegen_data.geometry.sdf import signed_distance
from shapegen_data.geometry.surface import sample_surface, sample_surface_unordered

SQRT3 = math.sqrt(3.0)
FS_KEYS = ["fs@0.5", "fs@1", "fs@2", "fs@5", "fs@10", "fs@20"]
ABC_PART = ABC / "abc_0000_obj_v00/00000005/00000005_d4fe04f0f5f84b52bd4f10e4_trimesh_000.obj"


@pytest.fixture(scope="module")
def abc_part():
    path = ABC_PART
    if not path.is_file():
        pytest.skip(f"fixture {path} not found")
    mesh, _, _ = load_normalized(path)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def sphere(radius=0.5, subdivisions=4):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(s.vertices), np.asarray(s.faces)


# --------------------------------------------------------------------------- a simple reference
def reference_metrics(pred, gt, pred_n, gt_n, thresholds):
    """Brute force over the full distance matrix, written from the paper's formulas."""
    dist = np.sqrt(((pred[:, None, :] - gt[None, :, :]) ** 2).sum(-1))  # (N, M)
    acc_i, comp_i = dist.argmin(1), dist.argmin(0)
    acc, comp = dist.min(1), dist.min(0)
    un_p = pred_n / np.linalg.norm(pred_n, axis=1, keepdims=True)
    un_g = gt_n / np.linalg.norm(gt_n, axis=1, keepdims=True)
    out = {"cd": acc.mean() + comp.mean(),
           "cd_occnet": 0.5 * (acc.mean() + comp.mean()),
           "cd_l2": 0.5 * ((acc ** 2).mean() + (comp ** 2).mean()),
           "nc": 0.5 * (np.abs((un_p * un_g[acc_i]).sum(1)).mean()
                        + np.abs((un_g * un_p[comp_i]).sum(1)).mean())}
    for t in thresholds:
        p = sum(1 for d in acc if d < t) / len(acc)
        r = sum(1 for d in comp if d < t) / len(comp)
        out[f"p{t}"], out[f"r{t}"] = p, r
        out[f"f{t}"] = 0.0 if p + r == 0 else 2 * p * r / (p + r)
    return out


def test_threshold_keys_and_parsing():
    assert [threshold_key(t) for t in DEFAULT_THRESHOLDS] == FS_KEYS
    assert threshold_key(0.015, "recall") == "recall@1.5"
    assert parse_thresholds("0.5, 1,20%") == pytest.approx((0.005, 0.01, 0.2))
    assert parse_thresholds(None) == DEFAULT_THRESHOLDS
    with pytest.raises(ValueError):
        parse_thresholds("1,-2")


def test_unordered_sampler_draws_area_uniform_points_on_the_faces():
    """The metrics' sampler: float32 points on their faces with unit face normals, each
    face's count as its area's share (a chi-square test), zero-area faces never drawn."""
    v, f = sphere(0.5, 2)
    v = v * [1.0, 0.6, 1.3]  # faces of unequal areas
    f = np.concatenate([f, [[0, 0, 1], [2, 2, 2]]])  # two zero-area faces, last one too
    n = 200_000
    p, pn = sample_surface_unordered(v, f, n, np.random.default_rng(3))
    assert p.shape == pn.shape == (n, 3) and p.dtype == pn.dtype == np.float32
    tri = trimesh.Trimesh(v, f, process=False)
    np.testing.assert_allclose(np.linalg.norm(pn, axis=1), 1.0, atol=1e-6)
    # on an ellipsoid every face has its own normal: the normal names the point's face
    from scipy.spatial import cKDTree
    live = tri.area_faces > 0
    ids = np.flatnonzero(live)
    gap, k = cKDTree(tri.face_normals[live]).query(pn)
    assert gap.max() < 1e-5
    face = ids[k]
    bary = trimesh.triangles.points_to_barycentric(tri.triangles[face], p.astype(np.float64))
    assert bary.min() > -1e-5  # inside its face
    plane = np.einsum("ij,ij->i", p - tri.triangles[face][:, 0], tri.face_normals[face])
    assert np.abs(plane).max() < 1e-6  # on its plane (float32 rounding)
    counts = np.bincount(face, minlength=len(f))
    assert counts[~live].sum() == 0
    expected = n * tri.area_faces[live] / tri.area_faces.sum()
    chi2 = ((counts[live] - expected) ** 2 / expected).sum()
    dof = live.sum() - 1
    assert chi2 < dof + 5 * np.sqrt(2 * dof)  # far inside the tail of chi-square(dof)
    same = sample_surface_unordered(v, f, n, np.random.default_rng(3))
    assert np.array_equal(same[0], p)  # seeded: the same draws
    assert sample_surface_unordered(v, f, 0, np.random.default_rng(0))[0].shape == (0, 3)


def test_identical_meshes_fs1_at_paper_sampling(abc_part):
    v, f = abc_part
    s = score_meshes(v, f, v, f, pred_points=300_000, gt_points=100_000, compute_iou=False)
    assert s["fs@1"] >= 0.99
    assert s["fs@2"] >= 0.999 and s["cd"] < 0.006 and s["nc"] > 0.97
    assert "iou" not in s


def test_identical_points_score_perfectly():
    rng = np.random.default_rng(1)
    p = rng.random((500, 3))
    n = rng.normal(size=(500, 3))
    s = score_point_clouds(p, p, n, -n)  # flipped normals count as consistent (|n.n|)
    assert s["cd"] == 0 and s["nc"] == pytest.approx(1.0)
    assert all(s[k] == 1.0 for k in FS_KEYS)


@pytest.mark.parametrize("change", ["translate", "scale"])
def test_known_transform_matches_simple_implementation(change):
    v, f = sphere(0.4, 3)
    moved = v + [0.013, -0.004, 0.0] if change == "translate" else v * 1.05
    rng = np.random.default_rng(7)
    gt, gt_n = sample_surface(v, f, 1200, rng)
    pred, pred_n = sample_surface(moved, f, 2500, rng)
    ts = DEFAULT_THRESHOLDS + (0.015,)
    ref = reference_metrics(pred, gt, pred_n, gt_n, ts)
    ours = score_point_clouds(pred, gt, pred_n, gt_n, thresholds=ts)
    occ = score_point_clouds(pred, gt, pred_n, gt_n, thresholds=ts, convention="occnet")
    assert ours["cd"] == pytest.approx(ref["cd"], rel=1e-10)
    assert ours["nc"] == pytest.approx(ref["nc"], rel=1e-10)
    assert occ["cd_l2"] == pytest.approx(ref["cd_l2"], rel=1e-10)
    for t in ts:
        assert ours[threshold_key(t)] == pytest.approx(ref[f"f{t}"], abs=1e-12)
        assert ours[threshold_key(t, "precision")] == pytest.approx(ref[f"p{t}"], abs=1e-12)
        assert ours[threshold_key(t, "recall")] == pytest.approx(ref[f"r{t}"], abs=1e-12)
    # the change is visible at the small thresholds and gone at the large ones
    assert ours["fs@0.5"] < ours["fs@2"] < 1.0 and ours["fs@10"] == 1.0


def test_scaled_sphere_gives_the_radial_gap():
    v, f = sphere(0.5, 5)
    s = score_meshes(v * 1.1, f, v, f, pred_points=100_000, gt_points=50_000,
                     iou_points=50_000)
    # concentric spheres 0.05 apart: every nearest distance is about 0.05 each way
    assert s["cd"] == pytest.approx(0.1, abs=0.004)
    assert s["fs@2"] == 0.0 and s["fs@10"] == 1.0
    assert s["iou_uniform"] == pytest.approx(1 / 1.1 ** 3, abs=0.015)
    assert 0 < s["iou_near"] < s["iou_uniform"]  # near-surface IoU is the stricter one


def test_occnet_cd_is_half_the_paper_cd_on_the_same_points():
    rng = np.random.default_rng(3)
    v, f = sphere(0.45, 3)
    gt, gt_n = sample_surface(v, f, 4000, rng)
    pred, pred_n = sample_surface(v * 0.97 + 0.01, f, 9000, rng)
    paper = score_point_clouds(pred, gt, pred_n, gt_n)
    occ = score_point_clouds(pred, gt, pred_n, gt_n, convention="occnet")
    assert paper["cd"] > 0.01
    assert occ["cd"] == pytest.approx(paper["cd"] / 2, rel=1e-12)
    assert all(occ[k] == paper[k] for k in FS_KEYS + ["nc"])


def test_occnet_iou_is_uniform_and_paper_iou_is_near_surface():
    v, f = sphere(0.5, 3)
    kw = dict(pred_points=5000, gt_points=5000, iou_points=20_000)
    paper = score_meshes(v * 0.95, f, v, f, **kw)
    occ = score_meshes(v * 0.95, f, v, f, convention="occnet", **kw)
    assert paper["iou"] == paper["iou_near"] and occ["iou"] == occ["iou_uniform"]
    assert paper["iou"] < occ["iou"]


@pytest.mark.parametrize("broken", ["no_faces", "nan_vertices", "zero_area"])
@pytest.mark.parametrize("convention", ["paper", "occnet"])
def test_empty_or_broken_prediction_scores_as_original(broken, convention):
    v, f = sphere(0.5, 2)
    if broken == "no_faces":
        pv, pf = np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    elif broken == "nan_vertices":
        pv, pf = v.copy(), f
        pv[3] = np.nan
    else:
        pv, pf = np.zeros((3, 3)), np.array([[0, 1, 2]])
    with pytest.warns(EmptyPredictionWarning):
        s = score_meshes(pv, pf, v, f, pred_points=1000, gt_points=1000, iou_points=1000,
                         convention=convention)
    assert s["cd"] == pytest.approx(2 * SQRT3 if convention == "paper" else SQRT3)
    assert s["nc"] == -1 and s["iou"] == 0  # NC -1 as the original and OccNet
    assert all(s[k] == 0 for k in FS_KEYS)
    assert all(s[f"precision@{k[3:]}"] == 0 and s[f"recall@{k[3:]}"] == 0 for k in FS_KEYS)


def test_empty_point_cloud_warns_not_raises():
    gt = np.random.default_rng(0).random((10, 3))
    with pytest.warns(EmptyPredictionWarning):
        s = score_point_clouds(np.zeros((0, 3)), gt)
    assert s["cd"] == pytest.approx(2 * SQRT3) and s["fs@1"] == 0


def test_watertight_check():
    v, f = sphere(0.5, 2)
    assert is_watertight(v, f)
    assert not is_watertight(v, f[:-3])
    # a mesh split at seams (duplicated vertices) is still closed
    split_v = v[f.reshape(-1)]
    assert is_watertight(split_v, np.arange(len(split_v)).reshape(-1, 3))


# --------------------------------------------------------------------------- dataset objects
def _geometry_of(v, f, rng):
    pts, nrm = sample_surface(v, f, 20_000, rng)
    sdf_pts = sample_near_surface(v, f, 5000, rng)
    return {"surface_points": pts.astype(np.float32), "surface_normals": nrm.astype(np.float32),
            "mesh_vertices": v.astype(np.float32), "mesh_faces": f.astype(np.int32),
            "sdf_points": sdf_pts.astype(np.float32),
            "sdf_values": signed_distance(v, f, sdf_pts).astype(np.float32)}


def test_score_against_object_and_its_frames():
    box = trimesh.creation.box(extents=(1.0, 0.6, 0.4))
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    g = _geometry_of(v, f, np.random.default_rng(5))
    kw = dict(pred_points=30_000, iou_points=5000)
    same = score_against_object(v, f, g, **kw)
    assert same["fs@2"] > 0.99 and same["iou_near"] > 0.98 and same["iou_uniform"] > 0.98

    rot = trimesh.transformations.rotation_matrix(0.7, [0.3, 1.0, 0.2])
    rv = v @ rot[:3, :3].T
    framed = score_against_object(rv, f, g, object_to_pred=rot, **kw)
    unframed = score_against_object(rv, f, g, **kw)
    assert framed["fs@2"] > 0.99 and framed["iou"] > 0.98 and framed["nc"] > 0.98
    assert unframed["fs@2"] < 0.6 and unframed["iou"] < 0.8


# --------------------------------------------------------------------------- visible / occluded
def _first_hit(origin, dirs, centre, radius):
    """Smallest t > 0 with |origin + t dirs - centre| = radius, inf where the ray misses."""
    oc = origin - centre
    a = (dirs ** 2).sum(-1)
    b = 2 * dirs @ oc
    disc = b * b - 4 * a * (oc @ oc - radius ** 2)
    root = np.sqrt(np.maximum(disc, 0))
    t1, t2 = (-b - root) / (2 * a), (-b + root) / (2 * a)
    t = np.where(t1 > 1e-9, t1, np.where(t2 > 1e-9, t2, np.inf))
    return np.where(disc >= 0, t, np.inf)


def _two_sphere_scene(az=30.0, el=20.0, size=256, f=400.0):
    """Analytic planar depth of two spheres (one partly hiding the other) and the camera."""
    K = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])
    w2c = look_at(az, el, 2.2)
    cam = np.linalg.inv(w2c)[:3, 3]
    back = -0.4 * cam / np.linalg.norm(cam) + 0.3 * np.linalg.inv(w2c)[:3, 0]
    spheres = [(np.zeros(3), 0.3), (back, 0.22)]
    r, c = np.mgrid[0:size, 0:size]
    rays = np.stack([c + 0.5, r + 0.5, np.ones_like(c, dtype=float)], -1) @ np.linalg.inv(K).T
    t = np.min([_first_hit(np.zeros(3), rays, w2c[:3, :3] @ s + w2c[:3, 3], rad)
                for s, rad in spheres], axis=0)
    depth = np.where(np.isfinite(t), t * rays[..., 2], 0.0)  # planar depth = t * ray z
    return depth, K, w2c, cam, spheres


def _points_on(spheres, n, rng):
    pts, nrm = [], []
    for s, rad in spheres:
        u = rng.normal(size=(n, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        pts.append(s + rad * u)
        nrm.append(u)
    return np.concatenate(pts), np.concatenate(nrm)


def test_visible_split_matches_geometry_and_separates_parts():
    depth, K, w2c, cam, spheres = _two_sphere_scene()
    rng = np.random.default_rng(11)
    g, gn = _points_on(spheres, 20_000, rng)
    facing = ((cam - g) * gn).sum(1) > 0
    hidden = np.zeros(len(g), dtype=bool)
    for s, rad in spheres:  # does the segment camera -> point cross a sphere first?
        t = _first_hit(cam, g - cam, s, rad)
        hidden |= t < 1 - 1e-6
    truth = facing & ~hidden
    assert (facing & hidden).mean() > 0.05  # the scene really has occlusion by another part

    with_normals = visible_mask(g, depth, K, w2c, normals=gn)
    depth_only = visible_mask(g, depth, K, w2c)
    assert (with_normals == truth).mean() > 0.995
    assert (depth_only == truth).mean() > 0.95
    assert depth_only[facing & hidden].mean() < 0.05  # hidden by the front sphere

    # a prediction of the visible surface only: visible part fine, occluded part missed
    p, pn = _points_on(spheres, 30_000, rng)
    keep = ((cam - p) * pn).sum(1) > 0
    for s, rad in spheres:
        keep &= ~(_first_hit(cam, p - cam, s, rad) < 1 - 1e-6)
    parts = score_visible_occluded(p[keep], pn[keep], g, gn, with_normals)
    assert parts["visible"]["recall@1"] > 0.97 and parts["visible"]["fs@1"] > 0.95
    assert parts["occluded"]["recall@1"] < 0.1
    assert parts["all"]["recall@1"] == pytest.approx(with_normals.mean(), abs=0.03)
    assert parts["visible"]["fraction"] + parts["occluded"]["fraction"] == pytest.approx(1)


# --------------------------------------------------------------------------- sampling floor
def test_floor_rises_with_n_and_summary_has_contract_form(abc_part, tmp_path):
    v, f = abc_part
    sv, sf = sphere(0.5, 3)
    result = sampling_floor([("abc", v, f), ("sphere", sv, sf)], samples=(1000, 10_000),
                            seed=0)
    assert result.fscore.shape[:2] == (2, 2)
    s = floor_summary(result)
    assert list(s) == ["floor"] and list(s["floor"]) == ["1000", "10000"]
    lo, hi = s["floor"]["1000"], s["floor"]["10000"]
    assert set(lo["mean"]) == set(FS_KEYS) | {"cd", "nc"} == set(lo["worst"])
    assert hi["mean"]["fs@1"] > lo["mean"]["fs@1"] + 0.05
    assert hi["worst"]["fs@1"] > lo["worst"]["fs@1"]
    assert hi["mean"]["cd"] < lo["mean"]["cd"] and hi["mean"]["nc"] > lo["mean"]["nc"]
    for level in (lo, hi):
        assert level["worst"]["fs@1"] <= level["mean"]["fs@1"] <= 1
        assert level["worst"]["cd"] >= level["mean"]["cd"] > 0
        assert level["mean"]["fs@20"] == 1.0
    # F-score never falls as the threshold grows
    assert np.all(np.diff(result.fscore, axis=2) >= 0)
    # the same seed gives the same floor, whatever the order of the objects
    again = sampling_floor([("sphere", sv, sf)], samples=(1000,), seed=0)
    assert again.cd[0, 0] == result.cd[1, 0]
    png = plot_floor(result, tmp_path / "floor.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# --------------------------------------------------------------------------- command line
def _write(tmp_path, name, v, f):
    path = tmp_path / name
    trimesh.Trimesh(v, f, process=False).export(path)
    return path


def test_metrics_cli_json(tmp_path):
    v, f = sphere(0.5, 3)
    gt = _write(tmp_path, "gt.obj", v, f)
    pred = _write(tmp_path, "pred.obj", v * 0.9, f)
    r = CliRunner().invoke(main, ["metrics", str(pred), str(gt), "--pred-points", "20000",
                                  "--gt-points", "10000", "--json"])
    assert r.exit_code == 0, r.output
    lines = [ln for ln in r.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1
    out = json.loads(lines[0])
    for k in ["cd", "nc", "iou"] + FS_KEYS:
        assert isinstance(out[k], float), k
    assert out["cd"] == pytest.approx(0.1, abs=0.01)  # radii 0.5 and 0.45
    assert out["iou_uniform"] == pytest.approx(0.9 ** 3, abs=0.02)

    r = CliRunner().invoke(main, ["metrics", str(pred), str(gt), "--pred-points", "5000",
                                  "--gt-points", "5000", "--iou-points", "5000",
                                  "--thresholds", "1,3", "--convention", "occnet", "--json"])
    out = json.loads(r.stdout)
    assert "fs@3" in out and "fs@0.5" not in out and out["convention"] == "occnet"


def test_metrics_cli_open_gt_empty_pred_and_bad_paths(tmp_path):
    v, f = sphere(0.5, 2)
    gt_open = _write(tmp_path, "open.obj", v, f[:-5])
    pred = _write(tmp_path, "pred.obj", v, f)
    r = CliRunner().invoke(main, ["metrics", str(pred), str(gt_open), "--pred-points", "3000",
                                  "--gt-points", "3000", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["iou"] is None  # not watertight: no IoU

    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing\n")
    gt = _write(tmp_path, "gt.obj", v, f)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = CliRunner().invoke(main, ["metrics", str(empty), str(gt), "--pred-points", "1000",
                                      "--gt-points", "1000", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["cd"] == pytest.approx(2 * SQRT3) and out["fs@1"] == 0 and out["iou"] == 0

    r = CliRunner().invoke(main, ["metrics", str(tmp_path / "missing.obj"), str(gt)])
    assert r.exit_code == 2 and "not found" in r.output


def test_metrics_paper_iou_is_on_the_original_strata_of_the_gt(tmp_path):
    """`metrics PRED GT`: the paper IoU on the original's 32,768 grid strata drawn from the
    ground truth's signed distances (inside <= 0), the prediction inside by its own test;
    checked against the same strata scored in the test with analytic spheres."""
    from shapegen_data.eval.volume import original_strata
    from shapegen_data.seeding import rng_for
    v, f = sphere(0.45, 4)
    gt = _write(tmp_path, "gt.obj", v, f)
    pred = _write(tmp_path, "pred.obj", v * (0.35 / 0.45) + [0.05, 0, 0], f)
    r = CliRunner().invoke(main, ["metrics", str(pred), str(gt), "--pred-points", "5000",
                                  "--gt-points", "5000", "--iou-points", "2000", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    pts, sdf = original_strata(v, f, rng_for(0, "pred.obj", "metrics", "iou_near"))
    assert len(pts) == 32768
    # the subdivided spheres are within 0.2 % of their radii: count with analytic insides,
    # leaving out the few strata within that band of either surface
    r_pred = np.linalg.norm(pts - [0.05, 0, 0], axis=1)
    band = (np.abs(r_pred - 0.35) < 2e-3) | (np.abs(sdf) < 2e-3)
    a, b = (r_pred < 0.35)[~band], (sdf <= 0)[~band]
    want = (a & b).sum() / (a | b).sum()
    assert out["iou"] == out["iou_near"]
    assert out["iou"] == pytest.approx(want, abs=0.01)
    # the strata crowd the surfaces, so they are stricter than uniform points ((0.35/0.45)^3)
    assert 0.1 < out["iou"] < out["iou_uniform"] - 0.1
    # occnet: the uniform IoU alone, and OccNet's 100,000 predicted points by default
    r = CliRunner().invoke(main, ["metrics", str(pred), str(gt), "--gt-points", "5000",
                                  "--iou-points", "20000", "--convention", "occnet", "--json"])
    occ = json.loads(r.stdout)
    assert occ["pred_points"] == 100_000 and occ["iou"] == occ["iou_uniform"]
    assert occ["iou_near"] is None
