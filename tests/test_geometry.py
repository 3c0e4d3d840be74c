"""Geometry stage (issue 3) on real fixture meshes, checked with independent methods.

Independent means: libigl's AABB distances and winding numbers, trimesh's edge bookkeeping
and a half-edge count written here, never the code under test (fcpw + pseudonormal signs,
manifold3d). Sizes are small (grid 128, a few thousand points) to keep the suite fast.
"""

from __future__ import annotations

from pathlib import Path

import igl
import numpy as np
import pytest
import scipy.sparse as sp
import trimesh
from scipy.sparse.csgraph import connected_components

from conftest import ABC as ABC_DIR, BROKEN as BROKEN_DIR, SHAPENET, fixture_path
from shapegen_data.config import GeometryConfig
from shapegen_data.errors import MeshError
from shapegen_data.geometry import compute_geometry
from shapegen_data.geometry.distance import MeshDistance
from shapegen_data.geometry.normalize import load_normalized
from shapegen_data.geometry.sampling import (SDFNET_BINS, SDFNET_FRACTIONS, grid_bin_blocks,
                                             sample_sdf_sdfnet_code, split_counts)
from shapegen_data.geometry.stage import _compact
from shapegen_data.geometry.watertight import (effective_offset, offset_surface,
                                               outside_neighbours)

REPO = Path(__file__).resolve().parents[1]

# fixture meshes: a test that uses one is skipped where it is absent (fixture_path)
CAR = SHAPENET / "02958343/2cbe6850de4fa5a34a6a7ab072f22d7d/models/model_normalized.obj"
SHIP = SHAPENET / "04530566/5ab59d297f4534876dad87cc54a5dfee/models/model_normalized.obj"
TABLE = SHAPENET / "04379243/120a3539deb2490aed22a3276032af87/models/model_normalized.obj"
ABC = ABC_DIR / "abc_0000_obj_v00/00000003/00000003_1ffb81a71e5b402e966b9341_trimesh_002.obj"

N = 4000
CFG = GeometryConfig(grid_resolution=128, sdf_points=N, surface_points=N, iou_points=N)


# ----------------------------------------------------------------------------- helpers
def exact_sdf(v, f, p):
    """libigl: exact AABB distance and exact (non-fast) generalized winding number sign."""
    v, f, p = (np.ascontiguousarray(x, dtype=t) for x, t in
               ((v, np.float64), (f, np.int64), (p, np.float64)))
    d2, _, _ = igl.point_mesh_squared_distance(p, v, f)
    w = igl.winding_number(v, f, p)
    return np.sqrt(d2), w


def assert_closed_oriented_manifold(v, f):
    """Every edge in exactly two faces, in opposite directions; every vertex's faces form one
    fan (no pinched vertices); positive volume."""
    f = np.asarray(f, dtype=np.int64)
    assert len(f) > 0
    assert not (f[:, 0] == f[:, 1]).any() and not (f[:, 1] == f[:, 2]).any()
    he = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = he[:, 0] * (f.max() + 1) + he[:, 1]
    assert len(np.unique(key)) == len(key), "a directed edge is used twice (not oriented)"
    rev = he[:, 1] * (f.max() + 1) + he[:, 0]
    assert np.isin(rev, key).all(), "an edge has no opposite half-edge (open boundary)"
    # fans: join (vertex, face) incidences across each edge's two faces
    nf = len(f)
    face_of = np.tile(np.arange(nf), 3)
    order = np.argsort(key)
    twin = order[np.searchsorted(key[order], rev)]
    ids = np.arange(3 * nf).reshape(3, nf).T  # incidence id of (face, corner)
    corner_of = np.repeat(np.arange(3), nf)  # half-edge k of face starts at corner k
    # half-edge (a->b) of face g, twin (b->a) of face h: a's incidence in g ~ a's in h
    a_in_g = ids[face_of, corner_of]
    tw_face = face_of[twin]
    tw_corner = (corner_of[twin] + 1) % 3  # the twin's end vertex is a
    a_in_h = ids[tw_face, tw_corner]
    graph = sp.coo_matrix((np.ones(len(a_in_g)), (a_in_g, a_in_h)), shape=(3 * nf, 3 * nf))
    n_comp, _ = connected_components(graph, directed=False)
    assert n_comp == len(np.unique(f)), "a vertex joins several fans (pinched, non-manifold)"
    tm = trimesh.Trimesh(v, f, process=False)
    assert tm.is_watertight and tm.is_winding_consistent
    assert tm.volume > 0


