"""The whole build: shards and index, verify, inspect, resume after kill -9, incremental
reruns, re-rendering with a new scene. Real geometry, real Cycles, real HDF5."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
from click.testing import CliRunner

from conftest import (BACKGROUNDS, BROKEN, REPO, TINY_MODELS, TINY_RUN, TINY_SETTINGS,
                      fixture_path, make_tree, tiny_config)
from shapegen_data.cli import main
from shapegen_data.fileio import file_sha256
from shapegen_data.pipeline import build_dataset
from shapegen_data.shards import open_dataset, read_index
from shapegen_data.shards.index import DatasetState
from shapegen_data.shards.verify import verify_dataset


import pytest

pytestmark = pytest.mark.slow  # renders with Cycles or builds datasets

def _all_arrays(out: Path) -> dict[tuple, np.ndarray]:
    """Every array of every object, keyed by (kind, scene, uid, name), via the index."""
    ds = open_dataset(out)
    arrays = {}
    for uid in ds.uids:
        info = ds.info(uid)
        if info.get("geometry"):
            for k, v in ds.geometry(uid).items():
                if k != "attrs":
                    arrays[("geometry", "", uid, k)] = v
        for scene in info.get("renders", {}):
            for k, v in ds.renders(uid, scene).items():
                if k != "attrs":
                    arrays[("render", scene, uid, k)] = v
    return arrays


def _assert_same_arrays(a: Path, b: Path) -> None:
    x, y = _all_arrays(a), _all_arrays(b)
    assert sorted(x) == sorted(y)
    for k in x:
        assert x[k].dtype == y[k].dtype and np.array_equal(x[k], y[k]), k


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(".lock"))
    return dst


def _relist(ds: Path, rel: str) -> None:
    """List shard ``rel``'s present checksum and size (so only a content check catches an
    edit of it)."""
    with DatasetState(ds) as st:
        entry = st.shard(rel)
        entry["sha256"], entry["bytes"] = file_sha256(ds / rel), (ds / rel).stat().st_size
        st.add_shard(entry)
        st.save()


def test_index_lists_everything(tiny_dataset):
    idx = read_index(tiny_dataset)
    assert (tiny_dataset / "index.sqlite").is_file()
    assert not (tiny_dataset / "index.json").exists()
    assert idx["schema"] == "shapegen/2" and idx["config_hash"]
    assert idx["config"]["camera"]["distance"] == 2.75
    assert {"bpy", "numpy", "h5py", "shapegen"} <= set(idx["versions"])
    assert set(idx["renders"]) == {"basic", "lrbg"}
    # lrbg fell back to the bundled photos (no --backgrounds): recorded per render set
    assert idx["renders"]["lrbg"]["bundled_backgrounds"] is True
    assert idx["renders"]["basic"]["bundled_backgrounds"] is False
    assert idx["renders"]["lrbg"]["profile"] is None
    assert len(idx["objects"]) == len(TINY_MODELS)
    for s in idx["shards"]:
        p = tiny_dataset / s["path"]
        assert p.stat().st_size == s["bytes"] and file_sha256(p) == s["sha256"]
        with h5py.File(p) as f:
            assert len(f["objects"]) == s["objects"]
    # shard size 2, three objects: two geometry shards and two per render set
    kinds = sorted(s["path"].rsplit("/", 1)[0] for s in idx["shards"])
    assert kinds == ["geometry"] * 2 + ["renders/basic"] * 2 + ["renders/lrbg"] * 2
    splits = {o["category"]: o["split"] for o in idx["objects"].values()}
    assert splits["03797390"] == "test" and splits["04379243"] == "train"
    for o in idx["objects"].values():
        assert o["geometry"].startswith("geometry/shard-")
        assert set(o["renders"]) == {"basic", "lrbg"}
        for scene in ("basic", "lrbg"):  # run-specific: in the index, not in the shards
            t = o["render_timing"][scene]
            assert 0 < t["cycles_s"] <= t["total_s"]
    assert (tiny_dataset / "failures.jsonl").read_text() == ""


def test_reader_gives_contract_shapes(tiny_dataset):
    ds = open_dataset(tiny_dataset)
    uid = ds.uids[0]
    g = ds.geometry(uid)
    assert g["sdf_points"].shape == (TINY_SETTINGS["sdf_points"], 3)
    assert g["sdf_values"].dtype == np.float32 and g["mesh_faces"].dtype == np.int32
    assert set(g["attrs"]) >= {"dataset", "category", "source_path", "source_sha256",
                               "norm_center", "norm_scale"}
    v = ds.view(uid, "lrbg", 1)
    r = TINY_SETTINGS["resolution"]
    assert v["rgb"].shape == (r, r, 3) and v["rgb"].dtype == np.uint8
    assert v["depth"].shape == (r, r) and v["mask"].dtype == bool
    assert np.array_equal(v["mask"], v["depth"] > 0)
    p, d = ds.sdf(uid, 512, np.random.default_rng(0))
    assert p.shape == (512, 3) and d.shape == (512,)


def test_verify_passes_then_catches_a_flipped_byte(tiny_dataset, tmp_path):
    assert verify_dataset(tiny_dataset) == []
    r = CliRunner().invoke(main, ["verify", str(tiny_dataset)])
    assert r.exit_code == 0, r.output
    bad = _copy(tiny_dataset, tmp_path / "bad")
    shard = read_index(bad)["shards"][3]["path"]
    data = bytearray((bad / shard).read_bytes())
    data[len(data) // 2] ^= 0x40
    (bad / shard).write_bytes(bytes(data))
    r = CliRunner().invoke(main, ["verify", str(bad)])
    assert r.exit_code == 1
    assert shard in r.output and "sha256" in r.output


def test_verify_names_shard_and_object_for_inconsistent_arrays(tiny_dataset, tmp_path):
    bad = _copy(tiny_dataset, tmp_path / "bad2")
    idx = read_index(bad)
    uid = sorted(idx["objects"])[0]
    rel = idx["objects"][uid]["renders"]["basic"]
    with h5py.File(bad / rel, "r+") as f:
        d = f[f"objects/{uid}/depth"]
        arr = d[()]
        arr[arr > 0] += 0.3  # depth no longer lands on the mesh
        d[...] = arr
    # Re-list the shard's checksum so only the content check can catch it.
    _relist(bad, rel)
    problems = verify_dataset(bad)
    assert any(rel in p and uid in p and "back-projected" in p for p in problems), problems


def test_verify_takes_the_depth_tolerance_from_the_objects_attrs(tiny_dataset, tmp_path):
    """No default stands in for the offset and grid spacing: an object without them fails."""
    bad = _copy(tiny_dataset, tmp_path / "bad3")
    idx = read_index(bad)
    uid = sorted(idx["objects"])[0]
    rel = idx["objects"][uid]["geometry"]
    with h5py.File(bad / rel, "r+") as f:
        del f[f"objects/{uid}"].attrs["grid_spacing"]
    _relist(bad, rel)
    problems = verify_dataset(bad)
    assert any(uid in p and "'grid_spacing' missing" in p for p in problems), problems


def test_inspect_counts_and_preview(tiny_dataset, tmp_path):
    png = tmp_path / "sheet.png"
    r = CliRunner().invoke(main, ["inspect", str(tiny_dataset), "--json", "--preview", str(png)])
    assert r.exit_code == 0, r.output
    info = json.loads(r.output)
    assert info["objects"] == 3 and info["splits"] == {"train": 2, "test": 1}
    assert info["render_sets"] == {"basic": 3, "lrbg": 3}
    from PIL import Image
    im = np.asarray(Image.open(png))
    assert im.shape[0] > 32 and im.shape[1] == 4 * TINY_SETTINGS["resolution"]
    assert im.std() > 10  # not a blank sheet


def test_rerun_does_nothing_and_changes_nothing(tiny_dataset, tmp_path):
    ds = _copy(tiny_dataset, tmp_path / "again")
    before = {p: file_sha256(p) for p in ds.rglob("*.h5")}
    lines = []
    tree = Path(read_index(ds)["root"])
    assert build_dataset(tree, ds, tiny_config(), echo=lines.append, **TINY_RUN) == 0
    assert any(l.startswith("geometry: 0 built, 3 already done") for l in lines), lines
    assert any(l.startswith("lrbg: 0 built, 3 already done") for l in lines), lines
    assert {p: file_sha256(p) for p in ds.rglob("*.h5")} == before


def test_changed_scene_rerenders_only_that_scene(tiny_dataset, tmp_path):
    ds = _copy(tiny_dataset, tmp_path / "scene")
    tree = Path(read_index(ds)["root"])
    geo_before = {p: file_sha256(p) for p in (ds / "geometry").glob("*.h5")}
    basic_before = {p: file_sha256(p) for p in (ds / "renders/basic").glob("*.h5")}
    text = (REPO / "blender_scenes/lrbg.toml").read_text()
    mine = tmp_path / "lrbg.toml"  # same name, brighter area light
    mine.write_text(text.replace("area_strength_range = [300.0, 650.0]",
                                 "area_strength_range = [700.0, 900.0]"))
    lines = []
    code = build_dataset(tree, ds, tiny_config(), echo=lines.append,
                         **{**TINY_RUN, "scenes": ("basic", str(mine))})
    assert code == 0
    assert any(l.startswith("geometry: 0 built") for l in lines), lines
    assert any(l.startswith("basic: 0 built") for l in lines), lines
    assert any(l.startswith("lrbg: 3 built") for l in lines), lines
    assert {p: file_sha256(p) for p in (ds / "geometry").glob("*.h5")} == geo_before
    assert {p: file_sha256(p) for p in (ds / "renders/basic").glob("*.h5")} == basic_before
    assert verify_dataset(ds) == []
    # The stale lrbg shards are gone from disk and index; the new ones are listed.
    idx = read_index(ds)
    listed = {s["path"] for s in idx["shards"]}
    on_disk = {str(p.relative_to(ds)) for p in ds.rglob("*.h5")}
    assert listed == on_disk


def test_changed_sdf_settings_recompute_only_geometry(tiny_dataset, tmp_path):
    ds = _copy(tiny_dataset, tmp_path / "sdf")
    tree = Path(read_index(ds)["root"])
    renders_before = {p: file_sha256(p) for p in (ds / "renders").rglob("*.h5")}
    lines = []
    code = build_dataset(tree, ds, tiny_config(sdf_points=3000), echo=lines.append, **TINY_RUN)
    assert code == 0
    assert any(l.startswith("geometry: 3 built") for l in lines), lines
    assert any(l.startswith("basic: 0 built") for l in lines), lines
    assert {p: file_sha256(p) for p in (ds / "renders").rglob("*.h5")} == renders_before
    g = open_dataset(ds).geometry(open_dataset(ds).uids[0])
    assert g["sdf_points"].shape == (3000, 3)


def test_render_command_adds_a_paired_render_set(tiny_dataset, tmp_path):
    ds = _copy(tiny_dataset, tmp_path / "rr")
    geo_before = {p: p.read_bytes() for p in (ds / "geometry").glob("*.h5")}
    scene = tmp_path / "dusk.toml"
    scene.write_text((REPO / "blender_scenes/lrbg.toml").read_text()
                     .replace("temperature_range = [5000.0, 7000.0]",
                              "temperature_range = [3000.0, 3500.0]"))
    r = CliRunner().invoke(main, ["render", str(ds), "--scene", str(scene), "--name", "dusk",
                                  "--samples", "2"])
    assert r.exit_code == 0, r.output
    assert {p: p.read_bytes() for p in (ds / "geometry").glob("*.h5")} == geo_before
    d = open_dataset(ds)
    assert d.scenes == ["basic", "dusk", "lrbg"]
    for uid in d.uids:
        a, b = d.renders(uid, "lrbg"), d.renders(uid, "dusk")
        assert np.array_equal(a["world_to_camera"], b["world_to_camera"])  # paired poses
        assert np.array_equal(a["mask"], b["mask"])
    assert verify_dataset(ds) == []


def test_broken_mesh_is_reported_and_the_rest_is_built(tmp_path):
    tree = make_tree(tmp_path / "tree", TINY_MODELS[:1])
    bad = tree / "04379243" / "deadbeef" / "models"
    bad.mkdir(parents=True)
    shutil.copy(BROKEN / "obj_empty.obj", bad / "model_normalized.obj")
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["build", str(tree), "--out", str(out), "--stages", "geometry",
                                  "--grid-resolution", "48", "--sdf-points", "1000",
                                  "--surface-points", "500", "--iou-points", "500",
                                  "--workers", "1"])
    assert r.exit_code == 1, r.output
    fails = [json.loads(l) for l in (out / "failures.jsonl").read_text().splitlines()]
    assert len(fails) == 1 and fails[0]["uid"] == "04379243_deadbeef"
    assert fails[0]["stage"] == "geometry"
    assert "deadbeef/models/model_normalized.obj" in fails[0]["error"]
    ds = open_dataset(out)
    assert ds.info("03797390_f7fe99a57f62e816c4f5edb6ec6503e9")["geometry"]
    assert ds.uids == ["03797390_f7fe99a57f62e816c4f5edb6ec6503e9"]  # the failed one is not
    assert verify_dataset(out) == []


def test_bad_inputs_exit_2(tmp_path):
    r = CliRunner().invoke(main, ["build", str(tmp_path / "nope"), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "nope" in r.output
    r = CliRunner().invoke(main, ["render", str(tmp_path / "none"), "--scene", "basic"])
    assert r.exit_code == 2 and "not a shapegen dataset" in r.output
    r = CliRunner().invoke(main, ["verify", str(tmp_path / "none")])
    assert r.exit_code == 2 and "index.sqlite" in r.output
    r = CliRunner().invoke(main, ["build", str(tmp_path), "--out", str(tmp_path / "o"),
                                  "--source", "folder", "--samples", "0"])
    assert r.exit_code == 2 and "cycles.samples" in r.output


# --------------------------------------------------------------------------- --profile paper
def test_paper_profile_without_sun_backgrounds_is_an_error(tmp_path):
    """Before any work: the flag to pass and the layout it wants are named."""
    tree = make_tree(tmp_path / "tree", models=TINY_MODELS[:1])
    out = tmp_path / "o"
    r = CliRunner().invoke(main, ["build", str(tree), "--out", str(out), "--profile", "paper",
                                  "--scene", "basic", "--scene", "lrbg"])
    assert r.exit_code == 2, r.output
    assert "--backgrounds" in r.output and "SUN397" in r.output and "'lrbg'" in r.output
    assert not out.exists()
    # a flag that contradicts the profile is an error too, naming both
    r = CliRunner().invoke(main, ["build", str(tree), "--out", str(out), "--profile", "paper",
                                  "--scene", "basic", "--pose-mode", "uniform"])
    assert r.exit_code == 2 and "--pose-mode uniform" in r.output \
        and "--profile paper" in r.output, r.output


def test_paper_profile_on_render_needs_sun_backgrounds_and_the_originals_poses(tiny_dataset,
                                                                               tmp_path):
    ds = _copy(tiny_dataset, tmp_path / "rp")
    r = CliRunner().invoke(main, ["render", str(ds), "--scene", "lrbg", "--name", "p",
                                  "--profile", "paper"])
    assert r.exit_code == 2 and "--backgrounds" in r.output and "SUN397" in r.output, r.output
    # the tiny dataset is 3-DOF with uniform rotations: not the paper's poses
    r = CliRunner().invoke(main, ["render", str(ds), "--scene", "basic", "--name", "p",
                                  "--profile", "paper"])
    assert r.exit_code == 2 and "--pose-mode uniform" in r.output, r.output
    assert "p" not in read_index(ds)["renders"]


def test_bundled_photos_over_100_objects_warn_and_are_recorded():
    """The check every photo render set of build and render goes through (the build's
    summary prints the warning; the index keeps the flag, as the tiny dataset's shows)."""
    from shapegen_data.config import load_scene
    from shapegen_data.errors import InputError
    from shapegen_data.pipeline.build import check_backgrounds
    lrbg, basic = load_scene("lrbg"), load_scene("basic")
    bundled, warn = check_backgrounds(lrbg, "lrbg", None, 101, None)
    assert bundled and "101 objects" in warn and "--backgrounds" in warn and "SUN397" in warn
    assert check_backgrounds(lrbg, "lrbg", None, 100, None) == (True, None)
    fixture_path(BACKGROUNDS)
    assert check_backgrounds(lrbg, "lrbg", BACKGROUNDS, 10**6, None) == (False, None)
    assert check_backgrounds(lrbg, "lrbg", BACKGROUNDS, 10**6, "paper") == (False, None)
    assert check_backgrounds(basic, "basic", None, 10**6, "paper") == (False, None)
    with pytest.raises(InputError, match="--backgrounds.*SUN397"):
        check_backgrounds(lrbg, "lrbg", None, 1, "paper")


def test_paper_profile_build_resolves_to_the_originals_settings(tmp_path):
    """`build --profile paper` with SUN-style photos: the index records the profile, the
    original's poses, and the lrbg scene with the original's jitter, fixed samples (here
    --samples 1: a size, which wins over the scene's count) and the nearest denoiser."""
    from shapegen_data.config import load_scene, profile_scene, replace, stable_hash
    tree = make_tree(tmp_path / "tree", models=TINY_MODELS[:1])
    out = tmp_path / "p"
    r = CliRunner().invoke(main, ["build", str(tree), "--out", str(out), "--profile", "paper",
                                  "--scene", "lrbg", "--backgrounds", str(BACKGROUNDS),
                                  "--views", "2", "--resolution", "16", "--samples", "1",
                                  "--sdf-points", "500", "--surface-points", "500",
                                  "--iou-points", "500", "--grid-resolution", "32",
                                  "--workers", "1"])
    assert r.exit_code == 0, r.output
    assert "warning" not in r.output
    idx = read_index(out)
    assert idx["config"]["poses"]["rotation"] == "original"
    entry = idx["renders"]["lrbg"]
    assert entry["profile"] == "paper" and entry["bundled_backgrounds"] is False
    scene = entry["scene"]
    assert scene["light_jitter"] == "original"
    assert scene["cycles"]["adaptive_threshold"] == 0 and scene["cycles"]["samples"] == 1
    assert scene["cycles"]["denoiser_quality"] == "HIGH"
    want = replace(profile_scene(load_scene("lrbg"), "paper"), **{"cycles.samples": 1})
    assert entry["scene_hash"] == stable_hash(want)


def _cli_build(tree: Path, out: Path) -> list[str]:
    args = [sys.executable, "-m", "shapegen_data.cli", "build", str(tree), "--out", str(out),
            "--scene", "basic", "--views", "2", "--resolution", "32", "--samples", "2",
            "--sdf-points", "4000", "--surface-points", "2000", "--iou-points", "2000",
            "--grid-resolution", "64", "--shard-size", "1", "--workers", "2"]
    return args


def _shards_written(out: Path) -> int:
    return sum(1 for p in out.rglob("shard-*.h5") if ".tmp-" not in p.name)


def test_killed_build_resumes_to_identical_arrays(tmp_path):
    """kill -9 at three random moments, each after a random number of finished shards (a
    moment tied to progress, not to wall time, so a loaded machine cannot let a run finish
    before its kill), then a rerun equals an uninterrupted build array by array."""
    tree = make_tree(tmp_path / "tree")
    ref, out = tmp_path / "ref", tmp_path / "out"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    subprocess.run(_cli_build(tree, ref), check=True, env=env, capture_output=True)
    total = _shards_written(ref)  # 3 geometry + 3 render shards (shard size 1)
    rng = np.random.default_rng(7)
    kills = 0
    for target in sorted(rng.choice(np.arange(1, total), 3, replace=False)):
        p = subprocess.Popen(_cli_build(tree, out), env=env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, start_new_session=True)
        while p.poll() is None and _shards_written(out) < target:
            time.sleep(0.05)
        time.sleep(float(rng.uniform(0, 0.5)))  # somewhere inside the next unit
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)  # kill -9 the build and its workers
            kills += 1
        p.wait()
    assert kills >= 1
    subprocess.run(_cli_build(tree, out), check=True, env=env, capture_output=True)
    _assert_same_arrays(ref, out)
    assert verify_dataset(out) == []
    leftovers = [p for p in out.rglob("*") if ".tmp-" in p.name]
    assert leftovers == []


