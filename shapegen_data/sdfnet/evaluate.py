"""Evaluation of a trained SDFNet (or OccNet VC) run on a dataset (``shapegen eval``).

For each object of the subset: one view drawn from (seed, uid); the network's values on a
``resolution``^3 grid over the box of side 1.1 centred on the origin, in the run's frame
(``oc``: the object frame, ``2dof``/``3dof``: turned by the view's rotation); marching cubes
at the surface level (SDF 0 on the stored values, which is the original's 0.003 level) or
the probability 0.2 (occupancy); the mesh scored with the
metrics of :mod:`shapegen_data.eval` against the ground-truth surface points and normals
taken into the same frame, and IoU from the network's occupancy at the ground-truth IoU
points. Per-object results, means overall, per category, and for seen/unseen classes.
"""

from __future__ import annotations

import math
import warnings
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import InputError
from ..eval import EmptyPredictionWarning, score_against_object
from ..seeding import rng_for
from ..splits import SHAPENET_SEEN_13
from .checkpoint import checkpoint_path, load_checkpoint
from .data import ViewDataset, num_views, object_table, open_reader, select_uids
from .frames import to_frame
from .losses import ISO, OCC_THRESHOLD
from .models import SDFNet, SketchEstimator
from .train import SketchFromEstimate, TrainConfig, build_model, resolve_device

#: Side of the cube the SDF is predicted in (the normalized object spans at most 1).
BOX = 1.1


@dataclass
class LoadedRun:
    """A trained run ready to predict: the network, the ``est`` adapter, the run's config."""

    model: SDFNet
    adapter: SketchFromEstimate | None
    config: TrainConfig
    device: torch.device
    step: int

    @property
    def level(self) -> float:
        """Where the surface is: SDF ISO (the watertight surface), or occupancy probability 0.2."""
        return ISO if self.config.rep == "sdf" else OCC_THRESHOLD


def load_run(run: str | Path, device: str = "auto") -> LoadedRun:
    """The SDFNet of a run directory (or checkpoint file), in eval mode on ``device``."""
    ckpt = load_checkpoint(run)
    fields = TrainConfig.__dataclass_fields__
    cfg = TrainConfig(**{k: v for k, v in ckpt["config"].items() if k in fields})
    if cfg.task != "sdfnet":
        raise InputError(f"{checkpoint_path(run)}: an estimator run; eval needs an SDFNet run")
    dev = resolve_device(device)
    model = build_model(cfg)
    model.load_state_dict(ckpt["model"])
    model.to(dev).eval()
    adapter = None
    if cfg.input_kind == "est":
        if ckpt.get("estimator") is None:
            raise InputError(f"{checkpoint_path(run)}: input est but no estimator weights")
        est = SketchEstimator()
        est.load_state_dict(ckpt["estimator"])
        adapter = SketchFromEstimate(est).to(dev)
    return LoadedRun(model, adapter, cfg, dev, int(ckpt["step"]))


def grid_points(resolution: int, box: float = BOX) -> tuple[np.ndarray, np.ndarray]:
    """Axis samples (R,) and the grid's points (R^3, 3) float32, x slowest (volume[i, j, k]
    sits at (axis[i], axis[j], axis[k]))."""
    axis = np.linspace(-box / 2, box / 2, resolution, dtype=np.float32)
    x, y, z = np.meshgrid(axis, axis, axis, indexing="ij")
    return axis, np.stack([x, y, z], -1).reshape(-1, 3)


@torch.no_grad()
def predict_values(loaded: LoadedRun, inputs: torch.Tensor, mask: torch.Tensor | None,
                   points: np.ndarray, chunk: int = 65536) -> np.ndarray:
    """Network values (N,) float32 at (N, 3) points in the run's frame for one input image
    (1, C, S, S): SDF, or occupancy probability for ``rep="occ"``."""
    dev = loaded.device
    x = inputs.to(dev)
    if loaded.adapter is not None:
        x = loaded.adapter(x, mask.to(dev))
    code = loaded.model.encoder(x)
    out = []
    for i in range(0, len(points), chunk):
        p = torch.from_numpy(np.ascontiguousarray(points[i:i + chunk])).to(dev)[None]
        v = loaded.model.decoder(p, code)[0].float()
        if loaded.config.rep == "occ":
            v = torch.sigmoid(v)
        out.append(v.cpu().numpy())
    return np.concatenate(out) if out else np.zeros(0, np.float32)


