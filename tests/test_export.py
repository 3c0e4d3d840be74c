"""`shapegen export --layout sdfnet-original`: read back with a reader written here from the
original SDFNet code's logic (rehg-lab/3DShapeGen: SDFNet/dataloader.py get_data_sample,
get_points_sdf_sample, get_pointcloud_sample; SDFNet/utils.py get_sdf_h5, apply_rotate), and
compared with our arrays."""

from __future__ import annotations

import glob
import json
import os

import h5py
import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from report_data import BROKEN_UID, dataset_with_failure, demo_dataset
from shapegen_data.camera import sample_views
from shapegen_data.cli import main
from shapegen_data.config import CameraConfig, PoseConfig
from shapegen_data.export.sdfnet_original import (DEPTH_SCALE, ORIGINAL_ISO, original_angles,
                                                  rotation_3dvc)
from shapegen_data.shards import open_dataset


# --------------------------------------------------------------------------- the reader
pytestmark = pytest.mark.slow  # renders with Cycles or builds datasets

def apply_rotate(points, rotate_dict):
    """utils.apply_rotate of the original: R_x(elev) @ R_y(pi + azim) @ points.T."""
    a = np.pi + rotate_dict["azim"] / 180 * np.pi
    e = rotate_dict["elev"] / 180 * np.pi
    r_elev = np.array([[1, 0, 0], [0, np.cos(e), -np.sin(e)], [0, np.sin(e), np.cos(e)]])
    r_azim = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    return (r_elev @ r_azim @ points.T).T


class OriginalReader:
    """The original Dataset's file logic, with its config.py paths (input_size = our image
    size, so its PIL resizes keep every pixel)."""

    def __init__(self, root, mode, input_size):
        self.src_dataset_path = os.path.join(root, "renders")
        self.src_pt_path = os.path.join(root, "sdf")
        self.input_size = input_size
        with open(os.path.join(root, "data_split.json")) as f:
            self.split = json.load(f)[mode]
        self.catnames = sorted(self.split.keys())
        self.obj_cat_map = [(obj, cat) for cat in self.catnames for obj in self.split[cat]
                            if os.path.exists(os.path.join(self.src_dataset_path, cat, obj))]
        self.img_paths = [os.path.join(self.src_dataset_path, cat, obj)
                          for obj, cat in self.obj_cat_map]

        def files(sub, ext):
            return [sorted(glob.glob(os.path.join(p, sub, f"*.{ext}"))) for p in self.img_paths]
        self.image_split_paths = files("image_output", "png")
        self.depth_split_paths = files("depth_NPZ", "npz")
        self.normal_split_paths = files("normal_output", "png")
        self.seg_split_paths = files("segmentation", "png")

    def image(self, index, img_idx):
        return np.array(Image.open(self.image_split_paths[index][img_idx]).convert("RGB"))

    def depth(self, index, img_idx):
        z = np.load(self.depth_split_paths[index][img_idx])
        depth_data, (min_d, max_d) = z["img"], z["min_max"]
        depth_image = Image.fromarray(np.uint8(depth_data * 255.))
        depth_image = depth_image.resize((self.input_size, self.input_size))
        depth_data = 1 - np.array(depth_image) / 255.
        seg = Image.open(self.seg_split_paths[index][img_idx]).convert("L")
        seg = np.array(seg.resize((self.input_size, self.input_size))) / 255.
        depth_data[seg == 0.] = 10.
        depth_data[seg != 0.] = depth_data[seg != 0.] * (max_d - min_d) + min_d
        return depth_data, seg

    def normal(self, index, img_idx):
        n = Image.open(self.normal_split_paths[index][img_idx]).convert("RGB")
        return np.array(n.resize((self.input_size, self.input_size))) / 255.

    def sdf(self, index):
        obj, cat = self.obj_cat_map[index]
        with h5py.File(os.path.join(self.src_pt_path, cat, obj, "ori_sample.h5"), "r") as h5_f:
            assert {"pc_sdf_original", "pc_sdf_sample", "norm_params"} <= set(h5_f.keys())
            sample = h5_f["pc_sdf_sample"][:].astype(np.float32)
            return (sample[:, :3], sample[:, 3], h5_f["norm_params"][:],
                    h5_f["sdf_params"][:], h5_f["pc_sdf_sample"].dtype)

    def pointcloud(self, index):
        obj, cat = self.obj_cat_map[index]
        d = np.load(os.path.join(self.src_pt_path, cat, obj, "pointcloud.npz"), mmap_mode="r")
        return d["points"].astype(np.float32), d["normals"].astype(np.float32), d["points"].dtype

    def rotate_3dvc(self, index, img_idx, points):
        meta = np.loadtxt(os.path.join(self.img_paths[index], "metadata.txt"))
        hvc = np.loadtxt(os.path.join(self.img_paths[index], "hard_vc_metadata.txt"))
        points = apply_rotate(points, {"elev": hvc[1], "azim": hvc[0]})
        return apply_rotate(points, {"elev": meta[img_idx][1], "azim": meta[img_idx][0] - 180})


