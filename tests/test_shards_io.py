"""Shard writer and reader round trips on real HDF5 files."""

import multiprocessing as mp
import pickle

import h5py
import numpy as np
import pytest

from shapegen_data.errors import ShardError
from shapegen_data.shards import open_dataset
from shapegen_data.shards import reader as reader_module
from shapegen_data.shards.index import DatasetState
from shapegen_data.shards.writer import ShardWriter


def _geometry(rng, n=5000):
    return {
        "sdf_points": rng.uniform(-0.6, 0.6, (n, 3)).astype(np.float32),
        "sdf_values": rng.normal(0, 0.1, n).astype(np.float32),
        "surface_points": rng.normal(size=(100, 3)).astype(np.float32),
        "surface_normals": np.tile(np.float32([0, 0, 1]), (100, 1)),
        "iou_points": rng.uniform(-0.6, 0.6, (200, 3)).astype(np.float32),
        "iou_occupancy": rng.random(200) < 0.3,
        "mesh_vertices": rng.normal(size=(10, 3)).astype(np.float32),
        "mesh_faces": rng.integers(0, 10, (12, 3)).astype(np.int32),
    }


def _render(rng, v=4, h=16):
    depth = np.where(rng.random((v, h, h)) < 0.5, 2.0, 0.0).astype(np.float32)
    return {
        "rgb": rng.integers(0, 255, (v, h, h, 3), dtype=np.uint8),
        "depth": depth,
        "normal": np.where(depth[..., None] > 0, np.float16([0, 0, -1]), 0).astype(np.float16),
        "mask": depth > 0,
        "K": np.eye(3, dtype=np.float32),
        "world_to_camera": np.tile(np.eye(4, dtype=np.float32), (v, 1, 1)),
        "azimuth": np.arange(v, dtype=np.float32),
        "elevation": np.zeros(v, np.float32),
        "object_rotation": np.eye(3, dtype=np.float32),
    }


@pytest.fixture()
def dataset(tmp_path):
    rng = np.random.default_rng(0)
    out = tmp_path / "ds"
    geo = {u: _geometry(rng) for u in ("a", "b")}
    ren = {u: _render(rng) for u in ("a", "b")}
    with DatasetState(out) as st:
        for kind, data, rel in [("geometry", geo, "geometry/shard-00000.h5"),
                                ("render", ren, "renders/basic/shard-00000.h5")]:
            w = ShardWriter(out / rel, kind=kind, key="k", per_view=kind == "render")
            for uid, arrays in data.items():
                w.add(uid, arrays, {"dataset": "x", "category": "c", "note": {"a": 1}})
            entry = w.close()
            entry["path"] = rel
            st.add_shard(entry)
        for uid in geo:
            st.objects[uid] = {"split": "train" if uid == "a" else "test",
                               "geometry": "geometry/shard-00000.h5",
                               "renders": {"basic": "renders/basic/shard-00000.h5"}}
        st.index["renders"]["basic"] = {"scene": {}, "scene_hash": ""}
        st.save()
    return out, geo, ren


def test_round_trip(dataset):
    out, geo, ren = dataset
    ds = open_dataset(out)
    assert ds.uids == ["a", "b"] and ds.scenes == ["basic"]
    assert ds.subset("train") == ["a"]
    g = ds.geometry("b")
    for k, v in geo["b"].items():
        assert g[k].dtype == v.dtype and np.array_equal(g[k], v)
    assert g["attrs"]["note"] == {"a": 1}
    v = ds.view("a", "basic", 2)
    assert np.array_equal(v["rgb"], ren["a"]["rgb"][2])
    assert np.array_equal(v["depth"], ren["a"]["depth"][2])
    assert v["K"].shape == (3, 3) and v["world_to_camera"].shape == (4, 4)
    with pytest.raises(IndexError):
        ds.view("a", "basic", 4)
    with pytest.raises(KeyError):
        ds.view("zzz", "basic", 0)


def _lights(rng, v=4):
    return {"light_on": rng.random((v, 2)) < 0.5,
            "light_position": rng.normal(size=(v, 2, 3)).astype(np.float32),
            "light_power": rng.uniform(100, 500, (v, 2)).astype(np.float32),
            "light_temperature": rng.uniform(3000, 9000, (v, 2)).astype(np.float32),
            "light_size": rng.uniform(0, 1, (v, 2)).astype(np.float32)}


def _write_render_set(out, ren, old_way: bool):
    """A one-shard dataset of the render groups ``ren``; ``old_way``: as shards were written
    before view_meta (the separate datasets only)."""
    rel = "renders/basic/shard-00000.h5"
    with DatasetState(out) as st:
        w = ShardWriter(out / rel, kind="render", key="k", per_view=True)
        for uid, arrays in ren.items():
            w.add(uid, arrays, {"dataset": "x", "category": "c"})
        if old_way:
            for uid in ren:
                del w.file[f"objects/{uid}/view_meta"]
        entry = w.close()
        entry["path"] = rel
        st.add_shard(entry)
        for uid in ren:
            st.objects[uid] = {"split": "train", "renders": {"basic": rel}}
        st.index["renders"]["basic"] = {"scene": {}, "scene_hash": ""}
        st.save()
    return out


