"""Evaluation: mesh extraction, a model fitted to one object reconstructs it, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from click.testing import CliRunner  # noqa: E402

from shapegen_data.cli import main  # noqa: E402
from shapegen_data.sdfnet.evaluate import evaluate, extract_mesh, grid_points  # noqa: E402
from synthetic import SyntheticDataset  # noqa: E402
from shapegen_data.sdfnet.train import TrainConfig, train  # noqa: E402


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def signed_volume(v, f):
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


@pytest.mark.parametrize("rep", ["sdf", "occ"])
def test_marching_cubes_finds_the_level_set_wound_outward(rep):
    axis, pts = grid_points(39)  # 39 cells, 40 points a side
    assert np.allclose(pts.reshape(40, 40, 40, 3)[3, 5, 7], [axis[3], axis[5], axis[7]])
    r = 0.3
    sdf = np.linalg.norm(pts, axis=1) - r
    if rep == "sdf":
        v, f = extract_mesh(sdf.reshape(40, 40, 40), axis, 0.003, inside_low=True)
        want = r + 0.003
    else:  # occupancy probability falling across the surface; 0.2 sits outside r
        prob = 1 / (1 + np.exp(sdf / 0.02))
        v, f = extract_mesh(prob.reshape(40, 40, 40), axis, 0.2, inside_low=False)
        want = r + 0.02 * np.log(4)
    radius = np.linalg.norm(v, axis=1)
    assert abs(radius.mean() - want) < 0.01 and radius.std() < 0.01
    assert signed_volume(v, f) == pytest.approx(4 / 3 * np.pi * want ** 3, rel=0.1)
    # a surface cut by the box is closed by the padding
    v2, f2 = extract_mesh((pts[:, 0] - 0.6).reshape(40, 40, 40), axis, 0.003, inside_low=True)
    assert signed_volume(v2, f2) > 1.0  # nearly the whole 1.1^3 box is inside
    v3, f3 = extract_mesh(np.ones((40, 40, 40)), axis, 0.003, inside_low=True)
    assert len(v3) == 0 and len(f3) == 0


def test_a_model_fitted_to_one_object_reconstructs_it(tmp_path):
    """oc coordinates, gt input: fit one box, then eval's FS@5 against its truth.
    Fits are chaotic at this size: 100 steps at lr 2e-3 gave FS@5 0.45-0.82 over seeds and
    kernel sets (a 0.5 bound failed on portable kernels); 250 steps at 1e-3 gave 0.60-0.97
    over seeds 0-3 on both (0.83 and 0.93 at this test's seed 0), so the bound is 0.4."""
    box = SyntheticDataset(1, views=4, resolution=64, splits=("test",))
    cfg = TrainConfig(task="sdfnet", renders="basic", subset="test", steps=250, batch_size=4,
                      input_kind="gt", coords="oc", image_size=64, points=256, lr=1e-3,
                      log_every=10, val_every=0, checkpoint_every=1000, workers=0)
    train(cfg, tmp_path / "run", echo=lambda *_: None, progress=False, reader=box)
    res = evaluate(tmp_path / "run", box, subset="test", resolution=32, device="cpu",
                   pred_points=20_000, iou_points=4000, progress=False)
    obj = res["objects"]["box000"]
    print("fitted box:", {k: obj[k] for k in ("fs@1", "fs@5", "iou", "cd")})
    assert obj["fs@5"] >= 0.4, obj
    assert obj["iou"] > 0.3, obj
    # the same network scored against another box is clearly worse: the metric sees the shape
    other = SyntheticDataset(2, views=4, resolution=64, splits=("test",), seed=5)
    other._views["box000"] = box._views["box000"]  # same input image, different truth
    wrong = evaluate(tmp_path / "run", other, subset="test", resolution=32, device="cpu",
                     pred_points=20_000, iou_points=4000, limit=1, progress=False)
    assert wrong["objects"]["box000"]["fs@1"] < obj["fs@1"]


# ------------------------------------------------------------------ command line
@pytest.fixture(scope="module")
def disk_boxes(tmp_path_factory):
    """Five boxes written as a real dataset folder: seen and unseen classes, all subsets."""
    ds = SyntheticDataset(5, views=2, resolution=32,
                          splits=("train", "train", "val", "test", "test"),
                          categories=("03001627", "03797390"))
    return ds.write(tmp_path_factory.mktemp("boxes") / "ds")


def run_cli(*args):
    res = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    return res


SMALL = ("--steps", 2, "--batch-size", 2, "--image-size", 32, "--device", "cpu",
         "--log-every", 1, "--seed", 1)


def test_train_and_eval_from_the_command_line(disk_boxes, tmp_path):
    run = tmp_path / "run"
    res = run_cli("train", "sdfnet", disk_boxes, "--renders", "basic", "--out", run,
                  "--input", "gt", "--coords", "3dof", "--points", 64, "--workers", 2,
                  "--val-every", 2, *SMALL)
    assert res.exit_code == 0, res.output
    assert (run / "checkpoint.pt").is_file()
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2] and "val_loss" in log[-1]

    res = run_cli("eval", disk_boxes, "--checkpoint", run, "--resolution", 16, "--json",
                  "--device", "cpu", "--pred-points", 2000, "--iou-points", 500)
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert set(out) == {"mean", "objects", "averages", "groups"}  # the contract's keys and both averages
    assert sorted(out["objects"]) == ["box003", "box004"]  # the test subset
    for key in ("cd", "nc", "fs@1", "fs@5"):
        assert key in out["mean"]
        assert np.isclose(out["mean"][key],
                          np.mean([o[key] for o in out["objects"].values()]))

    report = tmp_path / "report.json"
    res = run_cli("eval", disk_boxes, "--checkpoint", run, "--resolution", 16, "--device",
                  "cpu", "--pred-points", 2000, "--iou-points", 500, "--subset", "all",
                  "--report", report, "--write-meshes", tmp_path / "meshes")
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    assert any(x.startswith("seen") for x in lines) and any(x.startswith("unseen")
                                                           for x in lines)
    groups = json.loads(report.read_text())["groups"]
    assert groups["seen"]["n"] == 3 and groups["unseen"]["n"] == 2
    assert groups["category/03797390"]["n"] == 2
    assert len(list((tmp_path / "meshes").glob("*.png"))) == 5


