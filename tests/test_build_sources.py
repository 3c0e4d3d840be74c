"""An edited source mesh: a render in between refuses it and leaves the index as it was, and the
next build picks the edit up (new hash, new geometry) without touching the other objects. Real
geometry, real Cycles, real HDF5."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from conftest import TINY_RUN, make_tree, tiny_config
from shapegen_data.cli import main
from shapegen_data.fileio import file_sha256
from shapegen_data.pipeline import build_dataset
from shapegen_data.shards import open_dataset
from shapegen_data.shards.schema import object_group

pytestmark = pytest.mark.slow  # builds a dataset with Cycles renders

MUG = "03797390/f7fe99a57f62e816c4f5edb6ec6503e9"      # 456 faces: the one edited
TABLE = "04379243/120a3539deb2490aed22a3276032af87"    # 196 faces: left alone
CONFIG = tiny_config(shard_size=1)  # one object per shard
BUILD = {**TINY_RUN, "scenes": ("basic",)}


def _stretch_x(obj: Path, factor: float) -> None:
    """Scale the OBJ's vertex x coordinates: a change normalization cannot undo."""
    lines = []
    for line in obj.read_text().splitlines():
        if line.startswith("v "):
            x, y, z = (float(t) for t in line.split()[1:4])
            line = f"v {x * factor:.6f} {y:.6f} {z:.6f}"
        lines.append(line)
    obj.write_text("\n".join(lines) + "\n")


def _object_files(out: Path, uid: str) -> dict[str, bytes]:
    """Every shard file that holds ``uid`` (geometry and each render set), by path -> bytes."""
    paths = [p for p in out.rglob("shard-*.h5") if ".tmp-" not in p.name]
    held = {}
    for p in paths:
        with h5py.File(p, "r") as f:
            if object_group(uid) in f:
                held[str(p.relative_to(out))] = p.read_bytes()
    return held


def test_an_edit_seen_first_by_render_is_rebuilt_by_the_next_build(tmp_path):
    tree = make_tree(tmp_path / "tree", (MUG, TABLE))
    out = tmp_path / "out"
    assert build_dataset(tree, out, CONFIG, echo=lambda s: None, **BUILD) == 0
    ds = open_dataset(out)
    mug, table = (next(u for u in ds.uids if m.split("/")[1] in u) for m in (MUG, TABLE))
    old_sha = ds.info(mug)["source_sha256"]
    old_mug = ds.geometry(mug)
    table_files = _object_files(out, table)
    assert table_files and len(table_files) == 2  # its geometry shard and its basic shard

    obj = tree / MUG / "models" / "model_normalized.obj"
    _stretch_x(obj, 1.3)
    new_sha = file_sha256(obj)
    assert new_sha != old_sha

    r = CliRunner().invoke(main, ["render", str(out), "--scene", "lrbg", "--samples", "2"])
    assert r.exit_code == 1 and "1 x source missing or changed" in r.output, r.output
    failed = [json.loads(l) for l in (out / "failures.jsonl").read_text().splitlines()]
    assert [(f["uid"], f["stage"]) for f in failed] == [(mug, "render:lrbg")]
    assert "source changed" in failed[0]["error"]  # the edited mug is refused ...
    ds = open_dataset(out)
    assert "lrbg" not in ds.info(mug).get("renders", {})
    assert "lrbg" in ds.info(table)["renders"]  # ... the table is rendered
    assert ds.info(mug)["source_sha256"] == old_sha  # the index still describes the old file
    table_files = _object_files(out, table)  # now with its lrbg shard
    assert len(table_files) == 3

    lines: list[str] = []
    assert build_dataset(tree, out, CONFIG, echo=lines.append, **BUILD) == 0
    assert any(l.startswith("geometry: 1 built, 1 already done") for l in lines), lines
    assert any(l.startswith("basic: 1 built, 1 already done") for l in lines), lines
    ds = open_dataset(out)
    assert ds.info(mug)["source_sha256"] == new_sha
    g = ds.geometry(mug)
    assert g["attrs"]["source_sha256"] == new_sha
    # the stretched mug is another shape: its watertight mesh and its samples changed
    assert not np.array_equal(g["mesh_vertices"], old_mug["mesh_vertices"])
    assert not np.array_equal(g["sdf_values"], old_mug["sdf_values"])
    assert _object_files(out, table) == table_files  # the table untouched, byte for byte
