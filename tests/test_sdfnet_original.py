"""Training details as the original SDFNet trained: the loss's 4x band on the raw values,
the 8-bit depth of its loader, float32 by default, and one seeded random view per val object
per epoch."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from shapegen_data.cli import main  # noqa: E402
from shapegen_data.sdfnet.config import TrainConfig, config_from_dict  # noqa: E402
from shapegen_data.sdfnet.data import VAL_STREAM  # noqa: E402
from shapegen_data.sdfnet.inputs import (BACKGROUND_DEPTH, compose_sketch,  # noqa: E402
                                         depth_range, quantize_depth, sketch_input)
from shapegen_data.sdfnet.losses import sdf_loss  # noqa: E402
from synthetic import SyntheticDataset  # noqa: E402
from shapegen_data.sdfnet.train import Trainer  # noqa: E402


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def test_the_weight_band_is_on_the_raw_values_before_the_shift():
    # raw = ours + 0.003: ours 0.008 is raw 0.011 (outside the band), ours -0.012 is raw
    # -0.009 (inside); each with a far point (weight 1), errors 0.1
    sdf = torch.tensor([[0.008, 0.2]])
    assert sdf_loss(sdf + 0.1, sdf).item() == pytest.approx(0.2, rel=1e-5)
    sdf = torch.tensor([[-0.012, 0.2]])
    assert sdf_loss(sdf + 0.1, sdf).item() == pytest.approx(0.5, rel=1e-5)
    sdf = torch.tensor([[0.0, -0.0125, 0.0065]])  # the band's inside, near both ends
    assert sdf_loss(sdf + 0.1, sdf).item() == pytest.approx(1.2, rel=1e-5)


def test_quantize_depth_is_the_original_uint8_of_one_minus_n():
    n = np.array([0.0, 1.0, 0.5, 0.3, 1 / 255, 0.999], np.float32)
    q = quantize_depth(n)
    stored = np.uint8((1 - n) * 255.0)  # the original's float32 file through its loader
    np.testing.assert_allclose(q, 1 - stored / 255.0, atol=1e-7)
    assert q.dtype == np.float32 and q[0] == 0.0 and q[1] == 1.0
    # truncation: never nearer than n, at most a step (and float32's rounding) farther
    assert np.all(q >= n - 1e-7) and np.all(q - n <= 1 / 255 + 1e-6)
    t = quantize_depth(torch.from_numpy(n))
    np.testing.assert_allclose(t.numpy(), q, atol=1e-7)


def _lattice_error(depth: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """How far each depth lies from the original's 8-bit lattice lo + (1 - k/255)(hi - lo)."""
    x = (1 - (depth - lo) / (hi - lo)) * 255
    return np.abs(x - np.round(x))


def test_gt_depth_goes_through_eight_bits_before_resizing():
    ds = SyntheticDataset(1, views=1, resolution=48, seed=4)
    v = ds.view("box000", "basic", 0)
    lo, hi = depth_range(v["depth"], v["mask"])
    x8 = sketch_input(v["depth"], v["normal"], v["mask"], 32, depth_8bit=True)
    xf = sketch_input(v["depth"], v["normal"], v["mask"], 32)
    fg = x8[0] != BACKGROUND_DEPTH
    assert fg.sum() > 50 and np.array_equal(fg, xf[0] != BACKGROUND_DEPTH)
    assert _lattice_error(x8[0][fg], lo, hi).max() < 1e-3
    assert _lattice_error(xf[0][fg], lo, hi).max() > 0.05  # floats are not on it
    step = (hi - lo) / 255
    diff = x8[0][fg] - xf[0][fg]
    assert np.all(np.abs(diff) <= step * 1.001) and np.abs(diff).max() > 0.1 * step
    np.testing.assert_array_equal(x8[1:], xf[1:])  # normals untouched
    # the est input: the estimate's normalized depth quantized the same way
    est = torch.zeros(1, 5, 4, 4)
    est[:, 0] = 0.5
    mask = torch.ones(1, 1, 4, 4)
    rng = torch.tensor([[2.0, 3.0]])
    d8 = compose_sketch(est, mask, rng, depth_8bit=True)[0, 0]
    df = compose_sketch(est, mask, rng)[0, 0]
    assert torch.allclose(df, torch.full_like(df, 2.5))
    assert torch.allclose(d8, torch.full_like(d8, 2.0 + 1 - 127 / 255))


def test_the_trainer_defaults_are_the_originals_float32_and_8_bit_depth(tmp_path):
    cfg = TrainConfig()
    assert cfg.amp is False and cfg.depth_8bit is True
    assert config_from_dict({"task": "sdfnet"}).depth_8bit is False  # runs from before
    sdfnet = main.commands["train"].commands["sdfnet"]
    params = {p.name: p for p in sdfnet.params}
    assert params["amp"].default is False and params["depth_8bit"].default is True
    box = SyntheticDataset(1, views=2, resolution=40, seed=5)
    t = Trainer(TrainConfig(renders="basic", input_kind="gt", image_size=32, batch_size=1,
                            points=64, device="cpu", val_every=0, workers=0), tmp_path / "run",
                reader=box)
    item = t._dataset(t.uids, 0)[(0, 0)]
    view = box.view("box000", "basic", int(item["view"]))
    lo, hi = depth_range(view["depth"], view["mask"])
    d = item["inputs"][0][item["inputs"][0] != BACKGROUND_DEPTH]
    assert len(d) > 20 and _lattice_error(d, lo, hi).max() < 1e-3


def test_validation_draws_a_seeded_random_view_per_object_per_epoch(tmp_path):
    torch.manual_seed(0)
    data = SyntheticDataset(4, views=5, resolution=32, seed=6, splits=("train", "val"))
    cfg = TrainConfig(renders="basic", input_kind="gt", image_size=32, batch_size=2,
                      points=64, device="cpu", val_points=256, seed=1, workers=0)
    t = Trainer(cfg, tmp_path / "run", reader=data)
    assert len(t.uids) == 2 and len(t.val_uids) == 2  # one epoch is one step of 2
    assert t.val_keys(1) == t.val_keys(1) and t.val_keys(1) != t.val_keys(2)
    assert Trainer(cfg, tmp_path / "other", reader=data).val_keys(3) == t.val_keys(3)
    ds = t._dataset(t.val_uids, VAL_STREAM, n_points=cfg.val_points)
    views = {j: set() for j in range(2)}
    for step in range(1, 13):
        for j, key in enumerate(t.val_keys(step)):
            assert key[0] == j
            views[j].add(int(ds[key]["view"]))
    assert all(len(v) >= 3 for v in views.values()), views  # 12 epochs, 5 views each
    # validate() takes those items: the loss moves from epoch to epoch, not within one
    t.cfg.batch_size = 1  # two steps per epoch now
    t.step = 1
    first = t.validate()
    t.step = 2
    same_epoch = t.validate()
    t.step = 3
    next_epoch = t.validate()
    assert same_epoch == first
    assert next_epoch["val_loss"] != first["val_loss"]
