"""The index database (schema shapegen/2): schema-1 datasets read as they are and migrated,
readers beside a writer, per-process connections, the streamed JSON form, verify's report,
and commits off the local executor's dispatch path.

``tests/data/schema1`` is a real dataset written by the release before the database
(geometry + basic, 3 objects and one broken mesh, 2 views of 32 px): made with that
release's ``shapegen build ... --scene basic --views 2 --resolution 32 --samples 2
--sdf-points 2000 --surface-points 1000 --iou-points 1000 --grid-resolution 48
--shard-size 2``."""

from __future__ import annotations

import json
import pickle
import shutil
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from shapegen_data.cli import main
from shapegen_data.shards import open_dataset, read_index
from shapegen_data.shards.index import DatasetState, write_index
from shapegen_data.shards.verify import verify_report

SCHEMA1 = Path(__file__).parent / "data" / "schema1"


def _copy_v1(tmp_path: Path) -> Path:
    dst = tmp_path / "v1"
    shutil.copytree(SCHEMA1, dst)
    return dst


def _arrays(out: Path) -> dict[str, np.ndarray]:
    ds = open_dataset(out)
    got = {}
    for uid in ds.uids:
        for k, v in ds.geometry(uid).items():
            if k != "attrs":
                got[f"{uid}/geometry/{k}"] = v
        for scene in ds.info(uid).get("renders", {}):
            for k, v in ds.renders(uid, scene).items():
                if k != "attrs":
                    got[f"{uid}/{scene}/{k}"] = v
    return got


def _tree(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*"))
            if p.is_file()}


# --------------------------------------------------------------------------- schema 1
def test_a_schema1_dataset_opens_read_only_as_it_is(tmp_path):
    v1 = _copy_v1(tmp_path)
    before = _tree(v1)
    index = json.loads((v1 / "index.json").read_text())
    ds = open_dataset(v1)
    live = sorted(u for u, o in index["objects"].items() if o.get("geometry"))
    assert ds.uids == live and len(live) == 3
    assert len(ds.objects) == 4  # the broken mesh is in the index, not in uids
    assert ds.scenes == ["basic"] and ds.config == index["config"]
    uid = live[0]
    assert ds.geometry(uid)["sdf_values"].shape == (2000,)
    assert ds.view(uid, "basic", 1)["rgb"].shape == (32, 32, 3)
    assert ds.select("train", "basic") == sorted(u for u in live
                                                 if index["objects"][u]["split"] == "train")
    assert read_index(v1)["objects"] == index["objects"]
    r = CliRunner().invoke(main, ["verify", str(v1), "--workers", "1"])
    assert r.exit_code == 0, r.output
    assert _tree(v1) == before  # nothing written: no database, no lock, no log line


def test_the_trainers_dataset_reads_a_schema1_dataset(tmp_path):
    pytest.importorskip("torch")
    from shapegen_data.sdfnet.data import ViewDataset, select_uids
    v1 = _copy_v1(tmp_path)
    reader = open_dataset(v1)
    uids = select_uids(reader, "all", "basic")
    assert uids == reader.uids
    item = ViewDataset(str(v1), uids, "basic", input_kind="img", n_points=64,
                       image_size=32)[(0, 0)]
    assert item["inputs"].shape == (3, 32, 32) and item["points"].shape == (64, 3)


def test_migrate_converts_once_and_the_result_reads_the_same(tmp_path):
    v1 = _copy_v1(tmp_path)
    old_text = (v1 / "index.json").read_text()
    old_index = json.loads(old_text)
    before = _arrays(v1)
    log_before = (v1 / "failures.jsonl").read_text()
    r = CliRunner().invoke(main, ["migrate", str(v1)])
    assert r.exit_code == 0 and "converted" in r.output, r.output
    assert (v1 / "index.sqlite").is_file() and not (v1 / "index.json").exists()
    assert (v1 / "index.json.schema1").read_text() == old_text  # kept, renamed
    r = CliRunner().invoke(main, ["migrate", str(v1)])
    assert r.exit_code == 0 and "already" in r.output
    after = _arrays(v1)
    assert sorted(after) == sorted(before)
    for k in before:
        assert after[k].dtype == before[k].dtype and np.array_equal(after[k], before[k]), k
    # the whole index, in the schema-1 form, is what index.json held (but the schema)
    r = CliRunner().invoke(main, ["inspect", str(v1), "--index"])
    assert r.exit_code == 0
    printed = json.loads(r.output)
    assert printed["schema"] == "shapegen/2"
    assert {k: v for k, v in printed.items() if k != "schema"} == \
        {k: v for k, v in old_index.items() if k != "schema"}
    r = CliRunner().invoke(main, ["verify", str(v1), "--workers", "2"])
    assert r.exit_code == 0 and "is consistent" in r.output, r.output
    assert (v1 / "failures.jsonl").read_text() == log_before


