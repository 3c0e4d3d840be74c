"""Mesh extraction and the reported IoU as the original's SDF path has them: the dense grid
by default, coarse to fine only with a rule that keeps thin parts, the extracted mesh's
inside test at the strata (checked against an independent rewrite of the original's
``eval_mesh`` rule), and the averages per object and per class."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("torch")

import trimesh  # noqa: E402
from click.testing import CliRunner  # noqa: E402

from shapegen_data.cli import main  # noqa: E402
from shapegen_data.eval.extract import extract_mesh, grid_axis, sample_grid  # noqa: E402
from shapegen_data.eval.volume import STRATA_CACHE  # noqa: E402
from shapegen_data.sdfnet.evaluate import (averages, evaluate, extraction_plan,  # noqa: E402
                                           format_table, oracle_field)
from synthetic import SyntheticDataset, box_mesh  # noqa: E402

AXIS = grid_axis(64)      # the 64-cell grid over the box of side 1.7
FINE = float(AXIS[1] - AXIS[0])   # 0.0266
COARSE_CELL = 1.7 / 16            # 0.106, the old 16-cell start


def rod_sdf(p: np.ndarray) -> np.ndarray:
    """An exact-enough SDF of a vertical rod a quarter of a coarse cell thick, its axis on
    fine grid lines that lie between the coarse grid's lines (no coarse node is inside)."""
    cx, cz = AXIS[4 * 5 + 2], AXIS[4 * 7 + 2]
    radius = COARSE_CELL / 8
    d = np.hypot(p[:, 0] - cx, p[:, 2] - cz) - radius
    return np.maximum(d, np.abs(p[:, 1]) - 0.4).astype(np.float32)


def test_a_rod_a_quarter_of_a_coarse_cell_thick_gives_the_dense_mesh_coarse_to_fine():
    axis, dense, n_dense = sample_grid(rod_sdf, 64)
    _, c2f, n_c2f = sample_grid(rod_sdf, 64, coarse=16)
    _, mise, _ = sample_grid(rod_sdf, 64, coarse=16, rule="straddle")
    assert n_dense == 65 ** 3 and n_c2f < n_dense / 4
    v_dense, f_dense = extract_mesh(dense, axis, 0.0, inside_low=True)
    v_c2f, f_c2f = extract_mesh(c2f, axis, 0.0, inside_low=True)
    assert len(f_dense) > 100  # the rod is there on the dense grid
    np.testing.assert_array_equal(v_c2f, v_dense)
    np.testing.assert_array_equal(f_c2f, f_dense)
    # the sign-change rule (today's network path) never sees it from 16 cells
    assert len(extract_mesh(mise, axis, 0.0, inside_low=True)[1]) == 0


def test_extraction_defaults_dense_for_sdf_and_mise_for_occupancy():
    assert extraction_plan("sdf", None) == (0, "lipschitz")
    assert extraction_plan("sdf", 16) == (16, "lipschitz")
    assert extraction_plan("occ", None) == (16, "straddle")
    assert extraction_plan("occ", 0) == (0, "straddle")
    with pytest.raises(Exception, match="--coarse"):
        extraction_plan("sdf", -1)


def table_mesh() -> tuple[np.ndarray, np.ndarray]:
    """A table of separate boxes: a top (0.9 x 0.06 x 0.6) and four legs 0.03 thick (a bit
    more than one 64-cell step, under a third of a 16-cell one) standing 0.01 below it, the
    legs' axes between the 16-cell grid's lines. Longest side about 1, centred."""
    parts = [(np.array([0.0, 0.30, 0.0]), np.array([0.45, 0.03, 0.30]))]
    for sx in (-1, 1):
        for sz in (-1, 1):
            x = AXIS[32 + sx * 14]   # 14 fine cells out: 2 fine cells off a coarse line
            z = AXIS[32 + sz * 10]
            parts.append((np.array([x, -0.125, z]), np.array([0.015, 0.385, 0.015])))
    vs, fs, n = [], [], 0
    for centre, half in parts:
        v, f = box_mesh(half)
        vs.append(v + centre.astype(np.float32))
        fs.append(f + n)
        n += len(v)
    return np.concatenate(vs).astype(np.float32), np.concatenate(fs).astype(np.int32)