def test_replanning_after_a_kill_never_reuses_a_shard_path(tmp_path):
    """A killed run left a plan; the rerun brings new objects: every unit gets its own path."""
    from shapegen_data.config import BuildConfig
    from shapegen_data.pipeline.build import make_stage_geometry
    from shapegen_data.pipeline.merge import cut_into_units
    from shapegen_data.pipeline.units import ObjectSpec
    from shapegen_data.shards.index import DatasetState

    cfg = BuildConfig(shard_size=2)
    stage = make_stage_geometry(cfg)

    def spec(u):
        return ObjectSpec(uid=u, dataset="x", category="c", path="/x", rel_path="x",
                          source_sha256="s", object_key="k")

    with DatasetState(tmp_path / "ds") as st:
        first = cut_into_units(st, stage, [spec(u) for u in "abcdef"], cfg, "/")
        assert [u.shard_path for u in first] == [f"geometry/shard-0000{i}.h5" for i in range(3)]
        st.add_shard({"path": first[0].shard_path, "sha256": "", "bytes": 0, "objects": 2})
        st.finish_unit("geometry", first[0].shard_path)  # unit 0 finished, then the kill
        again = cut_into_units(st, stage, [spec(u) for u in "cdefgh"], cfg, "/")
    paths = [u.shard_path for u in again]
    assert len(set(paths)) == len(paths)
    assert first[0].shard_path not in paths
    by_path = {u.shard_path: [o.uid for o in u.objects] for u in again}
    assert by_path["geometry/shard-00001.h5"] == ["c", "d"]  # the old plan's unit is reused
    assert sorted(u for us in by_path.values() for u in us) == list("cdefgh")