def test_opening_a_schema1_dataset_for_writing_converts_it_and_appends_the_log(tmp_path):
    v1 = _copy_v1(tmp_path)
    log_before = (v1 / "failures.jsonl").read_text().splitlines()
    with DatasetState(v1) as st:  # what `shapegen build` opens
        assert st.migrated
        (uid,) = st.failures()
        st.record_failure(uid, "render:basic", "again", "", cls="transient", attempts=2)
        st.save()
    lines = (v1 / "failures.jsonl").read_text().splitlines()
    assert lines[:len(log_before)] == log_before and len(lines) == len(log_before) + 1
    assert json.loads(lines[-1])["attempts"] == 2
    assert read_index(v1)["failures"][uid]["render:basic"]["error"] == "again"


# --------------------------------------------------------------------------- readers
def _synthetic_index(n: int) -> dict:
    objects = {f"u{i:06d}": {"dataset": "fake", "category": "c", "split": "train",
                             "geometry": f"geometry/shard-{i // 100:05d}.h5",
                             "renders": {"basic": f"renders/basic/shard-{i // 100:05d}.h5"}}
               for i in range(n)}
    return {"schema": "shapegen/1", "config": {"poses": {"views": 2}}, "config_hash": "h",
            "objects": objects, "shards": [], "renders": {"basic": {"scene": {}}},
            "failures": {}, "plans": {}}


def test_a_pickled_reader_does_not_carry_the_index(tmp_path):
    """What a DataLoader worker receives is the same few bytes for 10 or 5000 objects: it
    opens its own connection and reads only the rows it asks for."""
    sizes = []
    for i, n in enumerate((10, 5000)):
        out = tmp_path / f"d{i}"  # paths of one length: the pickle holds the path
        out.mkdir()
        write_index(out, _synthetic_index(n))
        ds = open_dataset(out)
        assert len(ds.uids) == n and ds.info("u000003")["split"] == "train"
        blob = pickle.dumps(ds)
        sizes.append(len(blob))
        worker = pickle.loads(blob)
        assert worker.info(f"u{n - 1:06d}")["geometry"].startswith("geometry/")
        assert worker._conn is not ds._conn
    assert sizes[0] == sizes[1]


def test_readers_see_each_committed_unit_and_nothing_before(tmp_path):
    out = tmp_path / "ds"
    with DatasetState(out) as st:
        st.objects["a"] = {"split": "train", "geometry": "geometry/shard-00000.h5"}
        st.save()
        reader = open_dataset(out)
        assert reader.select("train", geometry=True) == ["a"]
        st.objects["b"] = {"split": "train", "geometry": "geometry/shard-00000.h5"}
        st.add_shard({"path": "geometry/shard-00000.h5", "sha256": "x", "bytes": 1})
        assert "b" not in reader.objects and reader.shards() == []  # not committed yet
        st.save()
        assert reader.select("train", geometry=True) == ["a", "b"]
        assert [s["path"] for s in reader.shards()] == ["geometry/shard-00000.h5"]
        st.objects["c"] = {"split": "train", "geometry": "geometry/shard-00000.h5"}
    # closed without a save (as a kill would): the unit never happened
    assert open_dataset(out).select("all", geometry=True) == ["a", "b"]


def test_inspect_index_prints_what_read_index_returns(tmp_path):
    out = tmp_path / "ds"
    out.mkdir()
    index = _synthetic_index(30)
    index["failures"] = {"u000001": {"geometry": {"error": "x", "key": "", "class": "input",
                                                   "attempts": 1, "tried_key": ""}}}
    index["plans"] = {"geometry": {"key": "k", "units": [{"path": "geometry/shard-00009.h5",
                                                          "uids": ["z"]}]}}
    write_index(out, index)
    r = CliRunner().invoke(main, ["inspect", str(out), "--index"])
    assert r.exit_code == 0
    printed = json.loads(r.output)
    assert printed == read_index(out)
    assert {k: v for k, v in printed.items() if k != "schema"} == \
        {k: v for k, v in index.items() if k != "schema"}