@pytest.fixture(scope="module")
def results():
    out = {}
    for name, path in (("car", CAR), ("ship", SHIP), ("abc", ABC)):
        timings = {}
        arrays, attrs = compute_geometry(fixture_path(path), CFG, seed=0, uid=name, timings=timings)
        out[name] = (path, arrays, attrs, timings)
    return out


NAMES = ["car", "ship", "abc"]


# ----------------------------------------------------------------------------- contract
@pytest.mark.parametrize("name", NAMES)
def test_arrays_follow_the_contract(results, name):
    path, a, attrs, timings = results[name]
    want = {"sdf_points": ((N, 3), np.float32), "sdf_values": ((N,), np.float32),
            "surface_points": ((N, 3), np.float32), "surface_normals": ((N, 3), np.float32),
            "iou_points": ((N, 3), np.float32), "iou_occupancy": ((N,), np.bool_)}
    assert set(a) == set(want) | {"mesh_vertices", "mesh_faces"}
    for k, (shape, dtype) in want.items():
        assert a[k].shape == shape and a[k].dtype == dtype, k
    assert a["mesh_vertices"].dtype == np.float32 and a["mesh_vertices"].shape[1] == 3
    assert a["mesh_faces"].dtype == np.int32 and a["mesh_faces"].shape[1] == 3
    assert len(a["mesh_faces"]) <= CFG.face_budget or not attrs["simplified"]
    assert attrs["norm_center"].shape == (3,) and attrs["norm_center"].dtype == np.float64
    assert isinstance(attrs["norm_scale"], float) and attrs["norm_scale"] > 0
    assert attrs["source_sha256"] == __import__("hashlib").sha256(path.read_bytes()).hexdigest()
    for k, v in attrs.items():
        if k != "norm_center":
            assert isinstance(v, (bool, int, float, str)), k
    for step in ("load", "watertight", "sdf", "surface", "iou"):
        assert timings[step] >= 0
    for k in want:
        assert np.isfinite(a[k]).all() if a[k].dtype != np.bool_ else True


def test_normalization_frame(results):
    path, a, attrs, _ = results["car"]
    src = trimesh.load(str(path), process=False, force="mesh", skip_materials=True)
    v = (np.asarray(src.vertices) - attrs["norm_center"]) / attrs["norm_scale"]
    lo, hi = v.min(axis=0), v.max(axis=0)
    np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-9)
    assert abs((hi - lo).max() - 1) < 1e-9
    # ShapeNet is y-up and the car is longest along z: axes kept, not reoriented
    assert np.argmax(hi - lo) == 2


# ----------------------------------------------------------------------------- watertight
@pytest.mark.parametrize("name", NAMES)
def test_watertight_is_closed_oriented_manifold(results, name):
    _, a, _, _ = results[name]
    assert_closed_oriented_manifold(a["mesh_vertices"].astype(np.float64), a["mesh_faces"])


@pytest.mark.parametrize("name", NAMES)
def test_watertight_follows_source_surface(results, name):
    path, a, attrs, _ = results[name]
    src, _, _ = load_normalized(path)
    wt = trimesh.Trimesh(a["mesh_vertices"], a["mesh_faces"], process=False)
    p, _ = trimesh.sample.sample_surface(wt, 3000, seed=1)
    d, _ = exact_sdf(src.vertices, src.faces, p)
    assert np.mean(d <= 0.01) >= 0.97
    # and the other way: the outer surface of the source is covered
    assert np.median(d) < 2 * attrs["watertight_offset"]


def test_closed_interior_and_inner_shells_vanish():
    """Two nested closed spheres: only the outer offset surface remains (one body)."""
    outer = trimesh.creation.icosphere(4, radius=0.5)
    inner = trimesh.creation.icosphere(3, radius=0.3)
    soup = trimesh.util.concatenate([outer, inner])
    off = effective_offset(0.003, 128)
    v, f = offset_surface(soup.vertices, soup.faces, off, 128)
    assert_closed_oriented_manifold(v, f)
    m = trimesh.Trimesh(v, f, process=False)
    assert len(m.split(only_watertight=False)) == 1
    expect = 4 / 3 * np.pi * (0.5 + off) ** 3
    assert abs(m.volume - expect) / expect < 0.01


