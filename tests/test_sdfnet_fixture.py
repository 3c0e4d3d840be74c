"""The trainer on the shared tiny fixture dataset (real meshes, Cycles renders, shards)."""

from __future__ import annotations

import json

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("shapegen_data.render.worker", reason="the renderer is needed to build "
                    "the tiny fixture dataset")

from click.testing import CliRunner  # noqa: E402

from shapegen_data.cli import main  # noqa: E402
from shapegen_data.sdfnet.train import TrainConfig, Trainer  # noqa: E402
from shapegen_data.shards import open_dataset  # noqa: E402
from test_sdfnet_train import fixed_batch_loss as batch_loss  # noqa: E402


pytestmark = pytest.mark.slow  # renders with Cycles or builds datasets

@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def test_a_few_steps_on_fixture_shards_lower_the_loss(tiny_dataset, tmp_path):
    """30 steps at batch 2, lr 1e-3: after / before 0.11 to 0.28 over seeds 0-2 with torch's
    portable kernels and with AVX2, far under the bound. (At the paper's lr 1e-4 the ratio
    was 0.41 with one kernel set and 0.52 with the other: too near 0.7 for any CPU.)"""
    cfg = TrainConfig(task="sdfnet", dataset=str(tiny_dataset), renders="lrbg", steps=30,
                      batch_size=2, input_kind="gt", coords="3dof", image_size=32, points=128,
                      lr=1e-3, log_every=1, val_every=0, workers=2, device="cpu")
    trainer = Trainer(cfg, tmp_path / "run", echo=lambda *_: None, progress=False)
    assert trainer.uids == sorted(open_dataset(tiny_dataset).subset("train"))
    before = batch_loss(trainer)
    trainer.fit()
    after = batch_loss(trainer)
    assert after < 0.5 * before, (before, after)


def test_eval_on_fixture_shards_scores_the_test_objects(tiny_dataset, tmp_path):
    run = tmp_path / "run"
    res = CliRunner().invoke(main, [
        "train", "sdfnet", str(tiny_dataset), "--renders", "basic", "--out", str(run),
        "--input", "img", "--steps", "2", "--batch-size", "2", "--image-size", "32",
        "--points", "64", "--device", "cpu"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(main, [
        "eval", str(tiny_dataset), "--checkpoint", str(run), "--renders", "lrbg",
        "--resolution", "16", "--pred-points", "2000", "--iou-points", "500", "--json",
        "--device", "cpu"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert set(out) == {"mean", "objects", "averages", "groups"}  # the contract's keys and both averages
    assert sorted(out["objects"]) == sorted(open_dataset(tiny_dataset).subset("test"))
    assert all(o["category"] == "03797390" for o in out["objects"].values())  # the mug