# --------------------------------------------------------------------------- verify
def _two_sets(tmp_path: Path, views: int, seed: int) -> Path:
    """A synthetic dataset with render set basic (4 views) and a second set, dusk, of
    ``views`` views rendered with ``seed``'s poses."""
    from synthetic import SyntheticDataset
    out = SyntheticDataset(2, views=4, resolution=16).write(tmp_path / "ds")
    other = SyntheticDataset(2, views=views, resolution=16, seed=seed,
                             scene="dusk").write(tmp_path / "other")
    shutil.copytree(other / "renders" / "dusk", out / "renders" / "dusk")
    theirs = read_index(other)
    with DatasetState(out) as st:
        for uid in st.objects:
            st.objects[uid]["renders"]["dusk"] = theirs["objects"][uid]["renders"]["dusk"]
        for s in theirs["shards"]:
            if s["path"].startswith("renders/dusk/"):
                st.add_shard(s)
        st.index["renders"]["dusk"] = theirs["renders"]["dusk"]
        st.save()
    return out


def test_verify_reports_each_render_set_and_warns_when_they_differ(tmp_path):
    out = _two_sets(tmp_path / "views", views=2, seed=0)
    rep = verify_report(out, workers=1)
    assert rep.render_sets["basic"]["views"] == [4] and rep.render_sets["dusk"]["views"] == [2]
    assert rep.render_sets["dusk"]["resolution"] == ["16x16"]
    assert rep.objects == 2 and rep.shards == 3
    assert rep.bytes == sum(s["bytes"] for s in read_index(out)["shards"])
    assert len(rep.warnings) == 1 and "view count" in rep.warnings[0]
    r = CliRunner().invoke(main, ["verify", str(out), "--workers", "1"])
    assert "render set dusk: scene dusk, 2 views, 16x16 px, 2 objects" in r.output
    assert "warning: render sets basic and dusk differ in view count" in r.output
    assert "2 objects, 3 shards" in r.output
    posed = _two_sets(tmp_path / "poses", views=4, seed=5)
    warnings = verify_report(posed, workers=1).warnings
    assert len(warnings) == 1 and "differ in poses for 2 of 2 objects" in warnings[0]
    same = _two_sets(tmp_path / "same", views=4, seed=0)
    assert verify_report(same, workers=1).warnings == []


def test_verify_finds_the_same_problems_on_one_or_two_workers(tmp_path):
    out = _two_sets(tmp_path, views=2, seed=0)
    rel = "renders/dusk/shard-00000.h5"
    data = bytearray((out / rel).read_bytes())
    data[len(data) // 2] ^= 0x40
    (out / rel).write_bytes(bytes(data))
    one, two = verify_report(out, workers=1), verify_report(out, workers=2)
    assert any(rel in p and "sha256" in p for p in one.problems)
    assert one.problems == two.problems and one.render_sets == two.render_sets


# --------------------------------------------------------------------------- executor
def test_the_local_pool_writes_the_next_shard_while_the_last_one_commits(tmp_path,
                                                                         monkeypatch):
    """The first unit's commit is held until the second unit's shard is on disk: with the
    commit on the dispatch path that shard could never appear, and the build would stop."""
    from conftest import SHAPENET, make_tree
    from shapegen_data.pipeline import build as build_mod
    tree = make_tree(tmp_path / "tree", ("03797390/f7fe99a57f62e816c4f5edb6ec6503e9",
                                          "04379243/120a3539deb2490aed22a3276032af87"),
                     SHAPENET)
    out = tmp_path / "out"
    real = build_mod.merge_unit
    seen: dict = {}

    def held(state, stage, res):
        if not seen:
            second = out / "geometry" / "shard-00001.h5"
            deadline = time.monotonic() + 300
            while not second.is_file() and time.monotonic() < deadline:
                time.sleep(0.05)
            seen["second_written_first"] = second.is_file()
            seen["thread"] = threading.current_thread().name
        real(state, stage, res)

    monkeypatch.setattr(build_mod, "merge_unit", held)
    from shapegen_data.config import build_config
    cfg = build_config(sdf_points=500, surface_points=300, iou_points=300, grid_resolution=32,
                       shard_size=1, workers=1)
    code = build_mod.build_dataset(tree, out, cfg, source="shapenet", stages="geometry",
                                   echo=lambda s: None)
    assert code == 0
    assert seen == {"second_written_first": True, "thread": "shapegen-commit"}
    assert len(open_dataset(out).uids) == 2
    with h5py.File(out / "geometry" / "shard-00001.h5") as f:
        assert len(f["objects"]) == 1


def test_a_failed_commit_stops_the_commits_and_is_raised_in_the_executors_thread():
    from shapegen_data.pipeline.merge import Committer
    done = []

    def on_unit(spec, res):
        if spec == "bad":
            raise OSError("disk gone")
        done.append(spec)

    with pytest.raises(OSError, match="disk gone"):
        with Committer(on_unit) as commit:
            for spec in ("a", "b", "bad", "c", "d"):
                try:
                    commit(spec, None)
                except OSError:
                    raise
    assert done == ["a", "b"]  # in order, and nothing after the failed one
