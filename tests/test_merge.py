"""The driver's planning and merging (`pipeline/merge.py`) with a fake executor: no Blender,
no meshes, real index and real HDF5 shards. The fake executor produces each object's arrays
from its uid, fails the objects it is told to fail, and can stop (a kill) after N units.
The render stage runs the same way, through the real render bodies (`render_unit`)
over fake render workers that return what `RenderWorker.render` returns."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from shapegen_data.config import BuildConfig, load_scene
from shapegen_data.errors import MeshError, RenderError
from shapegen_data.pipeline.build import make_stage_geometry, make_stage_render, run_stage
from shapegen_data.pipeline.merge import MAX_ATTEMPTS, merge_pending
from shapegen_data.pipeline.units import (TIMING_KEPT, ObjectOutcome, UnitResult, render_unit,
                                          save_result, write_unit)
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


# --------------------------------------------------------------------------- the render stage
V, H = 3, 4  # views and image side of the fake renders


class FakeRenderWorker:
    """Stands in for `render.worker.RenderWorker`: ``render(job)`` returns what the real one
    returns (the same arrays, shapes and dtypes, and attrs holding the run's timing and
    memory, which differ from run to run), the pixels made from the uid; it raises MeshError
    (the input) or RenderError (the machinery) for the uids in ``fail``."""

    def __init__(self, fail: dict[str, str], jobs: list):
        self.fail, self.jobs = fail, jobs

    @staticmethod
    def arrays(uid: str) -> dict[str, np.ndarray]:
        rng = np.random.default_rng(sum(map(ord, uid)) + 1000)
        depth = np.where(rng.random((V, H, H)) < 0.5, rng.uniform(1, 2, (V, H, H)), 0)
        return {
            "rgb": rng.integers(0, 256, (V, H, H, 3), dtype=np.uint8),
            "depth": depth.astype(np.float32),
            "normal": rng.normal(size=(V, H, H, 3)).astype(np.float16),
            "mask": depth > 0,
            "K": rng.normal(size=(3, 3)).astype(np.float32),
            "world_to_camera": rng.normal(size=(V, 4, 4)).astype(np.float32),
            "azimuth": rng.uniform(0, 360, V).astype(np.float32),
            "elevation": rng.uniform(-90, 90, V).astype(np.float32),
            "object_rotation": rng.normal(size=(3, 3)).astype(np.float32),
            "light_on": np.array([[True, False]] * V),
            "light_position": rng.normal(size=(V, 2, 3)).astype(np.float32),
            "light_power": rng.uniform(1, 9, (V, 2)).astype(np.float32),
            "light_temperature": rng.uniform(3000, 9000, (V, 2)).astype(np.float32),
            "light_size": rng.uniform(0, 1, (V, 2)).astype(np.float32),
        }

    def render(self, job) -> dict:
        self.jobs.append(job)
        kind = self.fail.get(job.uid)
        if kind == "input":
            raise MeshError(f"{job.mesh_path}: Blender cannot read it")
        if kind == "transient":
            raise RenderError(f"{job.uid}: {job.mesh_path}: the render worker died")
        n = len(self.jobs)  # a timing of this run, as a real render's would be
        timing = {"total_s": 0.5 + n, "cycles_s": 0.25 + n, "load_s": 0.125, "post_s": 0.0625,
                  "setup_s": 1.0}
        return dict(self.arrays(job.uid), attrs={"warnings": [], "light_draw": [job.uid],
                                                 "timing": timing, "rss_mb": 100.0 + n,
                                                 "device": "cpu"})

    def close(self) -> None:
        pass


class FakeRenderExecutor(FakeExecutor):
    """FakeExecutor whose objects go through the real render bodies (normalization from the
    index, `render_objects` over two workers) to fake workers."""

    def __init__(self, fail: dict[str, str] | None = None, **kw):
        super().__init__(fail, **kw)
        self.jobs: list = []
        self.workers = [FakeRenderWorker(self.fail, self.jobs) for _ in range(2)]

    def results(self, spec):
        self.seen += [o.uid for o in spec.objects]
        return render_unit(spec, self.workers)


def _render(out: Path, recs: list[Record], ex: FakeRenderExecutor, name: str = "basic"):
    stage = make_stage_render(CFG, load_scene(name), name, None)
    with DatasetState(out) as state:
        return stage, run_stage(state, stage, recs, CFG, str(out), ex)


def test_render_stage_merges_renders_into_shards_and_the_index(tmp_path):
    recs = _records(tmp_path, "abcde")
    out = tmp_path / "out"
    _run(out, recs, FakeExecutor())  # the geometry stage records each object's frame
    ex = FakeRenderExecutor({"b": "input", "d": "transient"})
    stage, rep = _render(out, recs, ex)
    assert (rep.done, rep.failed) == (3, 2)
    # every job got the frame the geometry stage recorded (no mesh was read for it)
    assert sorted(j.uid for j in ex.jobs) == list("abcde")
    assert all(j.norm_center == (0.0, 0.0, 0.0) and j.norm_scale == 1.0 for j in ex.jobs)
    index = read_index(out)
    objs = index["objects"]
    for u in "ace":
        assert objs[u]["renders"]["basic"].startswith("renders/basic/shard-")
        assert objs[u]["render_keys"]["basic"] == stage.object_key(f"sha-{u}")
        kept = objs[u]["render_timing"]["basic"]
        assert set(kept) == set(TIMING_KEPT)  # the kept steps, in the index, not the shards
        assert objs[u]["geometry"].startswith("geometry/")  # the geometry stays
    assert "basic" not in objs["b"].get("renders", {}) and \
        "basic" not in objs["d"].get("renders", {})
    shards = [s for s in index["shards"] if s["kind"] == "render"]
    assert sorted(s["path"] for s in shards) == sorted({objs[u]["renders"]["basic"]
                                                          for u in "ace"})
    assert all(s["scene"] == "basic" and s["key"] == stage.key for s in shards)
    lines = [json.loads(x) for x in (out / "failures.jsonl").read_text().splitlines()]
    assert {(f["uid"], f["class"]) for f in lines} == {("b", "input"), ("d", "transient")}
    # the arrays round-trip exactly; the attrs carry the object, not the run
    ds = open_dataset(out)
    for u in "ace":
        got, want = ds.renders(u, "basic"), FakeRenderWorker.arrays(u)
        assert set(want) <= set(got)
        for k, a in want.items():
            assert got[k].dtype == a.dtype and np.array_equal(got[k], a), k
        attrs = got["attrs"]
        assert attrs["source_sha256"] == f"sha-{u}" and attrs["category"] == "c"
        assert "timing" not in attrs and "rss_mb" not in attrs
        view = ds.view(u, "basic", 1)
        assert np.array_equal(view["rgb"], want["rgb"][1])
        assert np.array_equal(view["light_power"], want["light_power"][1])


def test_render_stage_reruns_only_what_failed_the_machinery(tmp_path):
    recs = _records(tmp_path, "abcde")
    out = tmp_path / "out"
    _run(out, recs, FakeExecutor())
    _render(out, recs, FakeRenderExecutor({"b": "input", "d": "transient"}))
    again = FakeRenderExecutor()
    _, rep = _render(out, recs, again)
    assert [j.uid for j in again.jobs] == ["d"]  # not the done ones, not the bad input
    assert (rep.done, rep.skipped, rep.failed) == (1, 3, 1)
    objs = read_index(out)["objects"]
    assert sorted(u for u in objs if "basic" in objs[u].get("renders", {})) == list("acde")
    ds = open_dataset(out)
    assert np.array_equal(ds.renders("d", "basic")["rgb"], FakeRenderWorker.arrays("d")["rgb"])


def test_killed_render_stage_resumes_into_the_same_shards(tmp_path):
    """A render stage killed after one unit, then resumed, gives byte-identical shards to an
    uninterrupted one, although every run's timings differ (they stay out of the shards)."""
    recs = _records(tmp_path, "abcdef")
    ref, out = tmp_path / "ref", tmp_path / "out"
    for d in (ref, out):
        _run(d, recs, FakeExecutor())
    _render(ref, recs, FakeRenderExecutor())
    with pytest.raises(Killed):
        _render(out, recs, FakeRenderExecutor(stop_after=1))
    again = FakeRenderExecutor()
    _render(out, recs, again)
    assert again.seen == list("cdef")
    a, b = ([s for s in read_index(d)["shards"] if s["kind"] == "render"] for d in (ref, out))
    assert [(s["path"], s["sha256"]) for s in a] == [(s["path"], s["sha256"]) for s in b]
    assert len(a) == 3
    ta, tb = (read_index(d)["objects"]["c"]["render_timing"]["basic"] for d in (ref, out))
    assert ta != tb  # the runs' timings did differ
