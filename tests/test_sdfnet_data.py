"""The trainer's frames, inputs, datasets and sampler (synthetic boxes, no Blender)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from shapegen_data.camera import back_project, random_rotation  # noqa: E402
from shapegen_data.sdfnet.data import ViewDataset, ViewStream, select_uids  # noqa: E402
from shapegen_data.sdfnet.frames import frame_rotation, to_frame  # noqa: E402
from shapegen_data.sdfnet.inputs import (  # noqa: E402
    BACKGROUND_DEPTH, IMAGENET_MEAN, IMAGENET_STD, compose_sketch, depth_range, resize_nearest,
    rgb_input, sketch_input)
from synthetic import SyntheticDataset, box_sdf  # noqa: E402


@pytest.fixture(scope="module")
def boxes3():
    return SyntheticDataset(3, views=3, resolution=32, dof=3,
                            splits=("train", "val", "test"))


@pytest.fixture(scope="module")
def boxes2():
    return SyntheticDataset(2, views=2, resolution=32, dof=2)


def half(ds, uid):
    return ds.geometry(uid)["attrs"]["half_extents"]


# ------------------------------------------------------------------ frames
def test_sdf_is_unchanged_by_a_3dof_rotation_of_points_and_shape_together(boxes3):
    uid = boxes3.uids[0]
    p, d = boxes3.sdf(uid, 500, np.random.default_rng(1))
    R = random_rotation(np.random.default_rng(2))
    q = to_frame(p, R)
    # the rotated shape's SDF at the rotated points is the value sampled before the rotation
    np.testing.assert_allclose(box_sdf(q @ R, half(boxes3, uid)), d, atol=1e-5)
    # and the rotation moved the points (the check above is not vacuous)
    assert np.abs(q - p).max() > 0.05


@pytest.mark.parametrize("coords", ["2dof", "3dof"])
def test_viewer_centred_points_are_the_camera_frame_without_translation(coords, boxes3, boxes2):
    ds = boxes3 if coords == "3dof" else boxes2
    data = ViewDataset(ds, ds.uids, "basic", input_kind="gt", coords=coords, n_points=400,
                       image_size=32)
    uid = ds.uids[0]
    item = data.item(uid, 1, np.random.default_rng(0))
    view = ds.view(uid, "basic", 1)
    w2c = view["world_to_camera"].astype(np.float64)
    R, t = w2c[:3, :3], w2c[:3, 3]
    # values go with their points: the SDF of the rotated shape at the rotated points
    np.testing.assert_allclose(box_sdf(item["points"] @ R, half(ds, uid)), item["values"],
                               atol=1e-5)
    # the visible surface, back-projected into the camera frame and moved by -t, lies on the
    # zero level set of the shape in this frame: the network's frame is the camera's, centred
    surf_cam = back_project(view["depth"], view["K"], np.eye(4))
    np.testing.assert_allclose(box_sdf((surf_cam - t) @ R, half(ds, uid)), 0.0, atol=1e-4)
    if coords == "2dof":  # no object rotation: the object's +y stays upright in the image
        assert R[0, 1] == pytest.approx(0.0, abs=1e-6)


def test_oc_points_stay_in_the_object_frame(boxes3):
    data = ViewDataset(boxes3, boxes3.uids, "basic", coords="oc", n_points=300, image_size=32)
    uid = boxes3.uids[1]
    item = data.item(uid, 2, np.random.default_rng(5))
    np.testing.assert_allclose(box_sdf(item["points"], half(boxes3, uid)), item["values"],
                               atol=1e-5)
    assert np.array_equal(frame_rotation(np.diag([2.0, 2, 2, 1]), "oc"), np.eye(3))


# ------------------------------------------------------------------ inputs
def test_gt_input_sets_the_background_depth_and_keeps_the_object():
    depth = np.zeros((8, 8), np.float32)
    normal = np.zeros((8, 8, 3), np.float32)
    mask = np.zeros((8, 8), bool)
    mask[2:6, 2:6] = True
    depth[mask] = 2.1
    normal[mask] = [0, 0, -1]
    x = sketch_input(depth, normal, mask, 8)
    assert x.shape == (4, 8, 8)
    assert np.all(x[0][~mask] == BACKGROUND_DEPTH) and np.all(x[0][mask] == np.float32(2.1))
    assert np.all(x[1:, ~mask] == 0) and np.all(x[3][mask] == -1)
    # the est input is laid out the same way: normalized depth (0 at the view's nearest
    # depth), made absolute with the silhouette and the view's range; junk off the mask
    rng = depth_range(depth, mask)
    estimate = np.concatenate([np.where(mask, 0.0, 0.7)[None], np.where(mask, x[1:], 7.0),
                               np.ones((1, 8, 8))]).astype(np.float32)
    est = compose_sketch(torch.from_numpy(estimate[None]),
                         torch.from_numpy(mask[None, None].astype(np.float32)),
                         torch.from_numpy(rng[None]))
    np.testing.assert_array_equal(est[0].numpy(), x)


def test_resize_nearest_never_blends_object_and_background():
    a = np.zeros((32, 32), np.float32)
    a[8:20, 5:30] = 2.5
    r = resize_nearest(a, 24)
    assert r.shape == (24, 24) and set(np.unique(r)) == {0.0, 2.5}


def test_rgb_input_is_resized_and_imagenet_normalized():
    rgb = np.full((40, 40, 3), 255, np.uint8)
    rgb[:20] = 0
    x = rgb_input(rgb, 20)
    assert x.shape == (3, 20, 20) and x.dtype == np.float32
    np.testing.assert_allclose(x[:, -1, 0], (1 - IMAGENET_MEAN) / IMAGENET_STD, rtol=1e-5)
    np.testing.assert_allclose(x[:, 0, 0], -IMAGENET_MEAN / IMAGENET_STD, rtol=1e-5)


# ------------------------------------------------------------------ sampler and dataset
def test_view_stream_one_pass_per_epoch_full_batches_and_resumable():
    full = list(ViewStream(5, 3, seed=7, start=0, end=10))
    assert all(len(b) == 3 for b in full)
    positions = [p for b in full for _, p in b]
    assert positions == list(range(30))
    objs = [i for b in full for i, _ in b]
    for e in range(6):  # each epoch visits every object once
        assert sorted(objs[5 * e:5 * e + 5]) == list(range(5))
    assert objs[:5] != objs[5:10] or objs[5:10] != objs[10:15]  # reshuffled per epoch
    assert list(ViewStream(5, 3, seed=7, start=4, end=10)) == full[4:]
    assert list(ViewStream(5, 3, seed=8, start=0, end=10)) != full
    # more batch than objects: the batch wraps into the next epoch, still full
    small = list(ViewStream(2, 5, seed=0, start=0, end=2))
    assert [len(b) for b in small] == [5, 5]


def test_items_depend_on_their_key_alone_and_load_in_workers(boxes3):
    data = ViewDataset(boxes3, boxes3.uids, "basic", input_kind="img", coords="3dof",
                       n_points=64, image_size=32, seed=3)
    a, b = data[(2, 17)], data[(2, 17)]
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert not np.array_equal(data[(2, 18)]["points"], a["points"])
    assert a["inputs"].shape == (3, 32, 32) and a["points"].shape == (64, 3)
    sampler = ViewStream(len(data), 2, seed=0, start=0, end=3)
    serial = list(torch.utils.data.DataLoader(data, batch_sampler=sampler, num_workers=0))
    parallel = list(torch.utils.data.DataLoader(data, batch_sampler=sampler, num_workers=2))
    for s, p in zip(serial, parallel, strict=True):
        for k in s:
            assert torch.equal(s[k], p[k])


def test_select_uids_by_subset(boxes3):
    assert select_uids(boxes3, "train", "basic") == ["box000"]
    assert select_uids(boxes3, "val", "basic") == ["box001"]
    assert select_uids(boxes3, "all", "basic") == boxes3.uids
    assert select_uids(boxes3, "train", "lrbg") == []  # no such render set
    table = {u: dict(o) for u, o in boxes3.objects.items()}
    table["box001"]["renders"] = {}   # its render failed
    table["box002"].pop("geometry")   # its geometry failed

    class Reader:
        uids, objects = boxes3.uids, table
    assert select_uids(Reader(), "all", "basic") == ["box000"]


@pytest.mark.parametrize("task,input_kind", [("sdfnet", "img"), ("sdfnet", "gt"),
                                             ("estimator", "img")])
def test_items_read_only_the_image_arrays_their_input_needs(boxes3, tmp_path, task,
                                                            input_kind):
    """From shards the trainer reads the arrays its input needs (img: rgb, depth, mask; gt:
    depth, normal, mask), and its items are those made from whole views."""
    from shapegen_data.shards import open_dataset
    ds = open_dataset(boxes3.write(tmp_path / "ds"))
    whole = open_dataset(tmp_path / "ds")

    class WholeViews:  # a reader whose view() cannot select: every image array
        def __getattr__(self, name):
            return getattr(whole, name)

        def view(self, uid, scene, i):
            return whole.view(uid, scene, i)

    asked = []
    view = ds.view
    ds.view = lambda *a, **kw: asked.append(kw.get("fields")) or view(*a, **kw)
    kw = dict(task=task, input_kind=input_kind, n_points=300, image_size=32)
    disk, memory = ViewDataset(ds, ds.uids, "basic", **kw), ViewDataset(
        WholeViews(), ds.uids, "basic", **kw)
    for key in [(0, 0), (1, 5), (2, 7)]:
        a, b = disk[key], memory[key]
        assert sorted(a) == sorted(b)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    want = {("sdfnet", "img"): {"rgb", "depth", "mask"},
            ("sdfnet", "gt"): {"depth", "normal", "mask"},
            ("estimator", "img"): {"rgb", "depth", "normal", "mask"}}[(task, input_kind)]
    assert asked and all(set(f) == want for f in asked)


def test_a_type_error_inside_a_read_is_not_taken_for_a_reader_that_cannot_select():
    """view_arrays asks the reader's signature whether it selects fields; a TypeError raised
    by the read itself (a bad index, h5py's own) reaches the caller instead of a silent
    second read of every array."""
    from shapegen_data.sdfnet.data import view_arrays

    calls = []

    class Selecting:
        def view(self, uid, scene, i, fields=None):
            calls.append(fields)
            raise TypeError("h5py: bad selection")

    class Whole:
        def view(self, uid, scene, i):
            calls.append("whole")
            return {"rgb": i}

    with pytest.raises(TypeError, match="bad selection"):
        view_arrays(Selecting(), "u", "basic", 0, ("rgb",))
    assert calls == [("rgb",)]
    assert view_arrays(Whole(), "u", "basic", 3, ("rgb",)) == {"rgb": 3}