# --------------------------------------------------------------------------- tests
@pytest.fixture(scope="module")
def dataset(tmp_path_factory, worker_id):
    return dataset_with_failure(tmp_path_factory, worker_id)


@pytest.fixture(scope="module")
def demo(tmp_path_factory, worker_id):
    return demo_dataset(tmp_path_factory, worker_id)


def _export(dataset, dest):
    r = CliRunner().invoke(main, ["export", str(dataset), "--layout", "sdfnet-original",
                                  "--scene", "lrbg", "--out", str(dest), "--workers", "1"])
    assert r.exit_code == 0, r.output
    return r.output


def check_export(dataset, dest) -> int:
    """Every exported object read back through the original loader's logic equals ours;
    -> the number of objects checked."""
    ds = open_dataset(dataset)
    built = [u for u in ds.uids if ds.info(u).get("geometry") and
             "lrbg" in ds.info(u).get("renders", {})]
    split = json.loads((dest / "data_split.json").read_text())
    listed = {(c, o) for s in split.values() for c, objs in s.items() for o in objs}
    assert listed == {(ds.info(u)["category"], ds.info(u)["model_id"]) for u in built}
    size = ds.renders(built[0], "lrbg")["rgb"].shape[1]
    checked = 0
    for mode in ("train", "val", "test"):
        reader = OriginalReader(str(dest), mode, input_size=size)
        for index, (obj, cat) in enumerate(reader.obj_cat_map):
            uid = next(u for u in built if ds.info(u)["model_id"] == obj)
            assert ds.info(uid)["split"] == mode
            g = ds.geometry(uid)
            rend = ds.renders(uid, "lrbg")
            n = rend["rgb"].shape[0]
            assert len(reader.image_split_paths[index]) == n  # seq_len views, sorted by name
            for v in range(n):
                mask = rend["mask"][v]
                assert np.array_equal(reader.image(index, v), rend["rgb"][v])
                depth, seg = reader.depth(index, v)
                assert np.array_equal(seg != 0, mask)
                ours = rend["depth"][v].astype(np.float64) * DEPTH_SCALE
                lo, hi = ours[mask].min(), ours[mask].max()
                # The loader's np.uint8(img * 255) truncates: one step of (max - min) / 255.
                err = np.abs(depth[mask] - ours[mask])
                assert err.max() <= (hi - lo) / 255 * 1.0001 + 1e-6, err.max()
                assert err.mean() > 0  # it is quantized, not stored as floats
                assert np.all(depth[~mask] == 10.)
                nrm = reader.normal(index, v) * 2 - 1
                want = rend["normal"][v].astype(np.float64) * [1, -1, 1]
                assert np.abs(nrm[mask] - want[mask]).max() <= 1 / 255 + 1e-3
            pts, vals, norm_params, sdf_params, dtype = reader.sdf(index)
            assert dtype == np.float32
            assert np.array_equal(pts, g["sdf_points"])                       # exact
            assert np.allclose(vals - ORIGINAL_ISO, g["sdf_values"], atol=1e-6, rtol=0)
            assert np.allclose(norm_params, [*g["attrs"]["norm_center"], g["attrs"]["norm_scale"]])
            assert sdf_params.shape == (6,)
            cloud, normals, cdtype = reader.pointcloud(index)
            assert cdtype == np.float16  # generate_ptcld.py's dtype
            assert np.array_equal(cloud, g["surface_points"].astype(np.float16).astype(np.float32))
            assert np.abs(cloud - g["surface_points"]).max() < 5e-4
            assert np.abs(normals - g["surface_normals"]).max() < 1e-3
            # 3dvc: the loader's rotations of our points give our cameras' rotation (in the
            # original's frame: right, up, toward the camera), to the 0.01 degree of the file.
            p = g["surface_points"][:500].astype(np.float64)
            for v in range(n):
                got = reader.rotate_3dvc(index, v, p)
                want = p @ (np.diag([1., -1., -1.]) @ rend["world_to_camera"][v, :3, :3]).T
                assert np.abs(got - want).max() < 2e-3
            checked += 1
    return checked