@pytest.fixture(scope="module")
def table_dataset(tmp_path_factory):
    """One thin-legged table (category 04379243, a seen class) and one box (an unseen
    class), written as a dataset folder."""
    ds = SyntheticDataset(2, views=1, resolution=16, surface_points=20000, seed=3,
                          categories=("04379243", "02808440"))
    v, f = table_mesh()
    tm = trimesh.Trimesh(v, f, process=False)
    pts, idx = trimesh.sample.sample_surface(tm, 20000, seed=0)
    g = ds._geometry["box000"]
    g.update(mesh_vertices=v, mesh_faces=f, surface_points=pts.astype(np.float32),
             surface_normals=tm.face_normals[idx].astype(np.float32))
    return ds.write(tmp_path_factory.mktemp("table") / "ds")


def legs_of(vertices: np.ndarray) -> list[int]:
    """Per leg, the mesh's vertices on its lower half (below the reach of any refinement
    around the top)."""
    out = []
    for sx in (-1, 1):
        for sz in (-1, 1):
            near = (np.abs(vertices[:, 0] - AXIS[32 + sx * 14]) < 0.04) & (
                np.abs(vertices[:, 2] - AXIS[32 + sz * 10]) < 0.04)
            out.append(int(np.count_nonzero(near & (vertices[:, 1] < -0.2))))
    return out


def test_thin_legs_survive_the_default_extraction_and_are_lost_by_the_old_one(table_dataset):
    from shapegen_data.shards import open_dataset
    with open_dataset(table_dataset) as ds:
        g = ds.geometry("box000")
    fn = oracle_field(g, np.eye(3))
    axis, dense, _ = sample_grid(fn, 64)
    _, old, _ = sample_grid(fn, 64, coarse=16, rule="straddle")  # today's network path
    v_dense, _ = extract_mesh(dense, axis, 0.0, inside_low=True)
    v_old, _ = extract_mesh(old, axis, 0.0, inside_low=True)
    assert min(legs_of(v_dense)) >= 20 and max(legs_of(v_old)) == 0
    kw = dict(oracle=True, subset="all", resolution=64, pred_points=20000, progress=False,
              limit=1)
    default = evaluate(None, table_dataset, **kw)["objects"]["box000"]
    c2f = evaluate(None, table_dataset, coarse=16, **kw)["objects"]["box000"]
    assert default["evaluated"] == 65 ** 3 and c2f["evaluated"] < 65 ** 3 / 2
    assert default["fs@1"] > 0.9
    assert c2f["fs@1"] == default["fs@1"] and c2f["iou"] == default["iou"]


