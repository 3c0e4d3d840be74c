"""The 2.5D estimator's depth as the paper's: normalized inside the silhouette, and turned back
into absolute depth with the silhouette and the view's range, as the original's consumer."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from shapegen_data.sdfnet.data import ViewDataset  # noqa: E402
from shapegen_data.sdfnet.inputs import (BACKGROUND_DEPTH, absolute_depth,  # noqa: E402
                                         compose_sketch, sketch_input)
from shapegen_data.sdfnet.models import SketchEstimator, SketchFromEstimate  # noqa: E402
from synthetic import SyntheticDataset  # noqa: E402


@pytest.fixture(scope="module")
def boxes():
    return SyntheticDataset(3, views=3, resolution=48)


def _items(boxes, size):
    ds = ViewDataset(boxes, boxes.uids, "basic", task="estimator", image_size=size)
    return [ds.item(u, v) for u in boxes.uids for v in range(3)]


@pytest.mark.parametrize("size", [48, 32])
def test_the_target_depth_is_normalized_to_0_1_inside_the_mask(boxes, size):
    for it in _items(boxes, size):
        m = it["mask"][0] > 0
        d = it["target"][0]
        assert m.any()
        assert d[m].min() >= 0 and d[m].max() <= 1
        assert np.all(d[~m] == 0)
        if size == 48:  # at the stored size the range is the view's own: both ends are hit
            assert d[m].min() == 0 and d[m].max() == pytest.approx(1)
        lo, hi = it["depth_range"]
        assert 0 < lo < hi - 0.05 and hi < BACKGROUND_DEPTH  # in front of the camera


@pytest.mark.parametrize("size", [48, 32])
def test_ground_truth_normalized_depth_converts_back_to_the_stored_depth(boxes, size):
    """The est input's conversion applied to ground-truth normalized depth gives the gt
    input (stored planar depth on the silhouette, 10 off it) within 1 %."""
    for uid in boxes.uids:
        for v in range(3):
            view = boxes.view(uid, "basic", v)
            ds = ViewDataset(boxes, [uid], "basic", task="estimator", image_size=size)
            it = ds.item(uid, v)
            n = torch.from_numpy(it["target"][None, :1])
            mask = torch.from_numpy(it["mask"][None])
            rng = torch.from_numpy(it["depth_range"][None])
            back = absolute_depth(n, mask, rng)[0, 0].numpy()
            gt = sketch_input(view["depth"], view["normal"], view["mask"], size)
            want = gt[0]
            m = it["mask"][0] > 0
            np.testing.assert_allclose(back[m], want[m], rtol=0.01)
            assert np.abs(back[m] / want[m] - 1).max() < 1e-5  # in fact to float precision
            assert np.all(back[~m] == BACKGROUND_DEPTH) and np.all(want[~m] == BACKGROUND_DEPTH)
            # the est input made from a "perfect estimate" is the gt input
            perfect = torch.cat([n, torch.from_numpy(it["target"][None, 1:]),
                                 20 * (mask - 0.5)], 1)
            sketch = compose_sketch(perfect, mask, rng)[0].numpy()
            np.testing.assert_allclose(sketch, gt, rtol=0.01, atol=1e-6)


def test_the_est_adapter_feeds_absolute_depth_on_the_ground_truth_silhouette(boxes):
    ds = ViewDataset(boxes, boxes.uids, "basic", input_kind="est", image_size=32)
    it = ds.item(boxes.uids[0], 1, with_sdf=False)
    adapter = SketchFromEstimate(SketchEstimator())
    x = adapter(torch.from_numpy(it["inputs"])[None], torch.from_numpy(it["mask"])[None],
                torch.from_numpy(it["depth_range"])[None])[0]
    m = it["mask"][0] > 0
    lo, hi = it["depth_range"]
    assert x.shape == (4, 32, 32)
    assert x[0][m].min() >= lo - 1e-5 and x[0][m].max() <= hi + 1e-5  # inside the range
    assert torch.all(x[0][~m] == BACKGROUND_DEPTH) and torch.all(x[1:, ~m] == 0)