@pytest.mark.slow
def test_export_leaves_out_failed_objects_and_reads_back(dataset, tmp_path):
    dest = tmp_path / "export"
    output = _export(dataset, dest)
    assert BROKEN_UID in output and "left out" in output
    excluded = json.loads((dest / "excluded.json").read_text())["excluded"]
    assert [(x["uid"], x["stage"]) for x in excluded] == [(BROKEN_UID, "geometry")]
    assert "no faces" in excluded[0]["cause"]
    assert not (dest / "renders" / "04379243" / "deadbeef").exists()
    assert not (dest / "sdf" / "04379243" / "deadbeef").exists()
    assert check_export(dataset, dest) == 2


@pytest.mark.slow
def test_export_of_the_demo_dataset_reads_back(demo, tmp_path):
    dest = tmp_path / "export"
    _export(demo, dest)
    assert json.loads((dest / "excluded.json").read_text())["excluded"] == []
    assert check_export(demo, dest) == 3


def test_angles_reproduce_2dof_and_3dof_cameras():
    """The written angles give back each camera under the loader's formulas: 2dvc exactly for
    2-DOF views, 3dvc for 3-DOF ones with a uniform random object rotation."""
    d = np.diag([1.0, -1.0, -1.0])
    cam = CameraConfig(resolution=32)
    for dof in (2, 3):
        for uid in ("a", "b", "c"):
            v = sample_views(0, uid, PoseConfig(dof=dof, views=6), cam)
            az, el, iaz, iel = original_angles(v.world_to_camera, v.object_rotation)
            assert np.all((az >= 0) & (az < 360))
            for i in range(6):
                want = d @ v.world_to_camera[i, :3, :3]
                assert np.allclose(rotation_3dvc(az[i], el[i], iaz, iel), want, atol=1e-9)
                got = apply_rotate(np.eye(3), {"elev": el[i], "azim": az[i]}).T
                if dof == 2:  # 2dvc reads metadata.txt alone
                    assert np.allclose(got, want, atol=1e-9)
                    assert abs(iel) < 1e-9 and abs(iaz % 360) < 1e-9
                else:
                    assert not np.allclose(got, want, atol=1e-3)