def extract_mesh(volume: np.ndarray, axis: np.ndarray, level: float, inside_low: bool
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes of a (R, R, R) volume sampled at ``axis`` per dimension at ``level`` ->
    vertices (V, 3) float32 and faces (F, 3) int32, wound outward (empty when the level is
    not crossed). ``inside_low``: True for SDF (inside below the level), False for occupancy.
    The volume is padded with outside values so surfaces reaching the box still close."""
    from skimage.measure import marching_cubes
    fill = np.float32(level + 1.0) if inside_low else np.float32(level - 1.0)
    vol = np.pad(volume.astype(np.float32), 1, constant_values=fill)
    if not (vol.min() < level < vol.max()):
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32)
    step = float(axis[1] - axis[0])
    verts, faces, _, _ = marching_cubes(vol, level=level, spacing=(step, step, step),
                                        gradient_direction="descent" if inside_low
                                        else "ascent")
    verts = verts + (axis[0] - step)
    return verts.astype(np.float32), faces.astype(np.int32)


def group_of(category: str) -> str:
    return "seen" if category in SHAPENET_SEEN_13 else "unseen"


def mean_of(rows: list[dict]) -> dict[str, float]:
    """Mean of each numeric metric over rows (NaN values left out)."""
    keys = sorted({k for r in rows for k, v in r.items()
                   if isinstance(v, (int, float)) and not isinstance(v, bool)
                   and k not in ("view",)})
    out = {}
    for k in keys:
        vals = [float(r[k]) for r in rows if k in r and not math.isnan(float(r[k]))]
        out[k] = float(np.mean(vals)) if vals else float("nan")
    return out


def evaluate(run: str | Path, dataset: Any, *, renders: str | None = None,
             subset: str = "test", resolution: int = 128, limit: int | None = None,
             device: str = "auto", seed: int = 0, write_meshes: str | Path | None = None,
             pred_points: int = 300_000, gt_points: int | None = None,
             iou_points: int = 100_000, chunk: int = 65536, progress: bool | None = None
             ) -> dict[str, Any]:
    """Reconstruct and score each object of ``subset``; ``dataset`` is a folder or a reader.

    Scoring is :func:`shapegen_data.eval.score_against_object` (paper convention):
    ``pred_points`` samples on the prediction against the stored surface points (all, or
    ``gt_points`` of them) taken into the run's frame; IoU on ``iou_points`` points when the
    predicted mesh is watertight.

    Returns ``{"mean": {metric: value}, "objects": {uid: {metric: value, "category",
    "view"}}, "groups": {"category/<c>" | "seen" | "unseen": {"n", metric: mean}}}``.
    """
    loaded = load_run(run, device)
    cfg = loaded.config
    renders = renders or cfg.renders
    reader = open_reader(dataset)
    uids = select_uids(reader, subset, renders)
    if limit is not None:
        uids = uids[:limit]
    if not uids:
        raise InputError(f"{dataset}: no objects in subset '{subset}' with render set "
                         f"'{renders}'")
    table = object_table(reader)
    ds = ViewDataset(reader, uids, renders, input_kind=cfg.input_kind, coords=cfg.coords,
                     image_size=cfg.image_size, seed=seed)
    axis, grid = grid_points(resolution)
    out_dir = Path(write_meshes) if write_meshes else None
    if out_dir:
        out_dir.mkdir(parents=True, exist_ok=True)
    from tqdm import tqdm
    objects: dict[str, dict] = {}
    for uid in tqdm(uids, desc="eval", disable=None if progress is None else not progress):
        rng = rng_for(seed, uid, "eval_view")
        v = int(rng.integers(num_views(reader, uid, renders)))
        item = ds.item(uid, v, with_sdf=False)
        inputs = torch.from_numpy(item["inputs"])[None]
        mask = torch.from_numpy(item["mask"])[None]
        values = predict_values(loaded, inputs, mask, grid, chunk)
        verts, faces = extract_mesh(values.reshape((resolution,) * 3), axis, loaded.level,
                                    inside_low=cfg.rep == "sdf")
        g = reader.geometry(uid)
        rot = item["rotation"]
        object_to_pred = np.eye(4)
        object_to_pred[:3, :3] = rot
        with warnings.catch_warnings():  # an empty prediction scores as the original's worst
            warnings.simplefilter("ignore", EmptyPredictionWarning)
            m = dict(score_against_object(verts, faces, g, object_to_pred=object_to_pred,
                                          pred_points=pred_points, gt_points=gt_points,
                                          iou_points=iou_points, seed=seed, uid=uid))
        m["empty"] = len(faces) == 0
        category = str(table.get(uid, {}).get("category", g.get("attrs", {}).get("category", "")))
        m.update({"category": category, "view": v, "faces": int(len(faces))})
        objects[uid] = m
        if out_dir:
            write_prediction(out_dir, uid, verts, faces, item, to_frame(g["surface_points"], rot),
                             rot)
    groups: dict[str, list[dict]] = defaultdict(list)
    for m in objects.values():
        groups[f"category/{m['category']}"].append(m)
        groups[group_of(m["category"])].append(m)
    return {"mean": mean_of(list(objects.values())), "objects": objects,
            "groups": {k: {"n": len(rows), **mean_of(rows)} for k, rows in sorted(groups.items())}}


def write_prediction(out_dir: Path, uid: str, verts: np.ndarray, faces: np.ndarray,
                     item: dict, gt_points: np.ndarray, rotation: np.ndarray) -> None:
    """OUT/<uid>.ply (the predicted mesh, in the run's frame) and OUT/<uid>.png: the input
    view, the predicted surface and the ground truth, both projected through the view's
    camera (colour: depth)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import trimesh
    if len(faces):
        trimesh.Trimesh(verts, faces, process=False).export(out_dir / f"{uid}.ply")
    to_cam = item["camera_rotation"] @ rotation.T  # the run's frame -> the camera frame
    h, w = item["rgb"].shape[:2]
    fig, axes = plt.subplots(1, 3, figsize=(9, 3))
    axes[0].imshow(item["rgb"])
    axes[0].set_title("input")
    for ax, pts, title in ((axes[1], verts, "prediction"), (axes[2], gt_points, "ground truth")):
        p = np.asarray(pts, np.float64) @ to_cam.T + item["camera_translation"]
        p = p[p[:, 2] > 1e-6]
        if len(p):
            uv = p @ np.asarray(item["K"], np.float64).T
            ax.scatter(uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2], s=0.2, c=p[:, 2],
                       cmap="viridis_r")
        ax.set_xlim(0, w), ax.set_ylim(h, 0), ax.set_aspect("equal")
        ax.set_title(title)
    for ax in axes:
        ax.set_xticks([]), ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(out_dir / f"{uid}.png", dpi=100)
    plt.close(fig)


def format_table(result: dict[str, Any], metrics: tuple[str, ...] = (
        "cd", "nc", "iou", "fs@0.5", "fs@1", "fs@2", "fs@5", "fs@10", "fs@20")) -> str:
    """The means per category, seen, unseen and overall as a text table."""
    cols = [m for m in metrics if m in result["mean"]]
    rows = [(k.removeprefix("category/"), g) for k, g in result["groups"].items()
            if k.startswith("category/")]
    rows += [(k, g) for k, g in result["groups"].items() if not k.startswith("category/")]
    rows.append(("all", {"n": len(result["objects"]), **result["mean"]}))
    head = f"{'group':<12}{'n':>5}" + "".join(f"{c:>9}" for c in cols)
    lines = [head, "-" * len(head)]
    for name, g in rows:
        lines.append(f"{name:<12}{g['n']:>5}" + "".join(
            f"{g.get(c, float('nan')):>9.4f}" for c in cols))
    return "\n".join(lines)


__all__ = ["BOX", "LoadedRun", "load_run", "grid_points", "predict_values", "extract_mesh",
           "evaluate", "format_table", "mean_of", "group_of", "write_prediction"]
