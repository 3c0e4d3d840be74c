"""The executor protocol (`pipeline/executors.py`, `pipeline/units.py`): every executor runs
``run(units, on_result, on_object)`` with the stage and the settings read from each unit, and
an object's outcome is one `ObjectOutcome` (its timings kept out of the shard). Real parts:
a real mesh (a box written with trimesh), the real geometry stage in the local executor's
spawned pool, real HDF5 shards."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import trimesh

from shapegen_data.config import BuildConfig, replace
from shapegen_data.pipeline.build import make_stage_geometry
from shapegen_data.pipeline.executors import LocalExecutor, make_executor
from shapegen_data.pipeline.stage import Stage
from shapegen_data.pipeline.units import (ObjectOutcome, ObjectSpec, UnitSpec,
                                          same_settings_runs, write_unit)


def _spec(uid: str, path: str = "/nowhere.obj", object_key: str = "k") -> ObjectSpec:
    return ObjectSpec(uid=uid, dataset="test", category="c", path=path, rel_path=uid,
                      source_sha256="s", object_key=object_key)


def _unit(stage: Stage, cfg: BuildConfig, shard: str, objs, out: Path) -> UnitSpec:
    return UnitSpec(stage=stage, out=str(out), shard_path=shard, objects=tuple(objs),
                    config=cfg, root=str(out))


def test_runs_are_cut_where_the_stage_or_the_config_changes(tmp_path):
    a, b = BuildConfig(seed=0), BuildConfig(seed=1)
    geo = make_stage_geometry(a)
    basic = Stage("render", "basic", "renders/basic", "k1")
    units = [_unit(geo, a, "g0", [], tmp_path), _unit(geo, a, "g1", [], tmp_path),
             _unit(basic, a, "r0", [], tmp_path), _unit(basic, b, "r1", [], tmp_path),
             _unit(basic, b, "r2", [], tmp_path), _unit(geo, a, "g2", [], tmp_path)]
    runs = [[u.shard_path for u in run] for run in same_settings_runs(units)]
    assert runs == [["g0", "g1"], ["r0"], ["r1", "r2"], ["g2"]]  # in order, none merged


def test_render_timings_go_to_the_index_summary_never_into_the_shard(tmp_path):
    stage = Stage("render", "basic", "renders/basic", "stagekey")
    unit = _unit(stage, BuildConfig(), "renders/basic/shard-00000.h5",
                 [_spec("a", object_key="ka"), _spec("b", object_key="kb"),
                  _spec("c", object_key="kc")], tmp_path)
    rgb = np.arange(2 * 4 * 4 * 3, dtype=np.uint8).reshape(2, 4, 4, 3)
    outcomes = [
        ObjectOutcome("a", {"rgb": rgb}, {"dataset": "test"},
                      timings={"total_s": 1.23456, "cycles_s": 0.98765, "other_s": 5.0}),
        ObjectOutcome.failure("b", "/b.obj: not a closed 2-manifold"),
        ObjectOutcome.failure("c", "/c.obj: the worker died", transient=True),
    ]
    seen = []
    res = write_unit(unit, outcomes, lambda uid, ok: seen.append((uid, ok)))
    assert seen == [("a", True), ("b", False), ("c", False)]
    assert res.done == {"a": {"views": 2, "timing": {"total_s": 1.235, "cycles_s": 0.988}}}
    assert res.failed == {"b": "/b.obj: not a closed 2-manifold",
                          "c": "/c.obj: the worker died"}
    assert res.transient == ["c"]  # only the machinery's failure is retried
    assert res.object_keys == {"a": "ka", "b": "kb", "c": "kc"}
    assert res.entry["key"] == "stagekey" and res.entry["scene"] == "basic"
    with h5py.File(tmp_path / unit.shard_path, "r") as f:
        assert list(f["objects"]) == ["a"]
        attrs = {k: v for k, v in f["objects/a"].attrs.items()}
        assert "timing" not in attrs and not any("total_s" in str(v) for v in attrs.values())
        np.testing.assert_array_equal(f["objects/a/rgb"][()], rgb)


def test_local_executor_reads_stage_and_config_from_each_unit(tmp_path):
    """One run, two geometry configs: each shard is stamped with its own unit's stage key
    and holds its own unit's point counts (nothing comes from the executor)."""
    mesh = tmp_path / "box.obj"
    trimesh.creation.box(extents=(1.0, 0.6, 0.4)).export(mesh)
    small = replace(BuildConfig(), **{"geometry.grid_resolution": 32, "geometry.sdf_points": 64,
                                      "geometry.surface_points": 32, "geometry.iou_points": 16})
    other = replace(small, geometry=replace(small.geometry, sdf_points=96, surface_points=48))
    units = [_unit(make_stage_geometry(cfg), cfg, f"geometry/shard-0000{i}.h5",
                   [_spec(f"box{i}", str(mesh))], tmp_path)
             for i, cfg in enumerate((small, other))]
    assert units[0].stage.key != units[1].stage.key
    results, progress = [], []
    with make_executor("local", replace(small, workers=1)) as ex:
        assert isinstance(ex, LocalExecutor) and ex.workers == 1
        ex.run(units, lambda spec, res: results.append((spec, res)),
               lambda uid, ok: progress.append((uid, ok)))
    assert progress == [("box0", True), ("box1", True)]
    assert [spec.shard_path for spec, _ in results] == [u.shard_path for u in units]
    for unit, (_, res) in zip(units, results):
        assert res.failed == {} and list(res.done) == [unit.objects[0].uid]
        assert res.entry["key"] == unit.stage.key
        with h5py.File(tmp_path / unit.shard_path, "r") as f:
            g = f["objects"][unit.objects[0].uid]
            assert len(g["surface_points"]) == unit.config.geometry.surface_points
            assert len(g["sdf_points"]) == unit.config.geometry.sdf_points