def ray_parity_inside(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray
                      ) -> np.ndarray:
    """The original's ``check_mesh_contains`` rule written again, apart from ours (a winding
    number): rays along +z and -z from each point, inside where both cross the mesh an odd
    number of times (point-in-triangle tests in xy, strict, as its TriangleIntersector2d),
    candidate triangles found through an xy grid of buckets."""
    tri = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)]
    p = np.asarray(points, np.float64)
    lo = tri.reshape(-1, 3)[:, :2].min(0)
    g = 256
    size = (tri.reshape(-1, 3)[:, :2].max(0) - lo) / g + 1e-12
    t_lo = np.floor((tri[:, :, :2].min(1) - lo) / size).astype(np.int64).clip(0, g - 1)
    t_hi = np.floor((tri[:, :, :2].max(1) - lo) / size).astype(np.int64).clip(0, g - 1)
    cells, owners = [], []
    for i in range(len(tri)):  # marching-cubes triangles cover one or two buckets each
        xs, ys = np.arange(t_lo[i, 0], t_hi[i, 0] + 1), np.arange(t_lo[i, 1], t_hi[i, 1] + 1)
        c = (xs[:, None] * g + ys[None, :]).reshape(-1)
        cells.append(c)
        owners.append(np.full(len(c), i))
    cells, owners = np.concatenate(cells), np.concatenate(owners)
    order = np.argsort(cells, kind="stable")
    cells, owners = cells[order], owners[order]
    pc = np.floor((p[:, :2] - lo) / size).astype(np.int64)
    valid = np.all((pc >= 0) & (pc < g), axis=1)
    key = np.where(valid, pc[:, 0] * g + pc[:, 1], -1)
    start = np.searchsorted(cells, key, "left")
    stop = np.searchsorted(cells, key, "right")
    counts = np.where(valid, stop - start, 0)
    pi = np.repeat(np.arange(len(p)), counts)
    ti = owners[np.concatenate([np.arange(a, b) for a, b, ok in zip(start, stop, valid) if ok]
                               or [np.zeros(0, np.int64)])]
    a, b, c = tri[ti, 0], tri[ti, 1], tri[ti, 2]
    q = p[pi]
    d = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    ok = d != 0
    s = np.sign(d)
    u = ((c[:, 1] - a[:, 1]) * (q[:, 0] - a[:, 0]) - (c[:, 0] - a[:, 0]) * (q[:, 1] - a[:, 1]))
    w = (-(b[:, 1] - a[:, 1]) * (q[:, 0] - a[:, 0]) + (b[:, 0] - a[:, 0]) * (q[:, 1] - a[:, 1]))
    u, w, ad = u * s, w * s, np.abs(d)
    hit = ok & (u > 0) & (w > 0) & (u + w < ad)
    bu, bw = u / np.where(ok, ad, 1), w / np.where(ok, ad, 1)
    z = a[:, 2] + bu * (b[:, 2] - a[:, 2]) + bw * (c[:, 2] - a[:, 2])
    up = np.bincount(pi[hit & (z >= q[:, 2])], minlength=len(p))
    down = np.bincount(pi[hit & (z < q[:, 2])], minlength=len(p))
    return (up % 2 == 1) & (down % 2 == 1)


def original_mesh_iou(mesh_file, rotation, strata_file) -> float:
    """The original's reported IoU (``utils.eval_mesh``, rep sdf, column 0) from eval's
    written mesh and the cached strata: the mesh's inside test at the strata (taken into the
    mesh's frame) against their sdf <= 0 (the original's <= 0.003 on its raw values),
    compute_iou's 0 for an empty union, and 0 for a missing mesh."""
    with np.load(strata_file) as z:
        points, values = z["points"], z["values"]
    if not mesh_file.is_file():
        return 0.0
    mesh = trimesh.load(mesh_file, process=False)
    occ_mesh = ray_parity_inside(mesh.vertices, mesh.faces, points @ np.asarray(rotation).T)
    occ_gt = values <= 0
    union = np.count_nonzero(occ_mesh | occ_gt)
    return float(np.count_nonzero(occ_mesh & occ_gt) / union) if union else 0.0


def check_against_the_original_rule(out_dir, dataset, result) -> None:
    for uid, m in result["objects"].items():
        strata = dataset / STRATA_CACHE / f"{uid}.npz"
        rot = np.loadtxt(out_dir / f"{uid}.rotation.txt")
        theirs = original_mesh_iou(out_dir / f"{uid}.ply", rot, strata)
        assert m["iou"] == pytest.approx(theirs, abs=0.002), (uid, m["iou"], theirs)