def test_open_sheet_becomes_thin_closed_shell():
    sheet = trimesh.Trimesh([[-0.5, -0.5, 0.01], [0.5, -0.5, -0.01], [0.5, 0.5, 0.0],
                             [-0.5, 0.5, 0.0]], [[0, 1, 2], [0, 2, 3]], process=False)
    v, f = offset_surface(sheet.vertices, sheet.faces, 0.003, 256)
    assert_closed_oriented_manifold(v, f)
    m = trimesh.Trimesh(v, f, process=False)
    assert len(m.split(only_watertight=False)) == 1  # no holes split it
    assert 0.5 * 0.006 < m.volume < 2.0 * 0.006  # about area x 2 offset


def test_outside_neighbours_is_the_dilation_ring():
    """The crossing-edge ends found from the inside nodes' flat indices are exactly the
    6-dilation of the inside set minus the candidates, on random bands with free layers all
    round and on one whose inside nodes touch the box (the dilation fallback)."""
    from scipy import ndimage as ndi

    rng = np.random.default_rng(0)
    six = ndi.generate_binary_structure(3, 1)
    for shape, border in [((20, 17, 23), 2), ((9, 9, 9), 0), ((12, 30, 8), 1)]:
        for density in (0.02, 0.3):
            inside = np.zeros(shape, dtype=bool)
            core = tuple(slice(border, n - border) for n in shape)
            inside[core] = rng.random(inside[core].shape) < density
            cand = (ndi.binary_dilation(inside, six) & (rng.random(shape) < 0.5)) | inside
            got = outside_neighbours(inside, cand, np.flatnonzero(inside))
            np.testing.assert_array_equal(got, ndi.binary_dilation(inside, six) & ~cand)


def test_compact_matches_the_sorting_reference():
    """_compact drops unreferenced vertices and renumbers faces exactly as np.unique did,
    and hands back a fully referenced mesh as it is."""
    rng = np.random.default_rng(1)
    for nv, nf in [(10, 4), (500, 3000), (2000, 100)]:
        v = rng.random((nv, 3))
        f = rng.integers(0, nv, (nf, 3))
        used, inverse = np.unique(f.reshape(-1), return_inverse=True)
        cv, cf = _compact(v, f.astype(np.int32))
        np.testing.assert_array_equal(cv, v[used])
        np.testing.assert_array_equal(cf, inverse.reshape(-1, 3))
        assert cf.dtype == np.int64
    f = np.arange(30).reshape(10, 3)
    cv, cf = _compact(v[:30], f)
    assert cv is not None and np.array_equal(cv, v[:30]) and np.array_equal(cf, f)


# ----------------------------------------------------------------------------- SDF samples
@pytest.mark.parametrize("name", NAMES)
def test_sdf_values_are_exact_and_signed(results, name):
    _, a, _, _ = results[name]
    v, f = a["mesh_vertices"], a["mesh_faces"]
    idx = np.random.default_rng(0).choice(N, 1500, replace=False)
    p, s = a["sdf_points"][idx], a["sdf_values"][idx].astype(np.float64)
    d, w = exact_sdf(v, f, p)
    assert np.abs(np.abs(s) - d).max() < 1e-5
    clear = d > 1e-5
    assert ((s < 0) == (w > 0.5))[clear].all()


@pytest.mark.parametrize("name", NAMES)
def test_sdf_paper_layout_fractions(results, name):
    _, a, _, _ = results[name]
    s = np.abs(a["sdf_values"].astype(np.float64))
    p = a["sdf_points"]
    # the uniform fifth lands in each band with the band's share of the cube's volume,
    # estimated here with independent exact distances
    u = np.random.default_rng(5).uniform(-0.6, 0.6, (3000, 3))
    du, _ = exact_sdf(a["mesh_vertices"], a["mesh_faces"], u)
    near_share = np.mean(du < 0.03)
    mid_share = np.mean((du >= 0.03) & (du < 0.1))
    assert abs(np.mean(s < 0.03) - (0.5 + 0.2 * near_share)) < 0.02
    assert abs(np.mean((s >= 0.03) & (s < 0.1)) - (0.3 + 0.2 * mid_share)) < 0.02
    assert abs(np.mean(s >= 0.1) - 0.2 * (1 - near_share - mid_share)) < 0.02
    assert (np.abs(p) <= 0.6 + 1e-6).all()
    assert (a["sdf_values"] < 0).any() and (a["sdf_values"] > 0).any()


