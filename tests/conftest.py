"""Shared test fixtures: the developers' fixture meshes and the original's reference files.

Both live in ``shared/`` beside the checkout (``../shared/fixtures``, ``../shared/reference``,
as CI lays them out; a worktree one folder deeper finds the nearest ``shared/`` above it);
``SHAPEGEN_FIXTURES`` and ``SHAPEGEN_REFERENCE`` override (a path that is not a folder means:
none). Where a file is absent, only the tests that ask for it are skipped: a test asks
through a fixture (``shapenet``, ``abc_root``, ``broken_dir``, ``reference_dir``) or through
:func:`fixture_path` in its body; the pure tests of the same module still run.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# benchmarks/synthetic.py (a box dataset behind the reader API) is shared with the benchmarks;
# appended, so no benchmark module shadows an installed one
sys.path.append(str(REPO / "benchmarks"))


def _shared(name: str, env: str) -> Path | None:
    """``$env`` if set (a path that is not a folder means: none), else the nearest
    ``shared/<name>`` in a folder above the checkout."""
    if env in os.environ:
        path = Path(os.environ[env])
        return path if path.is_dir() else None
    for up in REPO.parents:
        if (up / "shared" / name).is_dir():
            return up / "shared" / name
    return None


#: Where the fixture meshes are (or would be: a path inside the checkout that does not exist
#: where they are absent, so the paths below can be written at import and point nowhere).
FIXTURES = _shared("fixtures", "SHAPEGEN_FIXTURES") or REPO / ".no-fixtures"
SHAPENET = FIXTURES / "shapenet" / "ShapeNetCore.v2"
ABC = FIXTURES / "abc"
BROKEN = FIXTURES / "broken"
BACKGROUNDS = FIXTURES / "backgrounds"
REFERENCE = _shared("reference", "SHAPEGEN_REFERENCE") or REPO / ".no-reference"
SAMPLES = REPO / "shapegen_data" / "samples"


def fixture_path(path: Path) -> Path:
    """``path`` (a file or folder under FIXTURES or REFERENCE) where it exists; otherwise the
    calling test is skipped, naming what is missing and the variable that points to it."""
    if not path.exists():
        var = "SHAPEGEN_REFERENCE" if path.is_relative_to(REFERENCE) else "SHAPEGEN_FIXTURES"
        pytest.skip(f"{path} not found (set {var} to the shared folder that holds it)")
    return path


def pytest_collection_modifyitems(config, items):
    slow = pytest.mark.slow  # the shared tiny dataset is built with Cycles renders
    for item in items:
        if "tiny_dataset" in getattr(item, "fixturenames", ()):
            item.add_marker(slow)


@pytest.fixture(scope="session")
def shapenet() -> Path:
    """The fixtures' ShapeNetCore.v2 tree (10 models, taxonomy.json)."""
    return fixture_path(SHAPENET)


@pytest.fixture(scope="session")
def abc_root() -> Path:
    """The fixtures' ABC tree (one chunk, 4 models)."""
    return fixture_path(ABC)


@pytest.fixture(scope="session")
def broken_dir() -> Path:
    """The fixtures' broken meshes (a folder-source tree of 12 files)."""
    return fixture_path(BROKEN)


@pytest.fixture(scope="session")
def reference_dir() -> Path:
    """The original project's reference files (shared/reference: its JSONs, class lists)."""
    return fixture_path(REFERENCE)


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
    """Copy ShapeNet-layout models (with their textures) and taxonomy.json to ``dst`` (the
    calling test is skipped where ``root`` is absent)."""
    root = fixture_path(root)
    for m in models:
        shutil.copytree(root / m, dst / m, dirs_exist_ok=True)
    if (root / "taxonomy.json").exists():
        shutil.copy(root / "taxonomy.json", dst / "taxonomy.json")
    return dst


def _shared_tmp(tmp_path_factory, worker_id: str) -> Path:
    base = tmp_path_factory.getbasetemp()
    return base if worker_id == "master" else base.parent


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory, worker_id, shapenet) -> Path:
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
