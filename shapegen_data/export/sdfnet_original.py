"""`shapegen export OUT --layout sdfnet-original --scene NAME --out DIR`: one render set and
the geometry in the on-disk layout the original SDFNet code (rehg-lab/3DShapeGen) reads.

Written from what the original's code reads and writes (``SDFNet/dataloader.py``,
``SDFNet/utils.py:get_sdf_h5``, ``SDFNet/config.py``, ``Rendering/utils/convert_exr.py``,
``SDFNet/gt_gen/create_sdf.py``, ``generate_ptcld.py``, the File Output nodes of
``empty_scene.blend`` and the ``normals_material`` of ``materials.blend``)::

    DIR/renders/<category>/<model_id>/            config.py: src_dataset_path = DIR/renders
        image_output/Image0000.png ...            RGBA, 8 bit: our RGB (background composited
                                                  in), alpha 255
        depth_NPZ/Image0000.npz                   img (H, W) float32: 1 - (z - min)/(max - min)
                                                  on the object, 0 off it; min_max (2,)
                                                  float32: [min, max] of z on the object
        normal_output/Image0000.png               RGBA, 8 bit: (n' + 1) / 2 * 255 with n' the
                                                  camera-frame normal as (right, up, forward);
                                                  0 and alpha 0 off the object
        segmentation/Image0000.png                RGBA, 8 bit: 255 on the object, 0 off it
                                                  (RGB), alpha 255
        metadata.txt                              '# azim      elev', one row per view, %-10.2f
        hard_vc_metadata.txt, 3DOF_vc_metadata.txt  '# init azim    init elev', one row
    DIR/sdf/<category>/<model_id>/                config.py: src_pt_path = DIR/sdf
        ori_sample.h5                             pc_sdf_sample (N, 4) float32 [x, y, z, sdf
                                                  + 0.003]; pc_sdf_original (1, 3) float32
                                                  zeros; norm_params (4,) float64 [centre,
                                                  scale]; sdf_params (6,) float32 the cube
        pointcloud.npz                            points, normals (M, 3) float16
    DIR/data_split.json                           {"train"|"val"|"test": {category: [ids]}}
    DIR/excluded.json                             objects left out, with stage and cause
    DIR/README.txt                                the config.py values for this export
    DIR/shapegen-export.json                      the marker: dataset, render set, subset,
                                                  and the objects whose files it wrote
                                                  ("<category>/<model_id>")

DIR must be empty (or absent), or hold an earlier export of the same dataset (by its
marker), which the export then replaces whole: it first deletes the files that export wrote
(the marker lists its objects; their file names are fixed) and the folders left empty, and
keeps anything else found there. Any other folder is refused (InputError: exit 2).

Conventions, each the original's:
- depth is the original scene's z: ours times 0.8 (the original scales the object to longest
  side 0.8 where ours has 1); the 8-bit truncation the dataloader applies to ``img`` is its
  own, the file holds float32.
- SDF values: the original samples the distance field of the source mesh, whose iso-surface
  at 0.003 is its watertight mesh; ours are distances to our watertight mesh, so the file
  holds ours + 0.003 and the original's ``iso=0.003`` marks our surface.
- view angles: ``utils.apply_rotate`` turns points by R_x(elev) @ R_y(180 + azim) ('2dvc') or,
  with ``hard_vc_metadata.txt``, by R_x(elev) R_y(azim) R_x(init elev) R_y(180 + init azim)
  ('3dvc') into a frame (right, up, toward the camera). The angles written make both equal
  our ``world_to_camera`` rotation in that frame (3dvc exactly for any object rotation, by a
  Y-X-Y decomposition; 2dvc exactly for 2-DOF data), to the 0.01 degree of the format.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from PIL import Image
from tqdm import tqdm

from ..errors import InputError, ShapegenError
from ..shards import open_dataset, require_dataset
from ..shards.plain import write_plain_h5

LAYOUT = "sdfnet-original"
#: The original scales the object to longest side 0.8 (max |coordinate| 0.4) in its scene.
DEPTH_SCALE = 0.8
#: The original's iso value: its watertight mesh is the 0.003 level set of its distance field.
ORIGINAL_ISO = 0.003
#: The cube of the original's distance-field grid (create_sdf.py: expand rate 1.2).
SDF_PARAMS = np.array([-0.6, -0.6, -0.6, 0.6, 0.6, 0.6], np.float32)
#: Folder names of config.py (input_image_path, input_depth_path, input_normal_path,
#: input_seg_path) and the File Output nodes' file names (slot 'Image', frame number).
IMAGE_DIR, DEPTH_DIR, NORMAL_DIR, SEG_DIR = ("image_output", "depth_NPZ", "normal_output",
                                             "segmentation")
#: cv (x right, y down, z forward) -> the original's (right, up, toward the camera).
CV_TO_ORIGINAL = np.diag([1.0, -1.0, -1.0])
#: The marker of an export folder, and the files an export writes at its top.
MARKER = "shapegen-export.json"
TOP_FILES = ("data_split.json", "excluded.json", "README.txt")
#: The files an export writes in each object's folders (views: frame_name's pattern).
VIEW_FILE = re.compile(r"Image\d{4,}\.(png|npz)")
METADATA_FILES = ("metadata.txt", "hard_vc_metadata.txt", "3DOF_vc_metadata.txt")
SDF_FILES = ("ori_sample.h5", "pointcloud.npz")
#: The network input side of the original's config.py (data_setting['input_size']).
ORIGINAL_INPUT_SIZE = 224


class ExportError(ShapegenError):
    """An object could not be written in the requested layout."""


def frame_name(v: int) -> str:
    """File stem of view ``v``: Blender's File Output node, slot 'Image', frame v."""
    return f"Image{v:04d}"


