"""The training loop: loss goes down, resume is exact, run directories, est input, devices."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from shapegen_data.errors import InputError  # noqa: E402
from shapegen_data.sdfnet.checkpoint import load_checkpoint, read_log  # noqa: E402
from shapegen_data.sdfnet.data import TRAIN_STREAM, ViewStream  # noqa: E402
from synthetic import SyntheticDataset  # noqa: E402
from shapegen_data.sdfnet.train import (TrainConfig, Trainer, read_losses,  # noqa: E402
                                        resolve_device, train)


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def boxes():
    return SyntheticDataset(4, views=2, resolution=32, splits=("train", "train", "train", "val"))


def small(**kw) -> TrainConfig:
    base = dict(task="sdfnet", renders="basic", steps=6, batch_size=2, input_kind="gt",
                coords="3dof", image_size=32, points=128, lr=1e-3, log_every=1, val_every=0,
                checkpoint_every=1000, workers=0)
    base.update(kw)
    return TrainConfig(**base)


def fixed_batch_loss(trainer: Trainer) -> float:
    """The loss of the first training batch (train-mode forward, no update)."""
    ds = trainer._dataset(trainer.uids, TRAIN_STREAM)
    keys = next(iter(ViewStream(len(trainer.uids), 4, seed=99, start=0, end=1)))
    batch = torch.utils.data.default_collate([ds[k] for k in keys])
    with torch.no_grad():
        return float(trainer.loss(trainer._to_device(batch)))


@pytest.fixture(scope="module")
def one_box():
    """One training object with one view: every step sees the same input, as the fixed
    batch does, so the fall of its loss is the network's and not the sampling's."""
    return SyntheticDataset(2, views=1, resolution=32, splits=("train", "val"))


@pytest.mark.parametrize("kw,factor", [
    (dict(task="sdfnet", input_kind="gt", rep="sdf"), 0.5),
    # BCE starts near ln 2 and falls slowly on near-surface points
    (dict(task="sdfnet", input_kind="img", rep="occ", coords="oc"), 0.85),
    (dict(task="estimator"), 0.5),
], ids=["sdf-gt-3dof", "occ-img-oc", "estimator"])
def test_a_few_steps_lower_the_loss(kw, factor, one_box, tmp_path):
    """20 steps on one object fit it: after / before is about 0.17, 0.72 and 0.22 with
    torch's portable kernels and with AVX2 alike (to 0.01), far from each bound. (10 steps
    over three objects at lr 3e-4 gave ratios that moved by 0.06 between the two kernels
    and crossed the old bound of 0.95 for occ-img-oc on AVX2: 0.952.)"""
    trainer = Trainer(small(steps=20, lr=1e-3, **kw), tmp_path / "run", echo=lambda *_: None,
                      progress=False, reader=one_box)
    before = fixed_batch_loss(trainer)
    trainer.fit()
    after = fixed_batch_loss(trainer)
    assert after < factor * before, (before, after)


def test_a_resumed_run_continues_with_the_same_losses(boxes, tmp_path):
    straight = train(small(steps=6), tmp_path / "a", echo=lambda *_: None, progress=False,
                     reader=boxes)["losses"]
    first = train(small(steps=3), tmp_path / "b", echo=lambda *_: None, progress=False,
                  reader=boxes)
    assert first["step"] == 3 and load_checkpoint(tmp_path / "b")["step"] == 3
    second = train(small(steps=6), tmp_path / "b", echo=lambda *_: None, progress=False,
                   reader=boxes)
    assert second["resumed_from"] == 3
    np.testing.assert_allclose(first["losses"] + second["losses"], straight, rtol=1e-6)
    # the log holds each step once, with step, loss and lr
    log = read_log(tmp_path / "b")
    assert [r["step"] for r in log] == [1, 2, 3, 4, 5, 6]
    assert all({"step", "loss", "lr"} <= set(r) for r in log)
    assert list(read_losses(tmp_path / "b").values()) == pytest.approx(straight, rel=1e-6)
    a = load_checkpoint(tmp_path / "a")
    b = load_checkpoint(tmp_path / "b")
    for k, v in a["model"].items():
        assert torch.allclose(v.float(), b["model"][k].float(), rtol=1e-5, atol=1e-7), k
    assert b["optimizer"]["state"] and b["rng"]["torch"].numel() > 0


def test_resume_after_a_crash_drops_log_lines_past_the_checkpoint(boxes, tmp_path):
    run = tmp_path / "run"
    train(small(steps=2), run, echo=lambda *_: None, progress=False, reader=boxes)
    with open(run / "log.jsonl", "a") as f:  # a line written after the last checkpoint
        f.write(json.dumps({"step": 3, "loss": 1.0, "lr": 1e-3}) + "\n")
    train(small(steps=3), run, echo=lambda *_: None, progress=False, reader=boxes)
    assert [r["step"] for r in read_log(run)] == [1, 2, 3]
    assert read_log(run)[-1]["loss"] != 1.0


def test_resume_refuses_changed_options(boxes, tmp_path):
    train(small(steps=1), tmp_path / "r", echo=lambda *_: None, progress=False, reader=boxes)
    with pytest.raises(InputError, match="coords"):
        train(small(steps=2, coords="oc"), tmp_path / "r", echo=lambda *_: None,
              progress=False, reader=boxes)


def test_validation_is_logged_at_intervals(boxes, tmp_path):
    train(small(steps=4, val_every=2), tmp_path / "v", echo=lambda *_: None, progress=False,
          reader=boxes)
    log = read_log(tmp_path / "v")
    assert [r["step"] for r in log if "val_loss" in r] == [2, 4]
    assert all(np.isfinite(r["val_loss"]) for r in log if "val_loss" in r)


def test_est_input_uses_a_trained_estimator_and_keeps_it(boxes, tmp_path):
    train(small(task="estimator", steps=2), tmp_path / "est", echo=lambda *_: None,
          progress=False, reader=boxes)
    with pytest.raises(InputError, match="estimator"):
        Trainer(small(input_kind="est"), tmp_path / "x", reader=boxes)
    train(small(input_kind="est", estimator=str(tmp_path / "est"), steps=2), tmp_path / "sdf",
          echo=lambda *_: None, progress=False, reader=boxes)
    est = load_checkpoint(tmp_path / "est")["model"]
    kept = load_checkpoint(tmp_path / "sdf")["estimator"]
    assert kept is not None and all(torch.equal(est[k], kept[k]) for k in est)
    with pytest.raises(InputError, match="not an estimator"):
        train(small(input_kind="est", estimator=str(tmp_path / "sdf"), steps=1),
              tmp_path / "y", echo=lambda *_: None, progress=False, reader=boxes)


def test_device_auto_picks_cuda_only_when_present():
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve_device("cpu").type == "cpu"
    if not torch.cuda.is_available():
        with pytest.raises(InputError, match="CUDA"):
            resolve_device("cuda")


def test_viewer_centred_coords_must_match_the_datasets_dof(boxes, tmp_path):
    with pytest.raises(InputError, match="3-DOF"):
        Trainer(small(coords="2dof"), tmp_path / "r", reader=boxes)
    Trainer(small(coords="oc"), tmp_path / "r", reader=boxes)  # oc fits any data


def test_validation_every_epoch_keeps_best_by_iou_and_eval_reads_it(boxes, tmp_path):
    """3 training boxes at batch 2: epochs end at steps 2, 3, 5, 6; each validation logs loss
    and IoU, best.pt holds the state of the best IoU so far, eval reads it unless --last."""
    from shapegen_data.sdfnet.checkpoint import eval_checkpoint
    from shapegen_data.sdfnet.evaluate import load_run
    run = tmp_path / "run"
    out = train(small(steps=None, epochs=4, val_every=None, lr=3e-3), run, echo=lambda *_: None,
                progress=False, reader=boxes)
    assert out["step"] == 6  # 4 epochs of 3 objects at batch 2, no step limit
    log = read_log(run)
    vals = [r for r in log if "val_iou" in r]
    assert [r["step"] for r in vals] == [2, 3, 5, 6]
    assert all(np.isfinite(r["val_loss"]) and 0 <= r["val_iou"] <= 1 for r in vals)
    best_step, best_iou = None, -1.0
    for r in vals:  # best.pt moves only when the IoU improves
        assert r["best"] == (r["val_iou"] > best_iou)
        if r["best"]:
            best_step, best_iou = r["step"], r["val_iou"]
    best = load_checkpoint(run / "best.pt")
    assert best["step"] == best_step and best["best"]["val_iou"] == pytest.approx(best_iou)
    assert load_checkpoint(run)["step"] == 6
    assert eval_checkpoint(run) == run / "best.pt"
    assert eval_checkpoint(run, last=True) == run / "checkpoint.pt"
    assert load_run(run, "cpu").step == best_step and load_run(run, "cpu", last=True).step == 6


def test_presets_and_the_papers_defaults():
    from shapegen_data.sdfnet.config import apply_preset
    paper = TrainConfig()
    assert (paper.batch_size, paper.points, paper.lr, paper.steps, paper.epochs) == (
        128, 2048, 1e-4, None, None)
    assert paper.val_every is None and paper.val_points == 0  # every epoch, all samples
    small_cfg = TrainConfig(**apply_preset("small", {"batch_size": None, "lr": 3e-4}))
    assert small_cfg.batch_size == 8 and small_cfg.steps == 1000 and small_cfg.lr == 3e-4
    assert TrainConfig(**apply_preset("small", {"batch_size": 4})).batch_size == 4
    with pytest.raises(InputError, match="preset"):
        apply_preset("huge", {})
