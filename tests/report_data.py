"""A small dataset with one failed object, shared by the report and export tests (built once
per test run, like conftest.tiny_dataset; treat it as read-only)."""

from __future__ import annotations

import shutil
from pathlib import Path

from conftest import BROKEN, TINY_MODELS, TINY_RUN, _shared_tmp, make_tree, tiny_config

#: The object whose geometry fails (an OBJ without faces) in ``dataset_with_failure``.
BROKEN_UID = "04379243_deadbeef"


def dataset_with_failure(tmp_path_factory, worker_id) -> Path:
    """TINY_MODELS[:2] (mug, table) built with basic and lrbg renders, plus one model whose
    geometry fails; -> the dataset folder."""
    from filelock import FileLock

    from shapegen_data.pipeline import build_dataset

    shared = _shared_tmp(tmp_path_factory, worker_id)
    out = shared / "dataset_with_failure"
    with FileLock(str(shared / "dataset_with_failure.lock")):
        if not (out / ".complete").exists():
            tree = make_tree(shared / "tree_with_failure", TINY_MODELS[:2])
            bad = tree / "04379243" / "deadbeef" / "models"
            bad.mkdir(parents=True, exist_ok=True)
            shutil.copy(BROKEN / "obj_empty.obj", bad / "model_normalized.obj")
            code = build_dataset(tree, out, tiny_config(), echo=lambda s: None, **TINY_RUN)
            assert code == 1, "the broken model should have failed"
            (out / ".complete").write_text("")
    return out


def demo_dataset(tmp_path_factory, worker_id) -> Path:
    """The ShapeNet-layout dataset `shapegen demo` builds (the bundled samples, the demo's
    sizes and photos, split shapenet-13-42); -> the dataset folder."""
    from filelock import FileLock

    from shapegen_data.pipeline import build_dataset
    from shapegen_data.pipeline.demo import DEMO_BUILD, DEMO_SAMPLES, SAMPLES
    from shapegen_data.sources import discover
    from shapegen_data.splits import make_split, write_split

    shared = _shared_tmp(tmp_path_factory, worker_id)
    out = shared / "demo_shapenet"
    with FileLock(str(shared / "demo_shapenet.lock")):
        if not (out / ".complete").exists():
            root = SAMPLES / "shapenet" / "ShapeNetCore.v2"
            split_file = shared / "demo_split.json"
            write_split(make_split(discover(root, "shapenet"), "shapenet-13-42"), split_file)
            code = build_dataset(root, out, DEMO_BUILD, source="shapenet",
                                 split=str(split_file), samples=DEMO_SAMPLES,
                                 backgrounds=SAMPLES / "backgrounds", echo=lambda s: None)
            assert code == 0, (out / "failures.jsonl").read_text()
            (out / ".complete").write_text("")
    return out
