"""Geometry queries on a thread pool give bit-identical outputs whatever the thread count:
the distance queries themselves and the whole geometry stage on a real fixture mesh."""

from __future__ import annotations

import numpy as np
import pytest

from shapegen_data.config import GeometryConfig
from shapegen_data.errors import ConfigError
from shapegen_data.geometry import compute_geometry
from shapegen_data.geometry import distance as D
from shapegen_data.geometry.normalize import load_normalized
from shapegen_data.geometry.sdf import contains, winding_number
from shapegen_data.geometry.watertight import offset_surface

from conftest import SHAPENET

MUG = SHAPENET / "03797390/f7fe99a57f62e816c4f5edb6ec6503e9/models/model_normalized.obj"


@pytest.fixture(scope="module")
def watertight_mug():
    if not MUG.is_file():
        pytest.skip(f"fixture {MUG} not found")
    m, _, _ = load_normalized(MUG)
    return offset_surface(np.asarray(m.vertices), np.asarray(m.faces), 0.01, 64)


def test_queries_bit_identical_for_any_thread_count(watertight_mug):
    v, f = watertight_mug
    rng = np.random.default_rng(0)
    n = 3 * D.CHUNK + 123  # several chunks and a ragged last one
    pts = np.concatenate([rng.uniform(-0.6, 0.6, (n // 2, 3)),
                          v[rng.integers(0, len(v), n - n // 2)]
                          + rng.normal(scale=0.01, size=(n - n // 2, 3))])
    results = {}
    for threads in (1, 2, 5):
        md = D.MeshDistance(v, f, threads=threads)
        assert md.threads == threads
        dist, face, q, region = md.closest(pts, 0.05)
        results[threads] = (md.signed(pts), md.unsigned(pts), md.nearest_face(pts),
                            md.approx_unsigned(pts, 0.05), dist, face, q, region)
    for threads in (2, 5):
        for a, b in zip(results[1], results[threads]):
            np.testing.assert_array_equal(a, b)
    s, u, face = results[1][:3]
    # the answers are right, not just repeatable: |signed| is the exact distance, within
    # max_distance the pruned query finds the same face, beyond it none
    np.testing.assert_array_equal(np.abs(s), u)
    near = u < 0.05
    assert 0.2 < near.mean() < 0.9
    np.testing.assert_array_equal(results[1][5][near], face[near])
    assert (results[1][5][~near] == -1).all() and np.isinf(results[1][4][~near]).all()
    # signs agree with the winding number away from the surface
    away = u > 1e-3
    np.testing.assert_array_equal((s < 0)[away], contains(v, f, pts[away]))


def test_thread_count_from_the_environment(monkeypatch):
    monkeypatch.setenv("SHAPEGEN_GEOMETRY_THREADS", "3")
    assert D.default_threads() == 3
    monkeypatch.setenv("SHAPEGEN_GEOMETRY_THREADS", "zero")
    with pytest.raises(ConfigError, match="SHAPEGEN_GEOMETRY_THREADS"):
        D.default_threads()  # the config's reader of the variable: one rule, one error type
    monkeypatch.delenv("SHAPEGEN_GEOMETRY_THREADS")
    assert D.default_threads() >= 1


def test_map_chunks_keeps_order_and_covers_every_item():
    got = D.map_chunks(lambda a, b: (a, b), 2 * D.CHUNK + 5, 4)
    assert got == [(0, D.CHUNK), (D.CHUNK, 2 * D.CHUNK), (2 * D.CHUNK, 2 * D.CHUNK + 5)]
    assert D.map_chunks(lambda a, b: (a, b), 0, 4) == []


def test_winding_number_bit_identical_in_chunks(watertight_mug):
    v, f = watertight_mug
    pts = np.random.default_rng(1).uniform(-0.6, 0.6, (2 * D.CHUNK + 7, 3))
    whole = winding_number(v, f, pts)
    parts = np.concatenate(D.map_chunks(lambda a, b: winding_number(v, f, pts[a:b]),
                                        len(pts), 3))
    np.testing.assert_array_equal(whole, parts)


def test_geometry_stage_bit_identical_for_any_thread_count(monkeypatch):
    if not MUG.is_file():
        pytest.skip(f"fixture {MUG} not found")
    cfg = GeometryConfig(grid_resolution=64, sdf_points=40_000, surface_points=5_000,
                         iou_points=40_000, face_budget=20_000)
    out = {}
    for threads in ("1", "3"):
        monkeypatch.setenv("SHAPEGEN_GEOMETRY_THREADS", threads)
        out[threads], _ = compute_geometry(MUG, cfg, seed=0, uid="mug")
    assert out["1"].keys() == out["3"].keys()
    for k in out["1"]:
        np.testing.assert_array_equal(out["1"][k], out["3"][k], err_msg=k)


def test_libigl_queries_bit_identical_for_any_igl_thread_count(watertight_mug, tmp_path):
    """libigl threads its winding-number and distance queries itself (IGL_NUM_THREADS, read
    once per process): each count in a process of its own."""
    import subprocess
    import sys

    v, f = watertight_mug
    pts = np.random.default_rng(2).uniform(-0.6, 0.6, (30_000, 3))
    np.savez(tmp_path / "in.npz", v=v, f=f, p=pts)
    code = ("import sys, numpy as np; from shapegen_data.geometry.sdf import winding_number, "
            "unsigned_distance; d = np.load(sys.argv[1]); "
            "np.savez(sys.argv[2], w=winding_number(d['v'], d['f'], d['p']), "
            "u=unsigned_distance(d['v'], d['f'], d['p']))")
    out = {}
    for n in ("1", "4"):
        dst = tmp_path / f"out{n}.npz"
        env = {**__import__("os").environ, "IGL_NUM_THREADS": n}
        subprocess.run([sys.executable, "-c", code, str(tmp_path / "in.npz"), str(dst)],
                       check=True, env=env)
        out[n] = np.load(dst)
    for k in ("w", "u"):
        np.testing.assert_array_equal(out["1"][k], out["4"][k], err_msg=k)
    inside = out["1"]["w"] > 0.5
    assert 0.01 < inside.mean() < 0.9


def test_a_forked_child_gets_its_own_pool(watertight_mug):
    import os

    v, f = watertight_mug
    pts = np.random.default_rng(4).uniform(-0.6, 0.6, (2 * D.CHUNK + 1, 3))
    md = D.MeshDistance(v, f, threads=2)
    ref = md.signed(pts)  # the parent's pool now exists
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # child: would hang on the parent's (threadless) pool
        os.close(r)
        ok = np.array_equal(md.signed(pts), ref)
        os.write(w, b"1" if ok else b"0")
        os._exit(0)
    os.close(w)
    got = os.read(r, 1)
    os.waitpid(pid, 0)
    assert got == b"1"


def test_bounded_signed_equals_unbounded_within_the_bound(watertight_mug):
    v, f = watertight_mug
    pts = np.random.default_rng(5).uniform(-0.6, 0.6, (D.CHUNK + 99, 3))
    md = D.MeshDistance(v, f)
    full = md.signed(pts)
    bounded = md.signed(pts, 0.05)
    within = np.abs(full) < 0.05
    assert 0.05 < within.mean() < 0.95
    np.testing.assert_array_equal(bounded[within], full[within])
    assert np.isposinf(bounded[np.abs(full) > 0.0501]).all()
    inside = md.inside(pts)
    np.testing.assert_array_equal(inside[np.abs(full) > 1e-6], (full < 0)[np.abs(full) > 1e-6])


def test_fast_bvh_build_and_kept_sampler_give_the_same_answers(watertight_mug):
    """The "fast" BVH (few queries) answers approx_unsigned as the default one does; a
    MeshDistance's kept
    surface sampler draws exactly what sample_surface draws."""
    from shapegen_data.geometry.surface import SurfaceSampler, sample_surface
    v, f = watertight_mug
    rng = np.random.default_rng(1)
    pts = np.concatenate([rng.uniform(-0.6, 0.6, (4000, 3)),
                          v[rng.integers(0, len(v), 4000)] + rng.normal(scale=0.01,
                                                                        size=(4000, 3))])
    sah, fast = D.MeshDistance(v, f), D.MeshDistance(v, f, build="fast")
    np.testing.assert_array_equal(fast.approx_unsigned(pts), sah.approx_unsigned(pts))
    # exact distances: the same but where two faces tie in float32 and the BVHs pick
    # different ones (their float64 distances then differ by ~1e-9); the stage asks "fast"
    # BVHs for approx_unsigned only
    np.testing.assert_allclose(fast.signed(pts), sah.signed(pts), rtol=0, atol=1e-7)
    with pytest.raises(ValueError, match="unknown BVH build"):
        D.MeshDistance(v, f, build="octree")
    a = sample_surface(v, f, 5000, np.random.default_rng(7))
    kept = sah.sample_surface(1, np.random.default_rng(0))  # the sampler is made here
    assert kept[0].shape == (1, 3)
    b = sah.sample_surface(5000, np.random.default_rng(7))
    c = SurfaceSampler(v, f).sample(5000, np.random.default_rng(7))
    for x, y, z in zip(a, b, c):
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(x, z)
    # and the draws are on the surface: their distance to the mesh is ~0
    assert sah.unsigned(b[0]).max() < 1e-6


def test_queries_in_space_order_answer_as_in_the_callers_order(watertight_mug):
    """The BVH queries run in Morton order and put the answers back: a shuffled batch gets
    the same answers, point by point, as the unsorted chunked computation."""
    v, f = watertight_mug
    rng = np.random.default_rng(2)
    n = D.SORT_MIN * 3 + 7
    pts = np.concatenate([rng.uniform(-0.6, 0.6, (n // 2, 3)),
                          v[rng.integers(0, len(v), n - n // 2)]
                          + rng.normal(scale=0.01, size=(n - n // 2, 3))])
    md = D.MeshDistance(v, f)
    bound = np.full(n, 0.05)
    unsorted = md._closest_sorted(pts, bound)  # the caller's order, no sort
    for got, ref in zip(md.closest(pts, 0.05), unsorted):
        np.testing.assert_array_equal(got, ref)
    perm = rng.permutation(n)
    s = md.signed(pts)
    np.testing.assert_array_equal(md.signed(pts[perm]), s[perm])
    np.testing.assert_array_equal(md.approx_unsigned(pts[perm], 0.05),
                                  md.approx_unsigned(pts, 0.05)[perm])
    np.testing.assert_array_equal(md.nearest_face(pts[perm]), md.nearest_face(pts)[perm])
    # queried as given (coherent=True, the grid nodes' raster order): the same answers
    np.testing.assert_array_equal(md.approx_unsigned(pts, 0.05, coherent=True),
                                  md.approx_unsigned(pts, 0.05))
    # and a small batch (below SORT_MIN, not sorted) agrees with the big one
    np.testing.assert_array_equal(md.signed(pts[:100]), s[:100])


def test_offset_surface_refuses_the_distance_of_another_mesh(watertight_mug):
    v, f = watertight_mug
    other = D.MeshDistance(v[:-1], f[:10])
    with pytest.raises(ValueError, match="another mesh"):
        offset_surface(v, f, 0.01, 32, distance=other)


def test_the_local_executor_gives_its_geometry_processes_the_configs_thread_count(
        monkeypatch):
    """The thread count travels in the config (SHAPEGEN_GEOMETRY_THREADS only chose its
    default): the config each geometry process is handed carries the config's value, and 0
    becomes each process's share of the cores; nothing else changes in that config."""
    from shapegen_data.config import BuildConfig, replace
    from shapegen_data.pipeline.executors import cpu_count, make_executor

    monkeypatch.setenv("SHAPEGEN_GEOMETRY_THREADS", "5")
    cfg = BuildConfig()
    assert cfg.geometry_threads == 5
    for workers, threads, want in ((1, 3, 3), (1, 0, cpu_count()),
                                   (2, 0, max(1, cpu_count() // 2))):
        unit_cfg = replace(cfg, workers=workers, geometry_threads=threads)
        with make_executor("local", unit_cfg) as ex:
            handed = ex._geometry_config(unit_cfg)
        assert handed.geometry_threads == want, (workers, threads)
        assert replace(handed, geometry_threads=threads) == unit_cfg
