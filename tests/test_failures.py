"""Failure classes: an object that Blender cannot load is an input failure (rendered once,
remembered); a crash is transient (retried on later runs up to MAX_ATTEMPTS, then remembered
until --retry-failed). The tests count the render worker's own log lines, so they see what
the Blender worker was asked to do, not only the summary."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from shapegen_data.config import build_config
from shapegen_data.pipeline import build_dataset
from shapegen_data.pipeline.merge import MAX_ATTEMPTS
from shapegen_data.shards import open_dataset, read_index

pytestmark = pytest.mark.slow

SAMPLES = Path(__file__).resolve().parents[1] / "shapegen_data" / "samples"
CONFIG = build_config(views=1, resolution=16, sdf_points=1000, surface_points=500,
                      iou_points=500, grid_resolution=48, shard_size=4, workers=1, seed=0,
                      dof=3)
TINY = dict(source="folder", scenes=("basic",), samples=1)

# Faces before the vertices they use: trimesh reads every `v` line first and loads four
# faces; Blender's importer reads in order and drops each face ("Invalid vertex index").
LATE_VERTICES = """f 1 2 3
f 1 3 4
f 1 4 2
f 2 4 3
v 0 0 0
v 1 0 0
v 0 1 0
v 0 0 1
"""


def _tree(tmp_path: Path) -> Path:
    tree = tmp_path / "tree" / "things"
    tree.mkdir(parents=True)
    mug = SAMPLES / "shapenet/ShapeNetCore.v2/03797390/f7fe99a57f62e816c4f5edb6ec6503e9"
    shutil.copy(mug / "models/model_normalized.obj", tree / "mug.obj")
    (tree / "late.obj").write_text(LATE_VERTICES)
    return tree.parent


def _uid(out: Path, stem: str) -> str:
    index = read_index(out)
    (uid,) = [u for u in index["objects"] if f"_{stem}_" in u]
    return uid


def _render_attempts(out: Path, uid: str) -> int:
    """How many times a Blender worker started rendering ``uid`` (its log, all runs)."""
    return sum(p.read_text(errors="replace").count(f"object {uid}:")
               for p in (out / "logs").glob("blender-*.log"))


def _failures(out: Path) -> dict[tuple[str, str], dict]:
    lines = (out / "failures.jsonl").read_text().splitlines()
    return {(f["uid"], f["stage"]): f for f in map(json.loads, lines)}


def test_object_blender_cannot_load_is_rendered_once_and_remembered(tmp_path):
    tree, out = _tree(tmp_path), tmp_path / "out"
    assert build_dataset(tree, out, CONFIG, echo=lambda s: None, **TINY) == 1
    late, mug = _uid(out, "late"), _uid(out, "mug")
    f = _failures(out)[(late, "render:basic")]
    assert f["class"] == "input" and f["attempts"] == 1
    assert "late.obj" in f["error"] and "no faces" in f["error"]
    assert _render_attempts(out, late) == 1
    assert open_dataset(out).info(late)["geometry"]  # trimesh and the geometry stage took it
    assert build_dataset(tree, out, CONFIG, echo=lambda s: None, **TINY) == 1  # the rerun
    assert _render_attempts(out, late) == 1  # the worker was not asked again
    assert _render_attempts(out, mug) == 1   # nor for the finished one
    assert _failures(out)[(late, "render:basic")]["attempts"] == 1


def test_crash_is_retried_then_capped_then_retried_on_request(tmp_path, monkeypatch):
    tree, out = _tree(tmp_path), tmp_path / "out"
    (tree / "things" / "late.obj").unlink()
    build_dataset(tree, out, CONFIG, echo=lambda s: None, **{**TINY, "stages": "geometry"})
    mug = _uid(out, "mug")
    monkeypatch.setenv("SHAPEGEN_RENDER_FAULTS", f"crash:{mug}")
    for run in range(1, MAX_ATTEMPTS + 2):
        assert build_dataset(tree, out, CONFIG, echo=lambda s: None, **TINY) == 1
        f = _failures(out)[(mug, "render:basic")]
        assert f["class"] == "transient" and "died" in f["error"]
        assert f["attempts"] == min(run, MAX_ATTEMPTS)
        assert _render_attempts(out, mug) == min(run, MAX_ATTEMPTS)  # capped: not sent again
    monkeypatch.delenv("SHAPEGEN_RENDER_FAULTS")
    # still remembered
    assert build_dataset(tree, out, CONFIG, echo=lambda s: None, **TINY) == 1
    assert _render_attempts(out, mug) == MAX_ATTEMPTS
    assert build_dataset(tree, out, CONFIG, retry_failed=True, echo=lambda s: None,
                         **TINY) == 0
    assert _render_attempts(out, mug) == MAX_ATTEMPTS + 1
    assert read_index(out)["failures"] == {}  # the index forgets it; the log keeps its lines
    assert len((out / "failures.jsonl").read_text().splitlines()) == MAX_ATTEMPTS
    assert open_dataset(out).info(mug)["renders"]["basic"]


def test_injected_input_failure_at_the_childs_door_is_remembered(tmp_path, monkeypatch):
    tree, out = _tree(tmp_path), tmp_path / "out"
    (tree / "things" / "late.obj").unlink()
    build_dataset(tree, out, CONFIG, echo=lambda s: None, **{**TINY, "stages": "geometry"})
    mug = _uid(out, "mug")
    monkeypatch.setenv("SHAPEGEN_RENDER_FAULTS", f"input:{mug}")
    for _ in range(2):
        assert build_dataset(tree, out, CONFIG, echo=lambda s: None, **TINY) == 1
    f = _failures(out)[(mug, "render:basic")]
    assert (f["class"], f["attempts"]) == ("input", 1)
    assert _render_attempts(out, mug) == 1