def test_export_rejects_an_unknown_render_set(tmp_path):
    from synthetic import SyntheticDataset
    dataset = SyntheticDataset(2, views=2, resolution=16).write(tmp_path / "ds")
    r = CliRunner().invoke(main, ["export", str(dataset), "--layout", "sdfnet-original",
                                  "--scene", "nope", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "no render set 'nope'" in r.output


# --------------------------------------------------------------------------- the folder
def _export_cli(dataset, dest, scene, *extra):
    return CliRunner().invoke(main, ["export", str(dataset), "--layout", "sdfnet-original",
                                     "--scene", scene, "--out", str(dest), "--workers", "1",
                                     *extra])


def _files(root):
    return {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()}


@pytest.mark.slow
def test_export_over_an_earlier_export_replaces_it_whole(dataset, tmp_path):
    """basic (all objects), then lrbg --subset test into the same folder: the folder then
    holds exactly what lrbg --subset test writes into an empty one (no basic image, the
    split of the test objects), plus the files a person put there."""
    dest, fresh = tmp_path / "export", tmp_path / "fresh"
    r = _export_cli(dataset, dest, "basic")
    assert r.exit_code == 0, r.output
    first = _files(dest)
    (dest / "notes.txt").write_text("mine")
    mine = dest / "renders" / "04379243" / "mine.txt"
    mine.write_text("mine too")
    r = _export_cli(dataset, dest, "lrbg", "--subset", "test")
    assert r.exit_code == 0, r.output
    assert "replacing the earlier export of 'basic'" in r.output
    r = _export_cli(dataset, fresh, "lrbg", "--subset", "test")
    assert r.exit_code == 0, r.output

    want = _files(fresh)
    assert _files(dest) == want | {"notes.txt", "renders/04379243/mine.txt"}
    assert len(first - want) > 0  # the first export wrote objects the second does not have
    for rel in want:  # the images and the text files are the second export's, byte for byte
        if rel.endswith((".png", ".txt", ".json")) and rel != "README.txt":
            assert (dest / rel).read_bytes() == (fresh / rel).read_bytes(), rel
    split = json.loads((dest / "data_split.json").read_text())
    assert split["train"] == {} and split["val"] == {} and split["test"]
    marker = json.loads((dest / "shapegen-export.json").read_text())
    assert (marker["scene"], marker["subset"], marker["complete"]) == ("lrbg", "test", True)
    assert (dest / "notes.txt").read_text() == "mine" and mine.read_text() == "mine too"


def _boxes(path, **kw):
    from synthetic import SyntheticDataset
    return SyntheticDataset(4, views=3, resolution=16, splits=("train", "test"), **kw
                            ).write(path)


def test_export_refuses_a_folder_that_is_not_an_export_of_the_dataset(tmp_path):
    ds = _boxes(tmp_path / "ds")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("keep me")
    r = _export_cli(ds, foreign, "basic")
    assert r.exit_code == 2
    lines = [line for line in r.output.splitlines() if line.strip()]
    assert len(lines) == 1 and str(foreign) in lines[0] and "not empty" in lines[0]
    assert _files(foreign) == {"thesis.tex"}  # nothing written, nothing deleted

    # the export of another dataset is refused too, and left as it was
    other = _boxes(tmp_path / "other", seed=1)
    theirs = tmp_path / "theirs"
    assert _export_cli(other, theirs, "basic").exit_code == 0
    before = {rel: (theirs / rel).read_bytes() for rel in _files(theirs)}
    r = _export_cli(ds, theirs, "basic")
    assert r.exit_code == 2
    assert str(theirs) in r.output and str(other.resolve()) in r.output
    assert {rel: (theirs / rel).read_bytes() for rel in _files(theirs)} == before

    # a file where the folder should be
    (tmp_path / "a_file").write_text("")
    r = _export_cli(ds, tmp_path / "a_file", "basic")
    assert r.exit_code == 2 and str(tmp_path / "a_file") in r.output


def test_export_replaces_an_unfinished_export_and_only_its_files(tmp_path):
    """An export stopped half way (its marker lists every object it chose, complete false)
    is replaced whole; files that are not the export's stay, even inside its folders."""
    ds = _boxes(tmp_path / "ds")
    dest = tmp_path / "export"
    assert _export_cli(ds, dest, "basic").exit_code == 0
    marker = json.loads((dest / "shapegen-export.json").read_text())
    marker["complete"] = False
    (dest / "shapegen-export.json").write_text(json.dumps(marker))
    extra = dest / "renders" / "03001627" / "box000" / "image_output" / "Image0007.png"
    extra.write_bytes(b"a view a later export would not write")  # the export's name: stale
    own = dest / "renders" / "03001627" / "box000" / "image_output" / "thumb.png"
    own.write_bytes(b"not the export's")
    assert _export_cli(ds, dest, "basic", "--subset", "test").exit_code == 0
    assert not extra.exists() and own.exists()
    split = json.loads((dest / "data_split.json").read_text())
    exported = {o for objs in split["test"].values() for o in objs}
    assert exported == {"box001", "box003"}
    assert {p.name for p in (dest / "renders" / "03001627").iterdir()} == exported | {"box000"}
    assert _files(dest / "renders" / "03001627" / "box000") == {"image_output/thumb.png"}
    assert not (dest / "sdf" / "03001627" / "box000").exists()


def _config_of(readme: str) -> dict:
    """Run README.txt's config.py lines as the original's config.py would, appended."""
    path, data_setting, training = {}, {}, {}
    code = [line for line in readme.splitlines()
            if line.startswith(("path[", "data_setting[", "training["))]
    exec("\n".join(code), {}, {"path": path, "data_setting": data_setting,
                               "training": training})
    return {"path": path, "data_setting": data_setting, "training": training}


@pytest.mark.parametrize("dof, coords", [(2, "2dvc"), (3, "3dvc")])
def test_readme_gives_the_config_values_the_original_needs(tmp_path, dof, coords):
    ds = _boxes(tmp_path / "ds", dof=dof)
    dest = tmp_path / "export"
    assert _export_cli(ds, dest, "basic").exit_code == 0
    readme = (dest / "README.txt").read_text()
    cfg = _config_of(readme)
    root = dest.resolve()
    # the keys the original's SDFNet/config.py and dataloader.py read
    assert cfg["path"] == {
        "src_dataset_path": str(root / "renders"), "input_image_path": "image_output",
        "input_depth_path": "depth_NPZ", "input_normal_path": "normal_output",
        "input_seg_path": "segmentation", "src_pt_path": str(root / "sdf"),
        "data_split_json_path": str(root / "data_split.json"),
        "src_mesh_path": str(root / "sdf")}
    assert cfg["data_setting"] == {"input_size": 224, "img_extension": "png",
                                   "random_view": True, "seq_len": 3}
    assert cfg["training"] == {"coord_system": coords}
    assert "NOT these renders' size" in readme and "16 x 16 px" in readme
    assert f"{dof}-DOF views" in readme
    # each path it names is there, and the loader's split file lists the objects exported
    for key in ("src_dataset_path", "src_pt_path", "data_split_json_path"):
        assert os.path.exists(cfg["path"][key])
    split = json.loads((dest / "data_split.json").read_text())
    assert sum(len(v) for s in split.values() for v in s.values()) == 4