def test_a_view_reads_its_images_and_one_packed_metadata_object(tmp_path):
    """view_meta holds every per-view field (and K, object_rotation) beside the datasets the
    contract names; a view reads the images asked for; a shard written before view_meta
    (separate datasets only) reads the same."""
    rng = np.random.default_rng(4)
    ren = {u: {**_render(rng), **_lights(rng)} for u in ("a", "b")}
    ren["b"]["albedo"] = rng.integers(0, 255, (4, 16, 16, 3), dtype=np.uint8)
    new = open_dataset(_write_render_set(tmp_path / "new", ren, old_way=False))
    old = open_dataset(_write_render_set(tmp_path / "old", ren, old_way=True))
    with h5py.File(tmp_path / "new/renders/basic/shard-00000.h5") as f:
        packed = f["objects/a/view_meta"][()]
        assert packed.shape == (4,)
        for k in ("world_to_camera", "azimuth", "light_position", "light_on"):
            assert np.array_equal(packed[k], ren["a"][k]) and f["objects/a"][k].shape
        assert np.array_equal(packed["K"][2], ren["a"]["K"])
    with h5py.File(tmp_path / "old/renders/basic/shard-00000.h5") as f:
        assert "view_meta" not in f["objects/a"]
    for uid in ("a", "b"):
        for i in range(4):
            a, b = new.view(uid, "basic", i), old.view(uid, "basic", i)
            assert sorted(a) == sorted(b)
            for k in a:
                assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k
                want = ren[uid][k] if k in ("K", "object_rotation") else ren[uid][k][i]
                assert np.array_equal(a[k], want), k
        assert new.num_views(uid, "basic") == old.num_views(uid, "basic") == 4
        assert "view_meta" not in new.renders(uid, "basic")
    assert "albedo" in new.view("b", "basic", 0) and "albedo" not in new.view("a", "basic", 0)
    only = new.view("a", "basic", 3, fields=("rgb",))
    assert np.array_equal(only["rgb"], ren["a"]["rgb"][3])
    assert "depth" not in only and "normal" not in only and "mask" not in only
    assert np.array_equal(only["world_to_camera"], ren["a"]["world_to_camera"][3])
    only["K"][0, 0] = 99.0  # the caller's copy: the cached metadata stays as read
    assert new.view("a", "basic", 3, fields=())["K"][0, 0] == ren["a"]["K"][0, 0]


def test_views_are_chunked_one_per_chunk(dataset):
    out, _, _ = dataset
    with h5py.File(out / "renders/basic/shard-00000.h5") as f:
        for name in ("rgb", "depth", "normal", "mask"):
            d = f["objects/a"][name]
            assert d.chunks == (1,) + d.shape[1:]
        for name in ("depth", "normal", "mask"):  # half zeros: gzip pays
            assert f["objects/a"][name].compression == "gzip"
        # the fixture's rgb is uniform noise, which gzip cannot shrink: stored raw
        assert f["objects/a/rgb"].compression is None


def test_an_image_that_compresses_is_stored_with_gzip(tmp_path):
    rng = np.random.default_rng(4)
    flat = _render(rng)
    flat["rgb"][:] = 255  # a plain background
    flat["rgb"][:, 4:9, 4:9] = rng.integers(0, 255, (4, 5, 5, 3), dtype=np.uint8)
    w = ShardWriter(tmp_path / "s.h5", kind="render", key="k", per_view=True)
    w.add("a", flat, {})
    w.close()
    with h5py.File(tmp_path / "s.h5") as f:
        assert f["objects/a/rgb"].compression == "gzip"
        assert np.array_equal(f["objects/a/rgb"][()], flat["rgb"])


def test_direct_chunk_reads_equal_hdf5s(dataset, monkeypatch):
    """The reader decodes view chunks itself (raw, gzip, gzip + shuffle); every view of
    every image array equals HDF5's own read, and a filter it does not decode (lzf) or a
    layout other than one view per chunk goes through HDF5 with the same result."""
    out, _, ren = dataset
    assert reader_module._libdeflate is not None  # a declared dependency
    for inflater in (reader_module._libdeflate, None):  # libdeflate, then zlib's fallback
        monkeypatch.setattr(reader_module, "_libdeflate", inflater)
        ds = open_dataset(out)
        r = ds._render_object("a", "basic")
        assert all(r.direct(k) is not None for k in ("rgb", "depth", "normal", "mask"))
        for i in range(4):
            v = ds.view("a", "basic", i)
            for k in ("rgb", "depth", "normal", "mask"):
                assert v[k].dtype == ren["a"][k].dtype, k
                assert np.array_equal(v[k], ren["a"][k][i]), k
        ds.close()
    with h5py.File(out / "renders/basic/shard-00000.h5", "a") as f:
        g = f["objects/b"]
        for k, opts in (("normal", dict(chunks=(1, 16, 16, 3), compression="lzf")),
                        ("depth", dict(chunks=(2, 16, 16), compression="gzip"))):
            del g[k]
            g.create_dataset(k, data=ren["b"][k], **opts)
    ds = open_dataset(out)
    r = ds._render_object("b", "basic")
    assert r.direct("normal") is None and r.direct("depth") is None
    for i in range(4):
        v = ds.view("b", "basic", i)
        for k in ("rgb", "depth", "normal", "mask"):
            assert np.array_equal(v[k], ren["b"][k][i]), k