def test_full_disk_stops_with_a_clear_error_and_keeps_finished_work(tiny_dataset, tmp_path,
                                                                    monkeypatch):
    from shapegen_data.shards import writer
    ds = _copy(tiny_dataset, tmp_path / "full")
    tree = Path(read_index(ds)["root"])
    # Ask for more free space than any disk has: the writer must refuse before HDF5 fails.
    monkeypatch.setattr(writer, "RESERVE_BYTES", 1 << 60)
    r = CliRunner().invoke(main, ["build", str(tree), "--out", str(ds), "--scene", "basic",
                                  "--stages", "geometry", "--sdf-points", "3333",
                                  "--grid-resolution", "64", "--workers", "1"])
    assert r.exit_code == 1
    assert "disk full" in r.output and "finished shards are intact" in r.output
    assert verify_dataset(ds) == []  # what was complete is intact
    assert not [p for p in ds.rglob("*") if ".tmp-" in p.name]


def test_render_of_a_moved_dataset_names_the_root(tiny_dataset, tmp_path):
    ds = _copy(tiny_dataset, tmp_path / "moved")
    with DatasetState(ds) as st:
        st.index["root"] = str(tmp_path / "gone")
        st.save()
    r = CliRunner().invoke(main, ["render", str(ds), "--scene", "basic", "--name", "again"])
    assert r.exit_code == 2 and str(tmp_path / "gone") in r.output
