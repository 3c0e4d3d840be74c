"""SDF samples are stored in a uniformly random order, and ``Dataset.sdf`` draws a training
sample from them as one window of consecutive rows (real build, real HDF5 shards).

The geometry stage's samplers end with one permutation of all rows (``shuffle_rows``) and
mark the group ``sdf_order = "shuffled"``; on such a group a draw of n rows is the window of
n consecutive rows (wrapping at the end) from a uniform random offset. Groups without the
mark (``tests/data/schema1``, written before it) keep the draw from all rows."""

from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from conftest import TINY_MODELS, make_tree
from shapegen_data.cli import main
from shapegen_data.geometry.distance import MeshDistance
from shapegen_data.geometry.sampling import (FAR_BAND, NEAR_BAND, PAPER_FRACTIONS,
                                             SDF_ORDER_ATTR, SDF_ORDER_SHUFFLED, sample_band,
                                             sample_sdf, sample_uniform, split_counts)
from shapegen_data.seeding import rng_for
from shapegen_data.shards import open_dataset

SCHEMA1 = Path(__file__).parent / "data" / "schema1"
N_SDF = 3000


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A geometry-only build of the mug (N_SDF SDF samples) -> (dataset folder, uid)."""
    tmp = tmp_path_factory.mktemp("sdf_reads")
    tree = make_tree(tmp / "tree", models=TINY_MODELS[:1])
    out = tmp / "ds"
    r = CliRunner().invoke(main, ["build", str(tree), "--out", str(out), "--source", "shapenet",
                                  "--subset", "all", "--stages", "geometry",
                                  "--sdf-points", str(N_SDF), "--surface-points", "500",
                                  "--iou-points", "500", "--grid-resolution", "48",
                                  "--workers", "1"])
    assert r.exit_code == 0, r.output
    ds = open_dataset(out)
    assert len(ds.uids) == 1
    return out, ds.uids[0]


def _stored(out: Path, uid: str) -> dict:
    return open_dataset(out).geometry(uid, ("sdf_points", "sdf_values", "mesh_vertices",
                                            "mesh_faces"))


def test_the_stored_samples_are_one_permutation_of_the_unshuffled_draws(built):
    out, uid = built
    g = _stored(out, uid)
    assert g["attrs"][SDF_ORDER_ATTR] == SDF_ORDER_SHUFFLED
    # The stage's draws again from its own stream, on the stored mesh: the bands in order,
    # then the permutation that is the stream's last draw.
    sdf = MeshDistance(g["mesh_vertices"].astype(np.float64), g["mesh_faces"].astype(np.int64))
    rng = rng_for(0, uid, "geometry", "sdf")
    n_near, n_mid, n_uni = split_counts(N_SDF, PAPER_FRACTIONS)
    parts = [sample_band(sdf, sdf.vertices, sdf.faces, n_near, 0.0, NEAR_BAND, rng),
             sample_band(sdf, sdf.vertices, sdf.faces, n_mid, NEAR_BAND, FAR_BAND, rng),
             sample_uniform(sdf, n_uni, rng)]
    p = np.concatenate([x[0] for x in parts])
    v = np.concatenate([x[1] for x in parts]).astype(np.float32)
    order = rng.permutation(N_SDF)
    assert np.array_equal(g["sdf_points"], p[order])
    assert np.array_equal(g["sdf_values"], v[order])  # each point keeps its own value
    # the same multiset of (point, value) rows as the unshuffled draws
    rows = lambda a, b: np.sort(np.concatenate([a, b[:, None]], axis=1).view("f4,f4,f4,f4"),
                                axis=0)
    assert np.array_equal(rows(g["sdf_points"], g["sdf_values"]), rows(p, v))
    # ...and spread: each quarter of the stored rows holds about the near band's share (in
    # draw order the first quarter would hold only near points, the last only far ones)
    near = np.abs(g["sdf_values"]) < NEAR_BAND
    quarters = near.reshape(4, -1).mean(axis=1)
    assert np.all(np.abs(quarters - near.mean()) < 0.1), quarters
    assert sample_sdf("paper", sdf, sdf.vertices, sdf.faces, 64, np.random.default_rng(0)
                      )[2] == {SDF_ORDER_ATTR: SDF_ORDER_SHUFFLED}


def _window_start(p: np.ndarray, stored: np.ndarray) -> int:
    """The stored row of p's first point; asserts p is the window of len(p) consecutive
    stored rows (mod N) from there."""
    hits = np.flatnonzero(np.all(stored == p[0], axis=1))
    assert len(hits) == 1
    start = int(hits[0])
    rows = (start + np.arange(len(p))) % len(stored)
    assert np.array_equal(p, stored[rows])
    return start


def test_a_draw_is_a_window_of_stored_rows_with_their_values(built):
    out, uid = built
    g = _stored(out, uid)
    ds = open_dataset(out)
    wrapped = 0
    for seed in range(40):
        p, d = ds.sdf(uid, 700, np.random.default_rng(seed))
        assert p.shape == (700, 3) and d.shape == (700,)
        assert p.dtype == np.float32 and d.dtype == np.float32
        start = _window_start(p, g["sdf_points"])
        rows = (start + np.arange(700)) % N_SDF
        assert np.array_equal(d, g["sdf_values"][rows])
        assert len(np.unique(rows)) == 700  # without replacement
        wrapped += start + 700 > N_SDF
        # a fixed generator gives the same draw
        p2, d2 = ds.sdf(uid, 700, np.random.default_rng(seed))
        assert np.array_equal(p, p2) and np.array_equal(d, d2)
    assert wrapped > 0  # some windows ran past the end and went on at row 0


def test_windows_start_anywhere_so_every_row_is_drawn_alike(built):
    out, uid = built
    g = _stored(out, uid)
    ds = open_dataset(out)
    rng = np.random.default_rng(123)
    n, draws = 300, 2000
    cover = np.zeros(N_SDF, dtype=np.int64)
    starts = []
    for _ in range(draws):
        p, _ = ds.sdf(uid, n, rng)
        s = _window_start(p, g["sdf_points"])
        starts.append(s)
        cover[(s + np.arange(n)) % N_SDF] += 1
    assert cover.min() > 0  # every stored row is drawn
    # Uniform offsets on the circle cover each row draws * n / N = 200 times on average; a
    # window kept inside [0, N - n] would cover the first rows about once in N - n draws.
    expect = draws * n / N_SDF
    assert cover.min() > 0.6 * expect and cover.max() < 1.4 * expect, (cover.min(), cover.max())
    hist = np.bincount(np.asarray(starts) * 10 // N_SDF, minlength=10)
    assert hist.min() > 0.6 * draws / 10, hist  # offsets spread over the whole range


def test_reads_through_hdf5_match_the_direct_reads(built, tmp_path):
    out, uid = built
    ds = open_dataset(out)
    s = ds._sdf_arrays(uid)
    assert s.shuffled and all(r is not None for r in s.raw)  # the writer's plain layout
    direct = ds.sdf(uid, 900, np.random.default_rng(5))
    s.raw = (None, None)  # as for a dataset HDF5 must decode
    via_h5 = ds.sdf(uid, 900, np.random.default_rng(5))
    assert all(np.array_equal(a, b) for a, b in zip(direct, via_h5))

    # A chunked, compressed copy of the same group: no raw offset, HDF5 decodes, same rows.
    other = tmp_path / "chunked"
    shutil.copytree(out, other)
    rel = open_dataset(other).info(uid)["geometry"]
    with h5py.File(other / rel, "a") as f:
        grp = f[f"objects/{uid}"]
        for name in ("sdf_points", "sdf_values"):
            data = grp[name][()]
            del grp[name]
            grp.create_dataset(name, data=data, chunks=(512,) + data.shape[1:],
                               compression="gzip")
    ds2 = open_dataset(other)
    assert ds2._sdf_arrays(uid).raw == (None, None)
    chunked = ds2.sdf(uid, 900, np.random.default_rng(5))
    assert all(np.array_equal(a, b) for a, b in zip(direct, chunked))


def test_asking_for_all_rows_or_more_draws_from_all_of_them(built):
    out, uid = built
    g = _stored(out, uid)
    ds = open_dataset(out)
    for n, replace in ((N_SDF, False), (N_SDF + 500, True)):
        p, d = ds.sdf(uid, n, np.random.default_rng(3))
        idx = np.random.default_rng(3).choice(N_SDF, size=n, replace=replace)
        assert np.array_equal(p, g["sdf_points"][idx]) and np.array_equal(d, g["sdf_values"][idx])


def test_an_unmarked_dataset_draws_from_all_rows_as_before(tmp_path):
    v1 = tmp_path / "v1"
    shutil.copytree(SCHEMA1, v1)
    ds = open_dataset(v1)
    uid = ds.uids[0]
    g = ds.geometry(uid)
    assert SDF_ORDER_ATTR not in g["attrs"]
    total = len(g["sdf_points"])
    assert not ds._sdf_arrays(uid).shuffled
    for n in (256, total + 10):
        p, d = ds.sdf(uid, n, np.random.default_rng(9))
        idx = np.random.default_rng(9).choice(total, size=n, replace=n > total)
        assert np.array_equal(p, g["sdf_points"][idx]) and np.array_equal(d, g["sdf_values"][idx])


def test_a_pickled_reader_draws_the_same_rows(built):
    out, uid = built
    ds = open_dataset(out)
    first = ds.sdf(uid, 400, np.random.default_rng(11))  # handles and offsets cached here
    clone = pickle.loads(pickle.dumps(ds))
    again = clone.sdf(uid, 400, np.random.default_rng(11))
    assert all(np.array_equal(a, b) for a, b in zip(first, again))
    ds.close()
    clone.close()


def test_a_draw_in_two_halves_is_the_same_draw(built, tmp_path):
    """sdf_draw (rows chosen, disk asked) then read() gives what sdf gives, and leaves the
    generator where sdf leaves it: the trainer's items do not depend on which it calls."""
    out, uid = built
    v1 = tmp_path / "v1"
    shutil.copytree(SCHEMA1, v1)
    for ds, u in ((open_dataset(out), uid), (open_dataset(v1), open_dataset(v1).uids[0])):
        for n in (500, 10 ** 6):
            a, b = np.random.default_rng(21), np.random.default_rng(21)
            one = ds.sdf(u, n, a)
            draw = ds.sdf_draw(u, n, b)
            if ds.scenes:  # a view read in between, as the trainer does
                ds.view(u, ds.scenes[0], 0)
            two = draw.read()
            assert all(np.array_equal(x, y) for x, y in zip(one, two))
            assert a.integers(1 << 30) == b.integers(1 << 30)
