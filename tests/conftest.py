"""Shared test fixtures: paths to the developers' fixture meshes (../shared/fixtures)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _fixtures() -> Path | None:
    """SHAPEGEN_FIXTURES if set (a path that is not a folder means: none), else
    ../shared/fixtures beside the checkout."""
    env = os.environ.get("SHAPEGEN_FIXTURES")
    if env is not None:
        return Path(env) if Path(env).is_dir() else None
    for cand in (REPO.parent / "shared" / "fixtures", Path("/work/shared/fixtures")):
        if cand.is_dir():
            return cand
    return None


#: The developers' fixture meshes (../shared/fixtures). Where they are absent the paths below
#: point nowhere and every test that uses them is skipped (see pytest_collection_modifyitems);
#: the tests that need none (pure functions, the merge logic, configs) still run.
HAVE_FIXTURES = _fixtures() is not None
FIXTURES = _fixtures() or REPO / ".no-fixtures"
SHAPENET = FIXTURES / "shapenet" / "ShapeNetCore.v2"
ABC = FIXTURES / "abc"
BROKEN = FIXTURES / "broken"
BACKGROUNDS = FIXTURES / "backgrounds"
SAMPLES = REPO / "shapegen_data" / "samples"
_FIXTURE_NAMES = ("FIXTURES", "SHAPENET", "ABC", "BROKEN", "BACKGROUNDS", "make_tree")
_FIXTURE_FIXTURES = ("fixtures_dir", "tiny_dataset")


def pytest_collection_modifyitems(config, items):
    slow = pytest.mark.slow  # the shared tiny dataset is built with Cycles renders
    for item in items:
        if "tiny_dataset" in getattr(item, "fixturenames", ()):
            item.add_marker(slow)
    if HAVE_FIXTURES:
        return
    skip = pytest.mark.skip(reason="fixture meshes not found: set SHAPEGEN_FIXTURES to "
                                   "shared/fixtures")
    for item in items:
        module = getattr(item, "module", None)
        uses_paths = any(getattr(module, n, None) is globals()[n] for n in _FIXTURE_NAMES)
        if uses_paths or set(getattr(item, "fixturenames", ())) & set(_FIXTURE_FIXTURES):
            item.add_marker(skip)


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    return FIXTURES


# --------------------------------------------------------------------------- tiny datasets
#: A build small enough for tests: real geometry, real Cycles renders, real shards.
TINY_MODELS = ("03797390/f7fe99a57f62e816c4f5edb6ec6503e9",   # mug (unseen class: test)
               "04379243/120a3539deb2490aed22a3276032af87",   # textured table (train)
               "04256520/756f665c27b349f705d26c901a1a5fe2")   # textured sofa (train)
#: Its settings (`config.build_config`'s option names) and the run's own arguments.
TINY_SETTINGS = dict(views=2, resolution=32, sdf_points=4000, surface_points=2000,
                     iou_points=2000, grid_resolution=64, shard_size=2, workers=2, seed=0, dof=3)
TINY_RUN = dict(source="shapenet", samples=2)


def tiny_config(**changes):
    """TINY_SETTINGS with ``changes`` (the same option names) as a BuildConfig."""
    from shapegen_data.config import build_config
    return build_config(**{**TINY_SETTINGS, **changes})


def make_tree(dst: Path, models=TINY_MODELS, root: Path = SHAPENET) -> Path:
    """Copy ShapeNet-layout models (with their textures) and taxonomy.json to ``dst``."""
    for m in models:
        shutil.copytree(root / m, dst / m, dirs_exist_ok=True)
    if (root / "taxonomy.json").exists():
        shutil.copy(root / "taxonomy.json", dst / "taxonomy.json")
    return dst


def _shared_tmp(tmp_path_factory, worker_id: str) -> Path:
    base = tmp_path_factory.getbasetemp()
    return base if worker_id == "master" else base.parent


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory, worker_id) -> Path:
    """A dataset of TINY_MODELS (geometry, basic and lrbg renders), built once per test run
    and shared by every xdist worker. Treat it as read-only: copy it before changing it."""
    from filelock import FileLock

    from shapegen_data.pipeline import build_dataset

    shared = _shared_tmp(tmp_path_factory, worker_id)
    out = shared / "tiny_dataset"
    with FileLock(str(shared / "tiny_dataset.lock")):
        if not (out / ".complete").exists():
            tree = make_tree(shared / "tiny_tree")
            code = build_dataset(tree, out, tiny_config(), echo=lambda s: None, **TINY_RUN)
            assert code == 0, f"tiny build failed: {(out / 'failures.jsonl').read_text()}"
            (out / ".complete").write_text("")
    return out