def test_iou_is_the_meshs_inside_test_not_the_values(table_dataset, tmp_path):
    """A deliberately wrong mesh: the oracle on a 12-cell grid loses the legs and rounds the
    top, while its values at the strata are exact. The reported IoU is the mesh's (and the
    original's rule from the written files agrees); the values' IoU stays 1."""
    res = evaluate(None, table_dataset, oracle=True, subset="all", resolution=12,
                   pred_points=5000, write_meshes=tmp_path, progress=False)
    table = res["objects"]["box000"]
    assert table["iou_values"] == 1.0
    assert table["iou"] < 0.9
    check_against_the_original_rule(tmp_path, table_dataset, res)
    # an empty mesh (a grid too coarse for the box to cross a node) scores 0
    res = evaluate(None, table_dataset, oracle=True, subset="all", resolution=1,
                   pred_points=5000, write_meshes=tmp_path / "empty", progress=False)
    for m in res["objects"].values():
        assert m["empty"] and m["iou"] == 0.0 and m["iou_values"] == 1.0
    check_against_the_original_rule(tmp_path / "empty", table_dataset, res)


def test_eval_iou_equals_the_original_rule_on_fixture_objects(tiny_dataset, tmp_path):
    """Fixture meshes in their 3-DOF views at 24 cells: eval's IoU against the original's
    rule applied to the written meshes and the cached strata."""
    res = evaluate(None, tiny_dataset, oracle=True, coords="3dof", subset="all",
                   resolution=24, pred_points=5000, write_meshes=tmp_path, progress=False)
    assert len(res["objects"]) == 3
    assert all(m["iou_values"] == 1.0 and m["iou"] < 1.0 for m in res["objects"].values())
    check_against_the_original_rule(tmp_path, tiny_dataset, res)


def test_averages_per_object_and_per_class():
    objects = {"a": {"category": "04379243", "iou": 0.2}, "b": {"category": "04379243",
                                                               "iou": 0.4},
               "c": {"category": "03001627", "iou": 0.9},
               "d": {"category": "02808440", "iou": 0.5},
               "e": {"category": "02843684", "iou": 0.1},
               "f": {"category": "02843684", "iou": 0.3},
               "g": {"category": "02843684", "iou": 0.5}}
    avg = averages(objects)
    assert avg["seen"]["objects"] == 3 and avg["seen"]["classes"] == 2
    assert avg["seen"]["per_object"]["iou"] == pytest.approx(1.5 / 3)
    assert avg["seen"]["per_class"]["iou"] == pytest.approx((0.3 + 0.9) / 2)
    assert avg["unseen"]["per_object"]["iou"] == pytest.approx(1.4 / 4)
    assert avg["unseen"]["per_class"]["iou"] == pytest.approx((0.5 + 0.3) / 2)
    assert avg["all"]["per_class"]["iou"] == pytest.approx((0.3 + 0.9 + 0.5 + 0.3) / 4)
    assert avg["all"]["per_object"]["iou"] == pytest.approx(2.9 / 7)


def test_eval_json_and_table_carry_both_averages(table_dataset):
    r = CliRunner().invoke(main, ["eval", str(table_dataset), "--oracle", "--subset", "all",
                                  "--resolution", "16", "--pred-points", "3000", "--json"],
                           catch_exceptions=False)
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert set(out["objects"]) == {"box000", "box001"} and "fs@1" in out["mean"]
    assert out["averages"]["seen"]["objects"] == 1 and out["averages"]["unseen"]["classes"] == 1
    objs = out["objects"]
    want = np.mean([objs[u]["iou"] for u in objs])
    assert out["mean"]["iou"] == pytest.approx(want)
    assert out["averages"]["all"]["per_object"]["iou"] == pytest.approx(want)
    assert out["averages"]["seen"]["per_class"]["iou"] == pytest.approx(objs["box000"]["iou"])
    text = format_table({k: out[k] for k in ("mean", "objects", "averages", "groups")})
    assert "seen/object" in text and "unseen/class" in text and "all/class" in text
    r = CliRunner().invoke(main, ["eval", str(table_dataset), "--oracle", "--coarse", "-2"])
    assert r.exit_code == 2 and "--coarse" in r.output