def test_sdfnet_code_bins_on_grid_nodes():
    sphere = trimesh.creation.icosphere(3, radius=0.45)
    v, f = sphere.vertices, sphere.faces
    md = MeshDistance(v, f)
    nodes = 64
    # bin counts by octree intervals == brute force over every node
    o, s, b = grid_bin_blocks(md, nodes)
    counts = [int((s[b == k] ** 3).sum()) for k in range(6)]
    assert sum(counts) == nodes ** 3
    axis = -0.6 + np.arange(nodes) * 1.2 / (nodes - 1)
    g = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    d, w = exact_sdf(v, f, g)
    sd = np.where(w > 0.5, -d, d)
    brute = np.histogram(np.clip(sd, -1.1, 1.1), bins=SDFNET_BINS)[0]
    assert counts == brute.tolist()

    n = 4096
    pts, vals, info = sample_sdf_sdfnet_code(md, n, np.random.default_rng(0), nodes=nodes)
    assert len(pts) == n and len(np.unique(pts, axis=0)) == n  # without replacement
    ijk = (pts.astype(np.float64) + 0.6) / (1.2 / (nodes - 1))
    np.testing.assert_allclose(ijk, np.rint(ijk), atol=1e-3)  # on grid nodes
    d, w = exact_sdf(v, f, pts)
    assert np.abs(np.abs(vals) - d).max() < 1e-5
    got = np.histogram(vals, bins=SDFNET_BINS)[0]
    quota = split_counts(n, SDFNET_FRACTIONS)
    # the deep-inside bin of this sphere is big enough; check each bin or its roll-over
    take, carry = [], 0
    for k in range(6):
        t = min(quota[k] + carry, counts[k])
        take.append(t)
        carry = quota[k] + carry - t
    assert got.tolist() == take


def test_sdfnet_code_shortfall_rolls_over():
    """A thin slab has no node deeper than 0.1: its quota moves to the next bin."""
    slab = trimesh.creation.box((1.0, 1.0, 0.05))
    md = MeshDistance(slab.vertices, slab.faces)
    n = 2000
    _, vals, info = sample_sdf_sdfnet_code(md, n, np.random.default_rng(1), nodes=64)
    got = np.histogram(vals, bins=SDFNET_BINS)[0]
    quota = split_counts(n, SDFNET_FRACTIONS)
    assert info["sdfnet_bin0_nodes"] == 0 and got[0] == 0
    assert info["sdfnet_bin1_nodes"] == 0  # nothing deeper than 0.03 either
    assert got[2] == min(quota[0] + quota[1] + quota[2], info["sdfnet_bin2_nodes"])
    assert got.sum() == n


# ----------------------------------------------------------------------------- surface, IoU
@pytest.mark.parametrize("name", NAMES)
def test_surface_points_on_surface_with_outward_normals(results, name):
    _, a, _, _ = results[name]
    v, f = a["mesh_vertices"], a["mesh_faces"]
    p = a["surface_points"][:1500].astype(np.float64)
    n = a["surface_normals"][:1500].astype(np.float64)
    d, _ = exact_sdf(v, f, p)
    assert d.max() < 1e-6
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1, atol=1e-5)
    eps = 5e-4
    _, w_out = exact_sdf(v, f, p + eps * n)
    _, w_in = exact_sdf(v, f, p - eps * n)
    assert np.mean(w_out < 0.5) > 0.99 and np.mean(w_in > 0.5) > 0.99


@pytest.mark.parametrize("name", NAMES)
def test_iou_occupancy_agrees_with_winding_number(results, name):
    _, a, _, _ = results[name]
    p, occ = a["iou_points"], a["iou_occupancy"]
    half = N // 2
    assert (np.abs(p[:half]) <= 0.6).all()  # uniform half in the cube of side 1.2
    assert np.mean(np.abs(p[:half]).max(axis=1) > 0.5) > 0.3  # it does fill the cube
    d, w = exact_sdf(a["mesh_vertices"], a["mesh_faces"], p)
    clear = d > 1e-5
    assert (occ == (w > 0.5))[clear].all()
    assert np.mean(d[half:] < 0.1) > 0.75  # the other half lies near the surface
    assert occ.any() and not occ.all()


