"""Shared test fixtures: paths to the developers' fixture meshes (../shared/fixtures)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _fixtures() -> Path:
    env = os.environ.get("SHAPEGEN_FIXTURES")
    for cand in ([Path(env)] if env else []) + [REPO.parent / "shared" / "fixtures",
                                                 Path("/work/shared/fixtures")]:
        if cand.is_dir():
            return cand
    raise RuntimeError("fixture meshes not found: set SHAPEGEN_FIXTURES to shared/fixtures")


FIXTURES = _fixtures()
SHAPENET = FIXTURES / "shapenet" / "ShapeNetCore.v2"
ABC = FIXTURES / "abc"
BROKEN = FIXTURES / "broken"
BACKGROUNDS = FIXTURES / "backgrounds"
SAMPLES = REPO / "shapegen_data" / "samples"


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    return FIXTURES