# --------------------------------------------------------------------------- angles
def _rx(deg: float) -> np.ndarray:
    t = math.radians(deg)
    c, s = math.cos(t), math.sin(t)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(deg: float) -> np.ndarray:
    t = math.radians(deg)
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _yxy(r: np.ndarray) -> tuple[float, float, float]:
    """(beta, theta, gamma) degrees with r = R_y(beta) R_x(theta) R_y(gamma), theta in
    [0, 180]; beta = 0 where theta is 0 or 180 (gimbal lock)."""
    theta = math.degrees(math.acos(float(np.clip(r[1, 1], -1.0, 1.0))))
    if math.sin(math.radians(theta)) > 1e-6:
        beta = math.degrees(math.atan2(r[0, 1], r[2, 1]))
        gamma = math.degrees(math.atan2(r[1, 0], -r[1, 2]))
    else:
        beta = 0.0
        gamma = math.degrees(math.atan2(r[0, 2], r[0, 0]))
    return beta, theta, gamma


def original_angles(world_to_camera: np.ndarray, object_rotation: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Our poses -> the original's metadata: (azim (V,), elev (V,), init azim, init elev),
    degrees, azimuths in [0, 360). world_to_camera (V, 4, 4), object_rotation (3, 3).

    With T_v = CV_TO_ORIGINAL @ world_to_camera[v][:3, :3] = N_v @ R_obj and N_v a 2-DOF turn
    R_x(e_v) R_y(phi_v) (no roll: our camera's up is the projection of +y), write
    R_y(180) R_obj = R_y(beta) R_x(he) R_y(gamma); then
    R_x(e_v) R_y(phi_v - 180 + beta) R_x(he) R_y(180 + gamma - 180) = T_v (3dvc), and for
    R_obj = I: beta = he = 0, gamma = 180, so R_x(e_v) R_y(180 + phi_v - 180) = T_v (2dvc).
    Raises ExportError when a view has roll (not a 2-DOF turn)."""
    w2c = np.asarray(world_to_camera, np.float64)
    r_obj = np.asarray(object_rotation, np.float64)
    beta, he, gamma = _yxy(_ry(180.0) @ r_obj)
    az, el = [], []
    for v in range(len(w2c)):
        n = CV_TO_ORIGINAL @ w2c[v, :3, :3] @ r_obj.T
        if abs(n[0, 1]) > 1e-4:
            raise ExportError(f"view {v}: the camera rolls ({n[0, 1]:.2g}); the original's "
                              f"azimuth/elevation cannot express it")
        e = math.degrees(math.atan2(n[2, 1], n[1, 1]))
        phi = math.degrees(math.atan2(n[0, 2], n[0, 0]))
        az.append((phi - 180.0 + beta) % 360.0)
        el.append(e)
    return np.asarray(az), np.asarray(el), (gamma - 180.0) % 360.0, he


def rotation_3dvc(azim: float, elev: float, init_azim: float, init_elev: float) -> np.ndarray:
    """The (3, 3) rotation the original's 3dvc loader applies (utils.apply_rotate twice)."""
    return _rx(elev) @ _ry(azim) @ _rx(init_elev) @ _ry(180.0 + init_azim)


# --------------------------------------------------------------------------- images
def encode_depth(depth: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Our (H, W) planar depth -> the npz's (img (H, W) float32, min_max (2,) float32): the
    original's z (ours x DEPTH_SCALE), 1 at the nearest object pixel, 0 at the farthest and
    off the object (convert_exr.py)."""
    z = depth.astype(np.float64) * DEPTH_SCALE
    img = np.zeros(depth.shape, np.float32)
    if not mask.any():
        return img, np.zeros(2, np.float32)
    lo, hi = np.float32(z[mask].min()), np.float32(z[mask].max())
    span = max(float(hi) - float(lo), 1e-12)
    img[mask] = (1.0 - (z[mask] - float(lo)) / span).astype(np.float32)
    return img, np.array([lo, hi], np.float32)


def encode_normals(normal: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Our (H, W, 3) camera-frame normals -> (H, W, 4) uint8 RGBA as the original's
    normals_material writes them: object-space normal to camera space, mapped (x, y, -z) in
    Blender's camera frame, i.e. (right, up, forward), then (n + 1) / 2, display 'None'."""
    n = normal.astype(np.float64) * np.array([1.0, -1.0, 1.0])
    rgb = np.round((np.clip(n, -1, 1) + 1.0) * 0.5 * 255.0).astype(np.uint8)
    out = np.zeros(mask.shape + (4,), np.uint8)
    out[mask, :3] = rgb[mask]
    out[mask, 3] = 255
    return out


def _rgba(rgb: np.ndarray) -> np.ndarray:
    return np.concatenate([rgb, np.full(rgb.shape[:2] + (1,), 255, np.uint8)], axis=2)


def encode_segmentation(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool -> (H, W, 4) uint8: the alpha pass written as a PNG (grey 255 on the
    object), opaque."""
    g = np.where(mask, 255, 0).astype(np.uint8)
    return _rgba(np.repeat(g[..., None], 3, axis=2))


# --------------------------------------------------------------------------- one object
@dataclass(frozen=True)
class ExportPaths:
    renders: Path
    sdf: Path


def _save_png(path: Path, rgba: np.ndarray) -> None:
    Image.fromarray(rgba, "RGBA").save(path, compress_level=1)


def _metadata(path: Path, rows: np.ndarray, header: str) -> None:
    np.savetxt(path, rows, fmt="%-10.2f", newline="\n", header=header)


def export_object(ds, uid: str, scene: str, paths: ExportPaths) -> dict:
    """Write one object's render and geometry files; -> {category, model_id, split}."""
    info = ds.info(uid)
    cat = str(info.get("category") or "unknown")
    mid = str(info.get("model_id") or uid)
    rdir = paths.renders / cat / mid
    sdir = paths.sdf / cat / mid
    for d in (rdir / IMAGE_DIR, rdir / DEPTH_DIR, rdir / NORMAL_DIR, rdir / SEG_DIR, sdir):
        d.mkdir(parents=True, exist_ok=True)

    g = ds.geometry(uid, ("sdf_points", "sdf_values", "surface_points", "surface_normals"))
    attrs = g["attrs"]
    sample = np.concatenate([g["sdf_points"].astype(np.float32),
                             (g["sdf_values"].astype(np.float64) + ORIGINAL_ISO)
                             .astype(np.float32)[:, None]], axis=1)
    centre = np.asarray(attrs.get("norm_center", info.get("norm_center")), np.float64)
    scale = float(attrs.get("norm_scale", info.get("norm_scale")))
    write_plain_h5(sdir / "ori_sample.h5", {
        "pc_sdf_original": np.zeros((1, 3), np.float32),
        "pc_sdf_sample": sample,
        "norm_params": np.concatenate([centre, [scale]]).astype(np.float64),
        "sdf_params": SDF_PARAMS})
    np.savez_compressed(sdir / "pointcloud.npz",
                        points=g["surface_points"].astype(np.float16),
                        normals=g["surface_normals"].astype(np.float16))

    r = ds.renders(uid, scene)
    n = int(r["rgb"].shape[0])
    az, el, init_az, init_el = original_angles(r["world_to_camera"], r["object_rotation"])
    for v in range(n):
        stem = frame_name(v)
        mask = np.asarray(r["mask"][v], bool)
        _save_png(rdir / IMAGE_DIR / f"{stem}.png", _rgba(r["rgb"][v]))
        _save_png(rdir / NORMAL_DIR / f"{stem}.png", encode_normals(r["normal"][v], mask))
        _save_png(rdir / SEG_DIR / f"{stem}.png", encode_segmentation(mask))
        img, min_max = encode_depth(r["depth"][v], mask)
        np.savez_compressed(rdir / DEPTH_DIR / f"{stem}.npz", min_max=min_max, img=img)
    _metadata(rdir / "metadata.txt", np.column_stack([az, el]), "azim      elev")
    for name in ("hard_vc_metadata.txt", "3DOF_vc_metadata.txt"):  # loader's, renderer's
        _metadata(rdir / name, np.array([[init_az], [init_el]]).T, "init azim    init elev")
    turned = not np.allclose(np.asarray(r["object_rotation"], np.float64), np.eye(3),
                             atol=1e-6)
    return {"category": cat, "model_id": mid, "split": info.get("split"), "views": n,
            "size": [int(x) for x in r["rgb"].shape[1:3]], "turned": bool(turned)}


# --------------------------------------------------------------------------- the folder
def _plain_name(name, marker: Path) -> str:
    """A category or model id from a marker, checked to be one path component (the marker
    is a file a person can edit; nothing outside its folder may be deleted)."""
    name = str(name)
    if name in ("", ".", "..") or "/" in name or os.sep in name or "\0" in name:
        raise InputError(f"{marker}: {name!r} is not a folder name; delete the folder by "
                         f"hand or export elsewhere")
    return name


def earlier_export(dest: Path, dataset: Path) -> dict | None:
    """The marker of the earlier export of ``dataset`` in ``dest``; None when ``dest`` is
    absent or empty. Raises InputError naming ``dest`` for a file, a non-empty folder
    without a marker, or the export of another dataset or layout."""
    if not dest.exists():
        return None
    if not dest.is_dir():
        raise InputError(f"{dest}: not a folder; export into an empty folder")
    if not any(dest.iterdir()):
        return None
    marker = dest / MARKER
    if not marker.is_file():
        raise InputError(f"{dest}: folder is not empty and holds no shapegen export (no "
                         f"{MARKER}); export into an empty folder, or into the folder of "
                         f"an earlier export of {dataset}")
    try:
        m = json.loads(marker.read_text())
        if not isinstance(m, dict):
            raise ValueError("not a JSON object")
    except (OSError, ValueError) as e:
        raise InputError(f"{marker}: unreadable export marker ({e})") from e
    if m.get("layout") != LAYOUT or m.get("dataset") != str(dataset.resolve()):
        raise InputError(f"{dest}: holds an export of {m.get('dataset')} (layout "
                         f"{m.get('layout')}, render set '{m.get('scene')}'), not of "
                         f"{dataset.resolve()}; export into an empty folder")
    objects = []
    for entry in m.get("objects", []):
        cat, _, mid = str(entry).partition("/")
        objects.append((_plain_name(cat, marker), _plain_name(mid, marker)))
    m["objects"] = objects
    return m


def _remove_object_files(paths: "ExportPaths", cat: str, mid: str) -> None:
    """Delete the files export_object writes for (cat, mid), then its folders if empty."""
    rdir, sdir = paths.renders / cat / mid, paths.sdf / cat / mid
    for sub in (IMAGE_DIR, DEPTH_DIR, NORMAL_DIR, SEG_DIR):
        d = rdir / sub
        if d.is_dir():
            for f in d.iterdir():
                if VIEW_FILE.fullmatch(f.name) and f.is_file():
                    f.unlink()
    for f in [rdir / n for n in METADATA_FILES] + [sdir / n for n in SDF_FILES]:
        f.unlink(missing_ok=True)
    for d in [rdir / sub for sub in (IMAGE_DIR, DEPTH_DIR, NORMAL_DIR, SEG_DIR)] + [
            rdir, rdir.parent, sdir, sdir.parent]:
        _rmdir_if_empty(d)


def _rmdir_if_empty(d: Path) -> None:
    try:
        d.rmdir()
    except OSError:  # absent, or holds files this export did not write: kept
        pass


def remove_earlier_export(dest: Path, marker: dict) -> None:
    """Delete what the export recorded in ``marker`` wrote in ``dest`` (nothing else)."""
    paths = ExportPaths(dest / "renders", dest / "sdf")
    for cat, mid in marker["objects"]:
        _remove_object_files(paths, cat, mid)
    for name in TOP_FILES:
        (dest / name).unlink(missing_ok=True)
    _rmdir_if_empty(paths.renders)
    _rmdir_if_empty(paths.sdf)


def _write_marker(dest: Path, out: Path, ds, scene: str, subset: str, objects, complete: bool
                  ) -> None:
    """The marker, written whole under a temporary name: before any object (incomplete, all
    the objects chosen, so an interrupted export is replaced whole too) and at the end."""
    m = {"layout": LAYOUT, "dataset": str(out.resolve()),
         "config_hash": ds.meta.get("config_hash"), "scene": scene, "subset": subset,
         "complete": complete, "objects": sorted(f"{c}/{o}" for c, o in objects)}
    tmp = dest / f".{MARKER}.tmp"
    tmp.write_text(json.dumps(m, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, dest / MARKER)


# --------------------------------------------------------------------------- workers
_WORKER: dict = {}


def _init_worker(out: str, scene: str, renders: str, sdf: str) -> None:
    _WORKER.update(ds=open_dataset(out), scene=scene,
                   paths=ExportPaths(Path(renders), Path(sdf)))


def export_object_or_error(ds, uid: str, scene: str, paths: ExportPaths
                           ) -> tuple[str, dict | None, str]:
    """Export one object (``export_object``) -> (uid, its metadata, "") or, when it cannot
    be written, (uid, None, the error) so the others go on."""
    try:
        return uid, export_object(ds, uid, scene, paths), ""
    except Exception as e:  # noqa: BLE001 - listed; the others go on
        return uid, None, f"{type(e).__name__}: {e}"


def _export_in_worker(uid: str) -> tuple[str, dict | None, str]:
    return export_object_or_error(_WORKER["ds"], uid, _WORKER["scene"], _WORKER["paths"])


def export_sdfnet_original(out: str | Path, dest: str | Path, scene: str, *,
                           subset: str = "all", workers: int = 0, progress: bool | None = None,
                           echo: Callable[[str], None] = print) -> int:
    """Export render set ``scene`` and the geometry of dataset ``out`` to ``dest`` in the
    original layout; objects whose geometry or render failed are left out and listed in
    ``dest/excluded.json``. ``dest``: absent, empty, or an earlier export of ``out``, which
    is replaced whole (module docstring); anything else is an InputError naming it.
    -> exit status (1 if an object that was built could not be written)."""
    out, dest = Path(out), Path(dest)
    require_dataset(out)
    ds = open_dataset(out)
    if scene not in ds.scenes:
        raise InputError(f"{out}: no render set '{scene}' (have: {', '.join(ds.scenes) or 'none'})")
    fails = ds.failures()
    chosen, excluded = [], []
    for uid in sorted(ds.objects):
        o = ds.objects[uid]
        if subset != "all" and o.get("split") != subset:
            continue
        missing = [st for st, ok in (("geometry", o.get("geometry")),
                                     (f"render:{scene}", o.get("renders", {}).get(scene)))
                   if not ok]
        if missing:
            causes = {st: f.get("error", "") for st, f in fails.get(uid, {}).items()}
            excluded.append({"uid": uid, "category": o.get("category"),
                             "model_id": o.get("model_id", uid), "split": o.get("split"),
                             "missing": missing,
                             "stage": missing[0],
                             "cause": "; ".join(f"{s}: {c}" for s, c in causes.items())
                                      or "not built"})
        else:
            chosen.append(uid)
    earlier = earlier_export(dest, out)
    if earlier is not None:
        remove_earlier_export(dest, earlier)
    dest.mkdir(parents=True, exist_ok=True)
    paths = ExportPaths(dest / "renders", dest / "sdf")

    def key(uid):
        o = ds.objects[uid]
        return str(o.get("category") or "unknown"), str(o.get("model_id") or uid)

    _write_marker(dest, out, ds, scene, subset, [key(u) for u in chosen], complete=False)
    n_workers = workers or min(os.cpu_count() or 1, 8)
    done: dict[str, dict] = {}
    bar = tqdm(total=len(chosen), desc=f"export {scene}", unit="obj", dynamic_ncols=True,
               disable=None if progress is None else not progress)
    results = []
    if n_workers <= 1 or len(chosen) <= 1:
        for uid in chosen:
            results.append(export_object_or_error(ds, uid, scene, paths))
            bar.update(1)
    else:
        with mp.get_context("spawn").Pool(n_workers, initializer=_init_worker,
                                          initargs=(str(out), scene, str(paths.renders),
                                                    str(paths.sdf))) as pool:
            for res in pool.imap_unordered(_export_in_worker, chosen, chunksize=4):
                results.append(res)
                bar.update(1)
    bar.close()
    ds.close()
    errors = []
    for uid, meta, err in results:
        if meta is None:
            errors.append({"uid": uid, "error": err})
            _remove_object_files(paths, *key(uid))
        else:
            done[uid] = meta
    split: dict[str, dict[str, list[str]]] = {"train": {}, "val": {}, "test": {}}
    for uid in sorted(done):
        m = done[uid]
        split.setdefault(m["split"] or "train", {}).setdefault(m["category"], []).append(
            m["model_id"])
    for part in split.values():
        for ids in part.values():
            ids.sort()
    (dest / "data_split.json").write_text(json.dumps(split, indent=1, sort_keys=True) + "\n")
    (dest / "excluded.json").write_text(json.dumps(
        {"excluded": excluded, "errors": errors}, indent=1, sort_keys=True) + "\n")
    (dest / "README.txt").write_text(_readme(dest, out, scene, subset, list(done.values())))
    _write_marker(dest, out, ds, scene, subset, [key(u) for u in done], complete=True)
    for x in excluded[:20]:
        echo(f"export: left out {x['uid']} ({x['stage']}: {x['cause']})")
    for x in errors:
        echo(f"export: could not write {x['uid']}: {x['error']}")
    replaced = f" (replacing the earlier export of '{earlier['scene']}')" if earlier else ""
    echo(f"export: {len(done)} objects of render set '{scene}' in layout {LAYOUT} -> {dest}"
         + replaced
         + (f"; {len(excluded)} left out (failed in the build, listed in "
            f"{dest / 'excluded.json'})" if excluded else "")
         + (f"; {len(errors)} could not be written" if errors else ""))
    return 1 if errors else 0


def coord_system(objects: list[dict]) -> str:
    """training['coord_system'] of the original for these exported objects: '3dvc' when any
    object is turned before its views (3-DOF data: the turn is in hard_vc_metadata.txt,
    which only '3dvc' reads), else '2dvc' (2-DOF data: metadata.txt alone)."""
    return "3dvc" if any(m["turned"] for m in objects) else "2dvc"


def _single_or_list(values: list):
    """The one value of ``values`` when there is one (README's ``seq_len = 25``), else the
    list (``seq_len = [3, 25]``, which the README flags)."""
    return values[0] if len(values) == 1 else values


def _readme(dest: Path, out: Path, scene: str, subset: str, objects: list[dict]) -> str:
    """README.txt: what was exported and the config.py lines the original needs for it
    (Python that appends to the original's dicts: path, data_setting, training)."""
    views = sorted({m["views"] for m in objects})
    sizes = sorted({tuple(m["size"]) for m in objects})
    cs = coord_system(objects)
    dof = "3-DOF" if cs == "3dvc" else "2-DOF"
    root = dest.resolve()
    size_text = (" and ".join(f"{h} x {w}" for h, w in sizes) + " px") if sizes else "no"
    if cs == "3dvc":
        cs_note = ("3-DOF views: each object is turned before its views, and only '3dvc'\n"
                   "#   reads that turn (hard_vc_metadata.txt); '2dvc' would train on wrong "
                   "frames\n#   without any error.")
    else:
        cs_note = ("2-DOF views: no object turn, so metadata.txt alone gives each camera\n"
                   "#   ('3dvc' reads angles of 0 from hard_vc_metadata.txt and gives the "
                   "same frames).")
    if sizes == [(ORIGINAL_INPUT_SIZE, ORIGINAL_INPUT_SIZE)]:
        size_note = "the network's input side, the original's, and these renders' size too."
    else:
        size_note = (f"the network's input side, the original's: NOT these renders' size;"
                     f" its loader\n#   resizes the {size_text} renders to it (the paper "
                     f"trained on 224 px from 256 px\n#   renders). Set it to the render "
                     f"size to feed every pixel as rendered.")
    seq = _single_or_list(views) if views else 0
    seq_note = ("views per object" if len(views) <= 1 else
                "views per object DIFFER here; the original reads one seq_len for all")
    return f"""Export of {out.resolve()} (render set '{scene}', subset {subset})
in the layout of the original SDFNet code (rehg-lab/3DShapeGen), written by
`shapegen export --layout {LAYOUT}`: {len(objects)} objects, {seq} views each,
{size_text} renders, {dof} views.

{MARKER} marks this folder as that export: exporting the same dataset into it again
replaces every file this export wrote and keeps anything else; a folder that is not empty
and holds no such export is refused.

Append to SDFNet/config.py (its dicts path, data_setting and training keep their other keys):

path['src_dataset_path'] = '{root / 'renders'}'
path['input_image_path'] = '{IMAGE_DIR}'  # or None for depth + normals input
path['input_depth_path'] = '{DEPTH_DIR}'
path['input_normal_path'] = '{NORMAL_DIR}'
path['input_seg_path'] = '{SEG_DIR}'
path['src_pt_path'] = '{root / 'sdf'}'
path['data_split_json_path'] = '{root / 'data_split.json'}'
path['src_mesh_path'] = '{root / 'sdf'}'  # read by no code of the original; as it set it
data_setting['input_size'] = {ORIGINAL_INPUT_SIZE}
# {size_note}
data_setting['img_extension'] = 'png'
data_setting['random_view'] = True
data_setting['seq_len'] = {seq}  # {seq_note}
training['coord_system'] = '{cs}'
# {cs_note}

Units and conventions: depth is in the original scene's units (ours x {DEPTH_SCALE}: the
original scales objects to longest side 0.8); SDF values are ours + {ORIGINAL_ISO} (the
original's iso value marks our watertight surface); points are in the normalized object frame
(bounding-box centre at the origin, longest side 1), as the original's. metadata.txt and
hard_vc_metadata.txt hold the angles for which the original's utils.apply_rotate reproduces
our cameras. excluded.json lists the objects left out (failed in the build).
"""


__all__ = ["export_sdfnet_original", "export_object", "original_angles", "rotation_3dvc",
           "encode_depth", "encode_normals", "encode_segmentation", "frame_name",
           "DEPTH_SCALE", "ORIGINAL_ISO", "LAYOUT", "MARKER", "ExportError", "coord_system",
           "earlier_export", "remove_earlier_export"]
