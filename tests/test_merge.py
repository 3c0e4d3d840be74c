"""The driver's planning and merging (`pipeline/merge.py`) with a fake executor: no Blender,
no meshes, real index and real HDF5 shards. The fake executor produces each object's arrays
from its uid, fails the objects it is told to fail, and can stop (a kill) after N units."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from shapegen_data.config import BuildConfig
from shapegen_data.pipeline.build import make_stage_geometry, run_stage
from shapegen_data.pipeline.merge import MAX_ATTEMPTS, merge_pending
from shapegen_data.pipeline.units import ObjectOutcome, UnitResult, save_result, write_unit
from shapegen_data.shards import open_dataset, read_index
from shapegen_data.shards.index import DatasetState
from shapegen_data.sources import Record

CFG = BuildConfig(shard_size=2)


class Killed(Exception):
    pass


class FakeExecutor:
    """Runs units in-process with made-up geometry: uid -> a few arrays and the attrs the
    merge reads. ``fail``: uid -> "input" | "transient"; ``stop_after``: units before a kill;
    ``away``: units whose results are only saved (as a SLURM task would) and not merged."""

    def __init__(self, fail: dict[str, str] | None = None, stop_after: int | None = None,
                 away: int = 0):
        self.fail = fail or {}
        self.stop_after, self.away = stop_after, away
        self.seen: list[str] = []

    @staticmethod
    def arrays(uid: str) -> dict[str, np.ndarray]:
        rng = np.random.default_rng(sum(map(ord, uid)))
        return {"surface_points": rng.normal(size=(5, 3)).astype(np.float32)}

    def results(self, spec):
        for o in spec.objects:
            self.seen.append(o.uid)
            kind = self.fail.get(o.uid)
            if kind == "input":
                yield ObjectOutcome.failure(o.uid, f"{o.path}: not a closed 2-manifold")
            elif kind == "transient":
                yield ObjectOutcome.failure(o.uid, f"{o.path}: the worker died",
                                            transient=True)
            else:
                yield ObjectOutcome(o.uid, self.arrays(o.uid),
                                    {"norm_center": [0.0, 0.0, 0.0], "norm_scale": 1.0})

    def run(self, units, on_result, on_object=None) -> None:
        for n, spec in enumerate(units):
            if self.stop_after is not None and n == self.stop_after:
                raise Killed()
            res = write_unit(spec, self.results(spec), on_object)
            if n < self.away:
                save_result(spec.out, res)  # finished while the driver was gone
                continue
            on_result(spec, res)


def _records(tmp_path: Path, uids: str) -> list[Record]:
    recs = []
    for u in uids:
        p = tmp_path / "src" / f"{u}.obj"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(f"# {u}\n")
        recs.append(Record(uid=u, dataset="fake", category="c", model_id=u, path=p,
                           rel_path=p.name, category_name="c"))
    return recs


def _run(out: Path, recs: list[Record], ex: FakeExecutor, retry_failed: bool = False):
    with DatasetState(out) as state:
        for r in recs:
            state.objects.setdefault(r.uid, {"source_sha256": f"sha-{r.uid}", "renders": {}})
        return run_stage(state, make_stage_geometry(CFG), recs, CFG, str(out), ex,
                         retry_failed)


def test_killed_run_resumes_into_the_same_shards(tmp_path):
    recs = _records(tmp_path, "abcdef")
    ref, out = tmp_path / "ref", tmp_path / "out"
    _run(ref, recs, FakeExecutor())
    with pytest.raises(Killed):
        _run(out, recs, FakeExecutor(stop_after=1))
    with DatasetState(out) as st:
        assert st.pending_units() == 2 and st.shard_totals()[0] == 1
    again = FakeExecutor()
    _run(out, recs, again)
    assert again.seen == list("cdef")  # only the unfinished units ran
    a, b = read_index(ref), read_index(out)
    assert [s["path"] for s in a["shards"]] == [s["path"] for s in b["shards"]]
    assert [s["sha256"] for s in a["shards"]] == [s["sha256"] for s in b["shards"]]
    assert b["plans"] == {}
    ds = open_dataset(out)
    for u in "abcdef":
        np.testing.assert_array_equal(ds.geometry(u)["surface_points"],
                                      FakeExecutor.arrays(u)["surface_points"])


def test_input_failures_are_remembered_transient_ones_capped(tmp_path):
    recs = _records(tmp_path, "abcd")
    out = tmp_path / "out"
    fail = {"a": "input", "b": "transient"}
    for run in range(1, MAX_ATTEMPTS + 2):
        ex = FakeExecutor(fail)
        rep = _run(out, recs, ex)
        assert "a" not in ex.seen or run == 1
        assert ("b" in ex.seen) == (run <= MAX_ATTEMPTS)
        assert rep.failed == 2
        lines = [json.loads(x) for x in (out / "failures.jsonl").read_text().splitlines()]
        got = {f["uid"]: (f["class"], f["attempts"]) for f in lines}
        assert got == {"a": ("input", 1), "b": ("transient", min(run, MAX_ATTEMPTS))}
    ex = FakeExecutor()
    rep = _run(out, recs, ex, retry_failed=True)
    assert sorted(ex.seen) == ["a", "b"] and rep.failed == 0
    assert read_index(out)["failures"] == {}
    # the log is appended, never rewritten: one line per failure recorded, in order
    lines = [json.loads(x) for x in (out / "failures.jsonl").read_text().splitlines()]
    assert [(f["uid"], f["attempts"]) for f in lines if f["uid"] == "b"] == \
        [("b", min(r, MAX_ATTEMPTS)) for r in range(1, MAX_ATTEMPTS + 1)]
    assert [f["uid"] for f in lines].count("a") == 1


def test_saved_results_of_absent_driver_are_merged_once(tmp_path):
    recs = _records(tmp_path, "abcdef")
    out = tmp_path / "out"
    _run(out, recs, FakeExecutor(away=2))  # two units' results only saved, not merged
    with DatasetState(out) as st:
        assert st.pending_units() == 2
        assert merge_pending(st) == 2
        assert merge_pending(st) == 0
        assert st.pending_units() == 0
        assert all(st.objects[u].get("geometry") for u in "abcdef")
    assert not list((out / ".units").glob("*.json"))


def test_lost_unit_fails_every_object_transiently(tmp_path):
    recs = _records(tmp_path, "ab")

    class Lost(FakeExecutor):
        def run(self, units, on_result, on_object=None):
            for spec in units:
                on_result(spec, UnitResult.lost(spec, "ray task failed: node died\ntrace"))

    out = tmp_path / "out"
    assert _run(out, recs, Lost()).failed == 2
    lines = [json.loads(x) for x in (out / "failures.jsonl").read_text().splitlines()]
    assert {(f["uid"], f["class"], f["error"]) for f in lines} == {
        ("a", "transient", "ray task failed: node died"),
        ("b", "transient", "ray task failed: node died")}


def test_attempts_start_again_when_the_input_changes(tmp_path):
    recs = _records(tmp_path, "ab")
    out = tmp_path / "out"
    for _ in range(2):
        _run(out, recs, FakeExecutor({"a": "transient"}))
    with DatasetState(out) as st:  # the source changed: its stage key changes
        st.objects["a"]["source_sha256"] = "sha-a-edited"
        st.save()
    with DatasetState(out) as st:
        rep = run_stage(st, make_stage_geometry(CFG), recs, CFG, str(out),
                        FakeExecutor({"a": "transient"}))
    assert rep.failed == 1
    now = read_index(out)["failures"]
    assert [(u, f["attempts"]) for u, fs in now.items() for f in fs.values()] == [("a", 1)]
    lines = [json.loads(x) for x in (out / "failures.jsonl").read_text().splitlines()]
    assert [(f["uid"], f["attempts"]) for f in lines] == [("a", 1), ("a", 2), ("a", 1)]


def test_a_bad_thread_setting_fails_once_before_any_object(tmp_path, monkeypatch):
    from shapegen_data.errors import InputError
    from shapegen_data.pipeline import build_dataset
    monkeypatch.setenv("SHAPEGEN_GEOMETRY_THREADS", "0")
    with pytest.raises(InputError, match="SHAPEGEN_GEOMETRY_THREADS"):
        build_dataset(tmp_path / "nowhere", tmp_path / "out", echo=lambda s: None)
    assert not (tmp_path / "out").exists()
