"""The oracle: the reconstruction path (box, grid, marching cubes, scoring) fed the exact
signed distance of the watertight mesh; the paper IoU against the original's rule."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("torch")

from click.testing import CliRunner  # noqa: E402

from shapegen_data.cli import main  # noqa: E402
from shapegen_data.eval.extract import sample_grid  # noqa: E402
from shapegen_data.eval.volume import iou_from_values, original_strata  # noqa: E402
from shapegen_data.geometry.sampling import SDFNET_BINS, SDFNET_FRACTIONS  # noqa: E402
from shapegen_data.sdfnet.evaluate import evaluate  # noqa: E402
from shapegen_data.sdfnet.losses import inside  # noqa: E402
from synthetic import SyntheticDataset, box_mesh, box_sdf  # noqa: E402


def _oracle_cli(ds, coords, resolution):
    r = CliRunner().invoke(main, ["eval", str(ds), "--oracle", "--coords", coords, "--subset",
                                  "all", "--resolution", str(resolution), "--json"],
                           catch_exceptions=False)
    assert r.exit_code == 0, r.output
    return json.loads(r.stdout)


def test_oracle_in_3dof_scores_as_in_oc_on_fixture_objects(tiny_dataset):
    """Fixture meshes turned by their views' 3-DOF rotations reach past the old box."""
    oc = _oracle_cli(tiny_dataset, "oc", 128)
    vc = _oracle_cli(tiny_dataset, "3dof", 128)
    assert sorted(oc["objects"]) == sorted(vc["objects"]) and len(oc["objects"]) == 3
    for out in (oc, vc):
        assert out["mean"]["fs@5"] >= 0.95
        assert out["mean"]["iou"] > 0.99  # exact values at the strata
    assert abs(vc["mean"]["fs@1"] - oc["mean"]["fs@1"]) <= 0.03 * oc["mean"]["fs@1"]


@pytest.fixture(scope="module")
def long_boxes(tmp_path_factory):
    """Boxes whose rotated corners reach 0.8 from the centre, written as a 3-DOF dataset."""
    ds = SyntheticDataset(9, views=2, resolution=32, surface_points=20000, seed=2)
    keep = [u for u in ds.uids
            if np.linalg.norm(ds._geometry[u]["attrs"]["half_extents"]) >= 0.8]
    assert len(keep) == 2  # box003 and box008: corners 0.8 or more from the centre
    ds.uids = keep
    ds.objects = {u: ds.objects[u] for u in keep}
    return ds.write(tmp_path_factory.mktemp("long") / "ds")


def test_the_box_of_side_1_7_holds_viewer_centred_objects_the_old_one_clips(long_boxes):
    new = evaluate(None, long_boxes, oracle=True, coords="3dof", subset="all",
                   resolution=64, progress=False)
    old = evaluate(None, long_boxes, oracle=True, coords="3dof", subset="all",
                   resolution=64, box=1.1, progress=False)
    oc = evaluate(None, long_boxes, oracle=True, coords="oc", subset="all", resolution=64,
                  progress=False)
    assert new["mean"]["fs@5"] >= 0.95 and oc["mean"]["fs@5"] >= 0.95
    assert abs(new["mean"]["fs@1"] - oc["mean"]["fs@1"]) <= 0.03 * oc["mean"]["fs@1"]
    assert old["mean"]["fs@5"] < 0.95  # the side-1.1 box cut them


def test_coarse_to_fine_equals_the_dense_grid_for_an_exact_sdf():
    half = np.array([0.5, 0.3, 0.2])
    R = np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))[0]
    fn = lambda p: box_sdf(p @ R, half)  # noqa: E731
    axis, dense, n_dense = sample_grid(fn, 64, coarse=None)
    _, fine, n_fine = sample_grid(fn, 64, coarse=16)
    assert n_dense == 65 ** 3 and n_fine < 0.5 * n_dense
    # wherever the surface can be (within a cell's diagonal), the values are the dense ones
    near = np.abs(dense) < 2 * np.sqrt(3) * (axis[1] - axis[0])
    np.testing.assert_array_equal(fine[near], dense[near])
    assert np.array_equal(fine > 0, dense > 0)  # and the sign everywhere


def original_rule_iou(sdf_pred, sdf_gt, iso=0.003):
    """The original SDFNet utils.compute_acc + compute_iou, written again: values on its
    scale (distances whose surface is the 0.003 level), inside at <= iso, occupancies
    thresholded at 0.5, 0 when a union is empty, mean over the batch row."""
    occ1 = (np.asarray(sdf_pred) <= iso).reshape(1, -1).astype(np.float32) >= 0.5
    occ2 = (np.asarray(sdf_gt) <= iso).reshape(1, -1).astype(np.float32) >= 0.5
    union = (occ1 | occ2).astype(np.float32).sum(axis=-1)
    if (union == 0).any():
        return 0.0
    inter = (occ1 & occ2).astype(np.float32).sum(axis=-1)
    return float(np.mean(inter / union))


def test_paper_iou_follows_the_original_rule_on_a_fixed_prediction():
    v, f = box_mesh(np.array([0.5, 0.35, 0.2]))
    points, gt = original_strata(v, f, np.random.default_rng(0))
    assert len(points) == 32768
    counts = np.histogram(np.clip(gt, -1.1, 1.1), bins=SDFNET_BINS)[0]
    assert counts[2:4].sum() >= 0.5 * 32768 * sum(SDFNET_FRACTIONS[2:4]) * 0.99  # near bins
    # the fixed prediction: a thinner, shifted box, as signed distances on our scale
    pred = box_sdf(points - [0.03, 0.0, 0.0], np.array([0.45, 0.35, 0.15]))
    ours = iou_from_values(inside(pred, "sdf"), gt)
    # on the original scale (float64: stored float32 values of nodes on a face are ~1e-8)
    theirs = original_rule_iou(pred + 0.003, gt.astype(np.float64) + 0.003)
    assert ours == pytest.approx(theirs, abs=1e-7)
    assert 0.3 < ours < 0.95
    assert iou_from_values(inside(gt, "sdf"), gt) == 1.0
    assert iou_from_values(np.zeros(len(gt), bool), np.ones(len(gt))) == 0.0  # empty union


def test_eval_takes_one_of_checkpoint_and_oracle(long_boxes, tmp_path):
    r = CliRunner().invoke(main, ["eval", str(long_boxes)])
    assert r.exit_code == 2 and "--oracle" in r.output
    r = CliRunner().invoke(main, ["eval", str(long_boxes), "--oracle", "--checkpoint",
                                  str(tmp_path)])
    assert r.exit_code == 2 and "exactly one" in r.output
    r = CliRunner().invoke(main, ["eval", str(long_boxes), "--oracle", "--last"])
    assert r.exit_code == 2 and "--last" in r.output