def test_a_corrupt_view_chunk_is_an_error_naming_the_file(dataset):
    out, _, _ = dataset
    path = out / "renders/basic/shard-00000.h5"
    with h5py.File(path) as f:
        info = f["objects/a/depth"].id.get_chunk_info_by_coord((2, 0, 0))
    with open(path, "r+b") as fh:  # garble view 2's gzip stream
        fh.seek(info.byte_offset + 2)
        fh.write(bytes(16))
    ds = open_dataset(out)
    with pytest.raises(ShardError, match=r"shard-00000\.h5.*objects/a/depth view 2"):
        ds.view("a", "basic", 2, fields=("depth",))


def test_sdf_samples_come_from_the_stored_arrays(dataset):
    out, geo, _ = dataset
    ds = open_dataset(out)
    p, d = ds.sdf("a", 2048, np.random.default_rng(1))
    assert p.shape == (2048, 3) and d.shape == (2048,)
    table = {tuple(x): y for x, y in zip(geo["a"]["sdf_points"], geo["a"]["sdf_values"])}
    assert all(table[tuple(x)] == y for x, y in zip(p, d))
    assert len({tuple(x) for x in p}) == 2048  # without replacement
    p2, _ = ds.sdf("a", 2048, np.random.default_rng(1))
    assert np.array_equal(p, p2)


def _read_in_child(ds, q):
    q.put(ds.view("b", "basic", 1)["rgb"].sum())


def test_dataset_pickles_into_spawned_workers(dataset):
    out, _, ren = dataset
    ds = open_dataset(out)
    ds.view("a", "basic", 0)  # open handles in the parent first
    clone = pickle.loads(pickle.dumps(ds))
    assert clone._files == {} or len(clone._files) == 0
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_read_in_child, args=(ds, q))
    p.start()
    got = q.get(timeout=60)
    p.join()
    assert got == ren["b"]["rgb"][1].sum()


def test_identical_content_gives_identical_bytes(tmp_path):
    rng = np.random.default_rng(3)
    arrays = _geometry(rng)
    paths = []
    for i in range(2):
        w = ShardWriter(tmp_path / f"s{i}.h5", kind="geometry", key="k")
        w.add("u", arrays, {"x": 1})
        w.close()
        paths.append(tmp_path / f"s{i}.h5")
    assert paths[0].read_bytes() == paths[1].read_bytes()


def test_aborted_shard_leaves_nothing_under_its_name(tmp_path):
    rng = np.random.default_rng(4)
    w = ShardWriter(tmp_path / "shard-00000.h5", kind="geometry", key="k")
    w.add("u", _geometry(rng), {})
    w.abort()
    assert not (tmp_path / "shard-00000.h5").exists()
    assert list(tmp_path.iterdir()) == []


def test_second_writer_is_refused(tmp_path):
    from shapegen_data.errors import InputError
    with DatasetState(tmp_path / "ds"):
        with pytest.raises(InputError, match="another shapegen process"):
            DatasetState(tmp_path / "ds")


def test_verify_checks_view_meta_against_the_datasets(tmp_path):
    """A render group whose packed view_meta disagrees with its own datasets (checksums
    right) is a problem verify names; a consistent one passes."""
    from synthetic import SyntheticDataset
    from shapegen_data.shards.verify import verify_report
    from shapegen_data.shards.writer import view_meta

    good = SyntheticDataset(2, views=3, resolution=16).write(tmp_path / "good")
    def render_problems(out):  # (synthetic geometry lacks the geometry stage's attributes)
        return [p for p in verify_report(out, workers=1).problems if p.startswith("renders/")]

    assert render_problems(good) == []
    bad = SyntheticDataset(2, views=3, resolution=16).write(tmp_path / "bad")
    rel = "renders/basic/shard-00000.h5"
    ds = open_dataset(bad)
    arrays = {u: {k: v for k, v in ds.renders(u, "basic").items() if k != "attrs"}
              for u in ds.uids}
    attrs = {u: ds.renders(u, "basic")["attrs"] for u in ds.uids}
    ds.close()
    packed = view_meta(arrays[ds.uids[1]])
    packed["azimuth"][1] += 10.0  # a wrong angle in the packed copy only
    arrays[ds.uids[1]]["view_meta"] = packed
    w = ShardWriter(bad / rel, kind="render", key="synthetic", scene="basic", per_view=True)
    for u in sorted(arrays):
        w.add(u, arrays[u], attrs[u])
    entry = w.close()
    with DatasetState(bad) as st:
        st.add_shard({**entry, "path": rel, "kind": "render"})
        st.save()
    problems = render_problems(bad)
    assert any("view_meta field azimuth disagrees" in p for p in problems), problems
    assert len(problems) == 1