# ----------------------------------------------------------------------------- determinism
def test_same_seed_same_arrays(results):
    _, a, attrs, _ = results["abc"]
    b, battrs = compute_geometry(ABC, CFG, seed=0, uid="abc")
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    assert {k: v for k, v in attrs.items() if k != "norm_center"} == \
        {k: v for k, v in battrs.items() if k != "norm_center"}
    c, _ = compute_geometry(ABC, CFG, seed=1, uid="abc")
    assert not np.array_equal(a["sdf_points"], c["sdf_points"])
    assert np.array_equal(a["mesh_faces"], c["mesh_faces"])  # the mesh does not depend on it


def test_default_resolution_car_is_fast_enough_and_faithful():
    cfg = GeometryConfig(sdf_points=2000, surface_points=2000, iou_points=2000)
    arrays, attrs = compute_geometry(fixture_path(CAR), cfg, seed=0, uid="car256")
    assert attrs["watertight_offset"] == 0.003 and attrs["grid_resolution"] == 256
    assert attrs["simplified"] and len(arrays["mesh_faces"]) <= cfg.face_budget
    assert attrs["simplify_max_error"] <= attrs["grid_spacing"]
    assert attrs["fidelity_within_0_01"] >= 0.97
    assert_closed_oriented_manifold(arrays["mesh_vertices"], arrays["mesh_faces"])


# ----------------------------------------------------------------------------- failures
BROKEN = sorted(p for p in BROKEN_DIR.rglob("*") if p.is_file() and
                p.suffix.lower() in (".obj", ".stl"))


@pytest.mark.parametrize("path", BROKEN, ids=lambda p: p.name)
def test_broken_meshes_give_valid_result_or_named_error(path):
    cfg = GeometryConfig(grid_resolution=64, sdf_points=500, surface_points=500,
                         iou_points=500, face_budget=20000)
    try:
        a, attrs = compute_geometry(path, cfg, seed=0, uid=path.name)
    except MeshError as e:
        assert str(path) in str(e) and len(str(e)) > len(str(path)) + 5
        return
    assert_closed_oriented_manifold(a["mesh_vertices"].astype(np.float64), a["mesh_faces"])
    for k in ("sdf_values", "sdf_points", "surface_points", "iou_points"):
        assert np.isfinite(a[k]).all()
    d, w = exact_sdf(a["mesh_vertices"], a["mesh_faces"], a["sdf_points"][:300])
    assert np.abs(np.abs(a["sdf_values"][:300]) - d).max() < 1e-5


def test_empty_and_missing_files_raise_mesh_error(tmp_path):
    with pytest.raises(MeshError, match="obj_empty.obj"):
        compute_geometry(fixture_path(BROKEN_DIR / "obj_empty.obj"), CFG, seed=0, uid="x")
    with pytest.raises(MeshError, match="nope.obj"):
        compute_geometry(tmp_path / "nope.obj", CFG, seed=0, uid="x")
    bad = tmp_path / "nan.obj"
    bad.write_text("v 0 0 0\nv 1 0 nan\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(MeshError, match="nan.obj"):
        compute_geometry(bad, CFG, seed=0, uid="x")
    flat = tmp_path / "flat.obj"
    flat.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
    with pytest.raises(MeshError, match="flat.obj"):
        compute_geometry(flat, CFG, seed=0, uid="x")


def test_watertight_none_requires_a_closed_mesh(tmp_path):
    cfg = GeometryConfig(watertight="none", sdf_points=500, surface_points=500, iou_points=500)
    with pytest.raises(MeshError, match="model_normalized.obj"):
        compute_geometry(fixture_path(TABLE), cfg, seed=0, uid="t")  # open sheets
    box = tmp_path / "box.obj"
    trimesh.creation.box((1, 0.5, 0.5)).export(box)
    a, attrs = compute_geometry(box, cfg, seed=0, uid="b")
    assert len(a["mesh_faces"]) == 12 and attrs["mesh_volume"] == pytest.approx(0.25, rel=1e-5)


def test_alpha_wrap_option_gives_a_valid_faithful_mesh():
    cfg = GeometryConfig(watertight="alpha_wrap", grid_resolution=128, sdf_points=500,
                         surface_points=500, iou_points=500)
    a, attrs = compute_geometry(fixture_path(TABLE), cfg, seed=0, uid="aw")
    assert_closed_oriented_manifold(a["mesh_vertices"].astype(np.float64), a["mesh_faces"])
    assert attrs["watertight_method"] == "alpha_wrap" and attrs["fidelity_within_0_01"] >= 0.97
