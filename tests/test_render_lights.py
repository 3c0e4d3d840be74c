"""Lamps not in a view shine nothing (power 0) instead of being hidden, which saves Blender a
depsgraph rebuild and Cycles a whole-scene sync per view: the images must be the ones a hidden
lamp gives, to the bit (tests/lamp_check.py renders both in one bpy process). The same run
shows what the renderer instance holds between objects."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import SHAPENET, fixture_path
from shapegen_data.render.names import CAMERA_OBJECT, LAMP_OBJECTS

HERE = Path(__file__).resolve().parent
SOFA = SHAPENET / "04256520/756f665c27b349f705d26c901a1a5fe2/models/model_normalized.obj"


@pytest.fixture(scope="module")
def lamp_check(tmp_path_factory) -> dict:
    tmp = tmp_path_factory.mktemp("lamps")
    out = tmp / "lamps.json"
    with open(tmp / "blender.log", "w") as log:
        subprocess.run([sys.executable, str(HERE / "lamp_check.py"), str(fixture_path(SOFA)),
                        str(SHAPENET), str(out)], check=True,
                       stdout=log, stderr=log, timeout=600)
    return json.loads(out.read_text())


@pytest.mark.slow
def test_a_lamp_at_power_zero_renders_as_a_hidden_one(lamp_check):
    views = lamp_check["views"]
    assert {tuple(v["lamps"]) for v in views} == {("AREA",), ("POINT",)}  # both kinds, in turn
    for v in views:
        assert set(v["max_diff"]) >= {"Combined", "Depth", "Normal"}
        assert all(d == 0.0 for d in v["max_diff"].values()), v
        assert v["lit_mean"] > 1.2 * v["dark_mean"], v  # the lamp that is on lights the object


@pytest.mark.slow
def test_clearing_an_object_keeps_the_renderers_camera_and_lamps_and_only_them(lamp_check):
    held = lamp_check["renderer"]
    ours = sorted([CAMERA_OBJECT, *LAMP_OBJECTS.values()])
    assert held["keep"] == ours
    assert held["objects_left"] == ours  # the sofa's objects are gone, ours all there
    assert held["loaded_vertices"] > 0 and held["cleared_vertices"] == 0


def test_the_blender_names_load_without_bpy():
    """Tests, benchmarks and reports name the lamps and scratch folders without Blender."""
    code = ("import sys\nimport shapegen_data.render.names, shapegen_data.render.plan\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('bpy', 'bmesh')))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert p.stdout.strip() == "[]"