def test_estimator_then_est_input_from_the_command_line(disk_boxes, tmp_path):
    res = run_cli("train", "estimator", disk_boxes, "--renders", "basic", "--out",
                  tmp_path / "est", *SMALL)
    assert res.exit_code == 0, res.output
    res = run_cli("train", "sdfnet", disk_boxes, "--renders", "basic", "--out",
                  tmp_path / "sdf", "--input", "est", "--points", 64, *SMALL)
    assert res.exit_code == 2 and "--estimator" in res.output
    res = run_cli("train", "sdfnet", disk_boxes, "--renders", "basic", "--out",
                  tmp_path / "sdf", "--input", "est", "--estimator", tmp_path / "est",
                  "--rep", "occ", "--points", 64, *SMALL)
    assert res.exit_code == 0, res.output
    res = run_cli("eval", disk_boxes, "--checkpoint", tmp_path / "sdf", "--resolution", 16,
                  "--json", "--device", "cpu", "--pred-points", 2000, "--limit", 1)
    assert res.exit_code == 0, res.output
    assert len(json.loads(res.stdout)["objects"]) == 1


def test_bad_usage_exits_2(disk_boxes, tmp_path):
    res = run_cli("eval", tmp_path, "--checkpoint", tmp_path / "nothing")
    assert res.exit_code == 2 and "index.sqlite" in res.output
    res = run_cli("eval", disk_boxes, "--checkpoint", tmp_path / "nothing", "--device", "cpu")
    assert res.exit_code == 2 and "checkpoint" in res.output
    res = run_cli("train", "sdfnet", disk_boxes, "--renders", "nosuch", "--out",
                  tmp_path / "r", *SMALL)
    assert res.exit_code == 2 and "nosuch" in res.output
