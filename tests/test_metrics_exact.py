"""The fast metrics (Morton-ordered clouds, one tree per cloud, threaded) give exactly the
values of an independent computation: brute-force float64 nearest neighbours on real
fixture surface samples (normal consistency to 1e-6 where the normals are float32, as they
are made unit in float32), and the original's eval_mesh definitions to its float32
precision."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from scipy.spatial import cKDTree

from shapegen_data.eval import metrics as M
from shapegen_data.geometry.normalize import load_normalized
from shapegen_data.geometry.surface import sample_surface

from conftest import REPO, SHAPENET

CAR = SHAPENET / "02958343/2cbe6850de4fa5a34a6a7ab072f22d7d/models/model_normalized.obj"


@pytest.fixture(scope="module")
def clouds():
    if not CAR.is_file():
        pytest.skip(f"fixture {CAR} not found")
    m, _, _ = load_normalized(CAR)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    rng = np.random.default_rng(3)
    # a reconstruction: the ground truth a little smaller and shifted, plus noise
    p, pn = sample_surface(v * 0.98 + [0.004, -0.002, 0.003], f, 12_000, rng)
    p = p + rng.normal(scale=0.002, size=p.shape)
    g, gn = sample_surface(v, f, 5_000, rng)
    return (p.astype(np.float32), pn.astype(np.float32), g.astype(np.float32),
            gn.astype(np.float32))


def brute_nearest(src, tgt):
    """Exact float64 nearest neighbours by full distance matrices (in chunks)."""
    src, tgt = np.asarray(src, np.float64), np.asarray(tgt, np.float64)
    d = np.empty(len(src))
    i = np.empty(len(src), dtype=np.int64)
    for a in range(0, len(src), 1000):
        diff = src[a:a + 1000, None, :] - tgt[None, :, :]
        d2 = np.einsum("ijk,ijk->ij", diff, diff)
        i[a:a + 1000] = np.argmin(d2, axis=1)
        d[a:a + 1000] = np.sqrt(d2[np.arange(len(d2)), i[a:a + 1000]])
    return d, i


def brute_scores(p, pn, g, gn, thresholds):
    d_pg, i_pg = brute_nearest(p, g)
    d_gp, i_gp = brute_nearest(g, p)
    un = lambda n: np.asarray(n, np.float64) / np.linalg.norm(np.asarray(n, np.float64), axis=1,
                                                              keepdims=True)
    pn, gn = un(pn), un(gn)
    out = {"accuracy": d_pg.mean(), "completeness": d_gp.mean(), "cd": d_pg.mean() + d_gp.mean(),
           "nc": 0.5 * (np.abs((pn * gn[i_pg]).sum(1)).mean()
                        + np.abs((gn * pn[i_gp]).sum(1)).mean())}
    for t in thresholds:
        prec, rec = np.mean(d_pg < t), np.mean(d_gp < t)
        out[M.threshold_key(t)] = 0.0 if prec + rec == 0 else 2 * prec * rec / (prec + rec)
        out[M.threshold_key(t, "precision")] = prec
        out[M.threshold_key(t, "recall")] = rec
    return out


def test_scores_equal_brute_force_on_real_samples(clouds):
    p, pn, g, gn = clouds
    t = M.DEFAULT_THRESHOLDS
    ref = brute_scores(p, pn, g, gn, t)
    for workers in (-1, 1):
        got = M.score_point_clouds(p, g, pn, gn, workers=workers)
        for k, v in ref.items():
            if k.startswith(("fs@", "precision@", "recall@")):
                assert got[k] == pytest.approx(v, abs=1e-15), (workers, k)  # exact counts
            elif k.startswith(("nc", "normals_")):  # float32 normals made unit in float32
                assert got[k] == pytest.approx(v, rel=1e-6), (workers, k)
            else:
                assert got[k] == pytest.approx(v, rel=1e-12, abs=1e-15), (workers, k)
    # the prediction the smaller cloud (the other one's tree then builds on the thread)
    ref_swapped = brute_scores(g, gn, p, pn, t)
    got = M.score_point_clouds(g, p, gn, pn)
    for k in ("cd", "accuracy", "completeness", "fs@0.5", "fs@1"):
        assert got[k] == pytest.approx(ref_swapped[k], rel=1e-12, abs=1e-15), k
    assert got["nc"] == pytest.approx(ref_swapped["nc"], rel=1e-6)
    # float64 normals are made unit in float64: NC exact too
    got = M.score_point_clouds(p, g, pn.astype(np.float64), gn.astype(np.float64))
    assert got["nc"] == pytest.approx(ref["nc"], rel=1e-12)
    # and the counts are not trivial: the thresholds split the distances
    assert 0.05 < ref["fs@0.5"] < 0.95 and ref["fs@20"] == 1.0


def test_ordered_queries_answer_as_unordered_ones(clouds):
    p, _, g, _ = clouds
    d, i = M.nearest(p, g)
    d_ref, i_ref = cKDTree(np.asarray(g, np.float64)).query(np.asarray(p, np.float64), k=1)
    np.testing.assert_array_equal(d, d_ref)  # bit-identical distances
    assert (i == i_ref).mean() > 0.999  # indices differ only at exact ties, if any
    d1, i1 = M.nearest(p, g, workers=1)
    np.testing.assert_array_equal(d1, d)
    np.testing.assert_array_equal(i1, i)


def test_morton_order_is_a_permutation_that_keeps_neighbours_close(clouds):
    p = clouds[0]
    order = M.morton_order(p)
    assert np.array_equal(np.sort(order), np.arange(len(p)))
    step_sorted = np.linalg.norm(np.diff(p[order], axis=0), axis=1).mean()
    step_random = np.linalg.norm(np.diff(p, axis=0), axis=1).mean()
    assert step_sorted < 0.1 * step_random
    assert M.morton_order(p[:1]).tolist() == [0]
    assert M.morton_order(np.zeros((5, 3))).tolist() == sorted(M.morton_order(np.zeros((5, 3))))


def test_matches_the_original_eval_mesh_definitions(clouds):
    pytest.importorskip("pykdtree")
    spec = importlib.util.spec_from_file_location("bench_metrics", REPO / "benchmarks" /
                                                  "metrics.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    p, pn, g, gn = clouds
    orig = bench.original_scores(p, pn, g, gn)
    ours = M.score_point_clouds(p, g, pn, gn)
    assert ours["cd"] == pytest.approx(float(orig["cd"]), rel=1e-5)
    assert ours["nc"] == pytest.approx(float(orig["nc"]), rel=1e-5)
    for t in M.DEFAULT_THRESHOLDS:  # float32 distances may move a point across a threshold
        k = M.threshold_key(t)
        assert ours[k] == pytest.approx(float(orig[k]), abs=5e-4), k


def test_order_free_matching_gives_the_same_scores_as_the_callers_order(clouds):
    p, pn, g, gn = clouds
    a = M.match_point_clouds(p, g, pn, gn)
    b = M.match_point_clouds(p, g, pn, gn, caller_order=False)
    # the same multisets of distances and normal terms, in another order
    for x, y in ((a.pred_to_gt, b.pred_to_gt), (a.gt_to_pred, b.gt_to_pred),
                 (a.pred_normal_dot, b.pred_normal_dot), (a.gt_normal_dot, b.gt_normal_dot)):
        np.testing.assert_array_equal(np.sort(x), np.sort(y))
    assert not np.array_equal(a.pred_to_gt, b.pred_to_gt)  # really another order
    sa, sb = M.scores_from_matching(a), M.scores_from_matching(b)
    assert sa.keys() == sb.keys()
    for k in sa:
        assert sb[k] == pytest.approx(sa[k], rel=1e-12, abs=1e-15), k
    # caller order: the index of each point's neighbour really is its nearest point
    d_ref, _ = cKDTree(np.asarray(g, np.float64)).query(np.asarray(p, np.float64), k=1)
    np.testing.assert_array_equal(a.pred_to_gt, d_ref)
    np.testing.assert_allclose(np.linalg.norm(p.astype(np.float64) - g[a.pred_nearest], axis=1),
                               d_ref, rtol=1e-6)


def test_zero_and_non_finite_normals_count_as_zero_not_nan(clouds):
    p, pn, g, gn = clouds
    pn = pn.copy()
    pn[:3] = [[np.nan, 0, 1], [0, 0, 0], [np.inf, 0, 0]]
    s = M.score_point_clouds(p, g, pn, gn)
    assert np.isfinite(s["nc"])
    m = M.match_point_clouds(p, g, pn, gn)
    assert m.pred_normal_dot[:3].tolist() == [0.0, 0.0, 0.0]
    rest = m.pred_normal_dot[3:]  # the rest: real |n . n_nn| of unit normals
    assert np.all(np.isfinite(rest)) and np.all((rest >= 0) & (rest <= 1 + 1e-6))
    assert rest.mean() > 0.5


def test_finite_check_catches_nan_and_inf_and_survives_overflow():
    big = np.full((4, 3), 3e38, dtype=np.float32)  # finite, but its sum overflows
    assert M._all_finite(big)
    for bad in (np.nan, np.inf, -np.inf):
        x = np.zeros((5, 3), dtype=np.float32)
        x[2, 1] = bad
        assert not M._all_finite(x)
    with pytest.warns(M.EmptyPredictionWarning):
        s = M.score_point_clouds(np.array([[0.0, 0.0, np.nan]]), np.zeros((2, 3)))
    assert s["cd"] == 2 * M.MAX_DISTANCE
