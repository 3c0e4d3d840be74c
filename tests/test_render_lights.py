"""Lamps not in a view shine nothing (power 0) instead of being hidden, which saves Blender a
depsgraph rebuild and Cycles a whole-scene sync per view: the images must be the ones a hidden
lamp gives, to the bit (tests/lamp_check.py renders both in one bpy process)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import SHAPENET, fixture_path

HERE = Path(__file__).resolve().parent
SOFA = SHAPENET / "04256520/756f665c27b349f705d26c901a1a5fe2/models/model_normalized.obj"


@pytest.mark.slow
def test_a_lamp_at_power_zero_renders_as_a_hidden_one(tmp_path):
    out = tmp_path / "lamps.json"
    with open(tmp_path / "blender.log", "w") as log:
        subprocess.run([sys.executable, str(HERE / "lamp_check.py"), str(fixture_path(SOFA)), str(SHAPENET),
                        str(out)], check=True,
                       stdout=log, stderr=log, timeout=600)
    views = json.loads(out.read_text())["views"]
    assert {tuple(v["lamps"]) for v in views} == {("AREA",), ("POINT",)}  # both kinds, in turn
    for v in views:
        assert set(v["max_diff"]) >= {"Combined", "Depth", "Normal"}
        assert all(d == 0.0 for d in v["max_diff"].values()), v
        assert v["lit_mean"] > 1.2 * v["dark_mean"], v  # the lamp that is on lights the object
