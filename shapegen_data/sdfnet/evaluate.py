"""Evaluation of a trained SDFNet (or OccNet VC) run on a dataset (``shapegen eval``), or of
the oracle (``--oracle``): the same extraction and scoring with the exact signed distance of
the watertight mesh in place of a network, the floor of the reconstruction path.

For each object of the subset: one view drawn from (seed, uid); the function's values on
the grid of :mod:`shapegen_data.eval.extract` (the original's: box of side 1.7, ``resolution``
cells, default 64) in the run's frame (``oc``: the object frame, ``2dof``/``3dof``: turned by
the view's rotation). SDF (a network or the oracle, by the same path: values at grid nodes
only): every node of the grid, as the original's ``utils.generate_mesh_sdf``, batched to the
device; ``coarse=N`` samples coarse to fine from N cells with the refinement rule that keeps
thin parts (``extract.sample_grid``, rule "lipschitz"). Occupancy: the original's MISE (16
cells refined twice to 64 where the values straddle the level). Marching cubes at the
surface level (SDF 0 on the stored values, the original's 0.003 level; probability 0.2 for
occupancy); the mesh scored with the metrics of :mod:`shapegen_data.eval` against the
ground-truth surface points and normals taken into the same frame.

IoU (paper convention) as the original reported it (``utils.eval_mesh``, column 0 of its
``iou``, what ``read_eval_output.py`` prints): the extracted mesh's inside test at the
object's strata (:func:`shapegen_data.eval.volume.object_strata`, the "sdfnet-code"
samples, taken into the run's frame) against their sdf <= 0; an empty mesh scores 0.
``iou_values`` is the original's column 1, the network's own inside test (SDF <= 0,
probability >= 0.2) at the same points, the quantity validation picks ``best.pt`` by.
``convention="occnet"`` takes OccNet's uniform IoU of the mesh as ``iou``.

Averages both ways (the original's ``read_eval_output.py`` prints both): per-object means
and class-balanced means (the mean over classes of the per-class means), overall and for
the seen (the 13 training synsets) and unseen classes.
"""

from __future__ import annotations

import math
import time
import warnings
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import trimesh
from tqdm import tqdm

from ..errors import InputError
from ..eval import EmptyPredictionWarning, score_against_object
from ..eval.extract import BOX, COARSE, RESOLUTION, extract_mesh, grid_points, sample_grid
from ..eval.score import pred_points_for
from ..eval.volume import iou_from_values, object_strata, occupancy
from ..geometry.distance import MeshDistance
from ..seeding import rng_for
from .. import splits
from .checkpoint import eval_checkpoint, load_checkpoint
from .config import TrainConfig, config_from_dict, resolve_device
from .data import ViewDataset, num_views, object_table, open_reader, select_uids
from .frames import frame_rotation, to_frame
from .losses import ISO, OCC_THRESHOLD, inside
from .models import SDFNet, SketchEstimator, SketchFromEstimate, build_model

#: Coarsest grid of the occupancy model's MISE (``utils.generate_mesh``: resolution0 16, two
#: upsampling steps to 64); SDF is dense unless ``coarse`` is given.
COARSE_OCC = COARSE
#: Kept for older callers: the occupancy model's coarsest grid.
COARSE_NET = COARSE_OCC


def extraction_plan(rep: str, coarse: int | None) -> tuple[int, str]:
    """(coarsest grid, refinement rule) for ``rep`` ("sdf" or "occ") and the ``coarse``
    option: None is dense (0) for SDF and 16 (MISE, rule "straddle") for occupancy; 0 is
    dense; N > 0 starts from N cells, rule "lipschitz" for SDF."""
    if coarse is not None and int(coarse) < 0:
        raise InputError(f"--coarse must be 0 (dense) or a number of cells, not {coarse}")
    if rep == "occ":
        return (COARSE_OCC if coarse is None else int(coarse)), "straddle"
    return (0 if coarse is None else int(coarse)), "lipschitz"


@dataclass
class LoadedRun:
    """A trained run ready to predict: the network, the ``est`` adapter, the run's config."""

    model: SDFNet
    adapter: SketchFromEstimate | None
    config: TrainConfig
    device: torch.device
    step: int
    path: Path | None = None

    @property
    def level(self) -> float:
        """Where the surface is: SDF ISO (the watertight surface), or occupancy probability 0.2."""
        return ISO if self.config.rep == "sdf" else OCC_THRESHOLD


def load_run(run: str | Path, device: str = "auto", last: bool = False) -> LoadedRun:
    """The SDFNet of a run directory (its best.pt, or checkpoint.pt with ``last`` or when
    there is no best.pt) or of a checkpoint file, in eval mode on ``device``."""
    path = eval_checkpoint(run, last)
    ckpt = load_checkpoint(path)
    cfg = config_from_dict(ckpt["config"])
    if cfg.task != "sdfnet":
        raise InputError(f"{path}: an estimator run; eval needs an SDFNet run")
    dev = resolve_device(device)
    model = build_model(cfg)
    model.load_state_dict(ckpt["model"])
    model.to(dev).eval()
    adapter = None
    if cfg.input_kind == "est":
        if ckpt.get("estimator") is None:
            raise InputError(f"{path}: input est but no estimator weights")
        est = SketchEstimator()
        est.load_state_dict(ckpt["estimator"])
        adapter = SketchFromEstimate(est, cfg.depth_8bit).to(dev)
    return LoadedRun(model, adapter, cfg, dev, int(ckpt["step"]), path)


def auto_chunk(device: torch.device) -> int:
    """Query points per decoder call: about half the free GPU memory (some 8 KB a point for
    the 256-wide decoder's activations), 65,536 on the CPU."""
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        return int(min(max(free // 2 // 8192, 65536), 4_000_000))
    return 65536


@torch.no_grad()
def network_field(loaded: LoadedRun, inputs: torch.Tensor, mask: torch.Tensor | None,
                  depth_range: torch.Tensor | None = None, chunk: int | None = None
                  ) -> Callable[[np.ndarray], np.ndarray]:
    """The network for one input image (1, C, S, S) as a function of (N, 3) points in the
    run's frame -> (N,) float32 values (SDF, or occupancy probability for ``rep="occ"``);
    the image is encoded once, the points go through the decoder ``chunk`` at a time."""
    dev = loaded.device
    x = inputs.to(dev)
    if loaded.adapter is not None:
        x = loaded.adapter(x, mask.to(dev), depth_range.to(dev))
    code = loaded.model.encoder(x)
    chunk = chunk or auto_chunk(dev)

    @torch.no_grad()
    def fn(points: np.ndarray) -> np.ndarray:
        out = []
        for i in range(0, len(points), chunk):
            p = torch.from_numpy(np.ascontiguousarray(points[i:i + chunk], np.float32))
            v = loaded.model.decoder(p.to(dev)[None], code)[0].float()
            if loaded.config.rep == "occ":
                v = torch.sigmoid(v)
            out.append(v.cpu().numpy())
        return np.concatenate(out) if out else np.zeros(0, np.float32)

    return fn


def predict_values(loaded: LoadedRun, inputs: torch.Tensor, mask: torch.Tensor | None,
                   points: np.ndarray, chunk: int = 65536,
                   depth_range: torch.Tensor | None = None) -> np.ndarray:
    """Network values (N,) float32 at (N, 3) points in the run's frame for one input image."""
    return network_field(loaded, inputs, mask, depth_range, chunk)(points)


def oracle_field(geometry: dict, rotation: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """The exact signed distance (negative inside) of the object's watertight mesh as a
    function of (N, 3) points in the frame of ``rotation`` (object frame -> that frame)."""
    sdf = MeshDistance(np.asarray(geometry["mesh_vertices"], np.float64),
                       np.asarray(geometry["mesh_faces"], np.int64))
    rot = np.asarray(rotation, np.float64)

    def fn(points: np.ndarray) -> np.ndarray:
        # p_frame = R p_obj, so p_obj = R^T p_frame: rows times R
        return sdf.signed(np.asarray(points, np.float64) @ rot).astype(np.float32)

    return fn


def group_of(category: str) -> str:
    """'seen' for the 13 training synsets of the ShapeNet preset (read when first asked
    for), else 'unseen'."""
    return "seen" if category in splits.SHAPENET_SEEN_13 else "unseen"


def class_mean_of(rows: list[dict]) -> dict[str, float]:
    """The class-balanced mean of each numeric metric: the mean over the rows' categories
    (key ``category``) of the per-category means (NaN values left out)."""
    by: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        by[str(r.get("category", ""))].append(r)
    per = [mean_of(rs) for _, rs in sorted(by.items())]
    keys = sorted({k for m in per for k in m})
    out = {}
    for k in keys:
        vals = [m[k] for m in per if k in m and not math.isnan(m[k])]
        out[k] = float(np.mean(vals)) if vals else float("nan")
    return out


def averages(objects: dict[str, dict]) -> dict[str, dict]:
    """Per-object and class-balanced means for ``all``, ``seen`` and ``unseen`` objects:
    ``{group: {"objects": n, "classes": c, "per_object": {metric: mean},
    "per_class": {metric: mean of the per-class means}}}`` (groups with no object left out)."""
    rows = list(objects.values())
    out = {}
    for name in ("all", "seen", "unseen"):
        sel = [r for r in rows if name == "all" or group_of(r["category"]) == name]
        if sel:
            out[name] = {"objects": len(sel), "classes": len({r["category"] for r in sel}),
                         "per_object": mean_of(sel), "per_class": class_mean_of(sel)}
    return out


def mean_of(rows: list[dict]) -> dict[str, float]:
    """Mean of each numeric metric over rows (NaN values left out)."""
    keys = sorted({k for r in rows for k, v in r.items()
                   if isinstance(v, (int, float)) and not isinstance(v, bool)
                   and k not in ("view", "faces")})
    out = {}
    for k in keys:
        vals = [float(r[k]) for r in rows if k in r and not math.isnan(float(r[k]))]
        out[k] = float(np.mean(vals)) if vals else float("nan")
    return out


def _dataset_root(reader, dataset) -> Path | None:
    """The dataset folder (for the strata cache), or None for an in-memory reader."""
    if isinstance(dataset, (str, Path)):
        return Path(dataset)
    root = getattr(reader, "root", None) or getattr(reader, "path", None)
    return Path(root) if root is not None else None


@dataclass(frozen=True)
class _Predictor:
    """What an evaluation reconstructs with: a trained run (``loaded``) or the oracle
    (``loaded`` None), in the frame ``coords``, its representation and input, the surface
    level, and the render set its views come from (None: no views, the oracle in ``oc``)."""

    loaded: LoadedRun | None
    coords: str
    rep: str
    input_kind: str
    image_size: int
    level: float
    renders: str | None


@dataclass(frozen=True)
class _Scoring:
    """How each object is reconstructed and scored (:func:`evaluate`'s options)."""

    resolution: int
    box: float
    coarse: int
    rule: str
    pred_points: int
    gt_points: int | None
    convention: str
    iou_points: int
    chunk: int | None
    seed: int


def evaluate(run: str | Path | None, dataset: Any, *, oracle: bool = False,
             coords: str | None = None, renders: str | None = None, subset: str = "test",
             resolution: int = RESOLUTION, limit: int | None = None, device: str = "auto",
             seed: int = 0, write_meshes: str | Path | None = None,
             pred_points: int | None = None, gt_points: int | None = None,
             convention: str = "paper", iou_points: int = 100_000, chunk: int | None = None,
             coarse: int | None = None, last: bool = False, box: float = BOX,
             progress: bool | None = None) -> dict[str, Any]:
    """Reconstruct and score each object of ``subset``; ``dataset`` is a folder or a reader.

    ``run``: the run directory (best.pt, or checkpoint.pt with ``last``) or checkpoint; with
    ``oracle`` no run: the exact SDF of each watertight mesh in the frame of ``coords``
    (default ``oc``). ``coords`` with a run must be the run's. ``resolution``: grid cells a
    side over the box of side ``box`` (1.7); ``coarse``: None, the original's extraction
    (SDF: every node; occupancy: MISE from 16 cells), 0: every node, N: coarse to fine from
    N cells (:func:`extraction_plan`). Scoring is
    :func:`shapegen_data.eval.score_against_object`: ``pred_points`` samples on the prediction
    (None: 300K paper, 100K occnet) against the stored surface points (all, or ``gt_points``)
    in the run's frame; IoU as the module says (``iou`` the mesh's, ``iou_values`` the
    function's values', paper convention).

    Returns ``{"mean": {metric: per-object mean}, "objects": {uid: {metric: value,
    "category", "view", "faces", "empty", "seconds", "evaluated"}}, "averages": see
    :func:`averages`, "groups": {"category/<c>" | "seen" | "unseen": {"n", metric: mean
    over objects}}}``; ``seconds`` is the object's time from the input to its scores,
    ``evaluated`` the number of points the function was evaluated at.
    """
    reader = open_reader(dataset)
    pred = _load_predictor(reader, dataset, run, oracle=oracle, coords=coords,
                           renders=renders, device=device, last=last)
    frame_rotation(np.eye(4), pred.coords)  # validates
    coarse, rule = extraction_plan(pred.rep, coarse)
    scoring = _Scoring(resolution, box, coarse, rule, pred_points_for(convention, pred_points),
                       gt_points, convention, iou_points, chunk, seed)
    uids = _select_objects(reader, dataset, subset, pred.renders, limit)
    table = object_table(reader)
    root = _dataset_root(reader, dataset)
    ds = None
    if pred.renders is not None:
        ds = ViewDataset(reader, uids, pred.renders, input_kind=pred.input_kind,
                         coords=pred.coords, image_size=pred.image_size, seed=seed,
                         depth_8bit=pred.loaded is not None and pred.loaded.config.depth_8bit)
    out_dir = Path(write_meshes) if write_meshes else None
    if out_dir:
        out_dir.mkdir(parents=True, exist_ok=True)
    objects: dict[str, dict] = {}
    for uid in tqdm(uids, desc="eval", disable=None if progress is None else not progress):
        objects[uid] = _score_object(reader, uid, pred, scoring, ds, table, root, out_dir)
    return _aggregate(objects)


def _load_predictor(reader, dataset, run, *, oracle: bool, coords: str | None,
                    renders: str | None, device: str, last: bool) -> _Predictor:
    """The oracle (``oc`` unless ``coords`` says otherwise; a rotated frame needs the views'
    rotations, from ``renders`` or the dataset's first render set), or the run loaded on
    ``device``, its coords checked against ``coords`` and its render set the default."""
    if oracle:
        coords = coords or "oc"
        if renders is None and coords != "oc":
            scenes = list(getattr(reader, "scenes", []) or [])
            if not scenes:
                raise InputError(f"{dataset}: --coords {coords} needs a render set (the "
                                 f"views' rotations) and the dataset has none")
            renders = scenes[0]
        return _Predictor(None, coords, "sdf", "gt", 32, ISO, renders)
    if run is None:
        raise InputError("eval needs --checkpoint RUN or --oracle")
    loaded = load_run(run, device, last=last)
    cfg = loaded.config
    if coords is not None and coords != cfg.coords:
        raise InputError(f"--coords {coords}: the run {run} predicts in {cfg.coords}")
    return _Predictor(loaded, cfg.coords, cfg.rep, cfg.input_kind, cfg.image_size,
                      loaded.level, renders or cfg.renders)


def _select_objects(reader, dataset, subset: str, renders: str | None,
                    limit: int | None) -> list[str]:
    """The uids of ``subset`` (with views in ``renders`` when given), the first ``limit``."""
    uids = select_uids(reader, subset, renders)
    if limit is not None:
        uids = uids[:limit]
    if not uids:
        raise InputError(f"{dataset}: no objects in subset '{subset}'"
                         + (f" with render set '{renders}'" if renders else ""))
    return uids


def _score_object(reader, uid: str, pred: _Predictor, s: _Scoring, ds: ViewDataset | None,
                  table: dict, root: Path | None, out_dir: Path | None) -> dict:
    """One object: its view drawn from (seed, uid), the function on the grid, marching
    cubes, the scores (and the strata IoUs, paper convention); written to ``out_dir`` when
    given. Returns the object's row of :func:`evaluate`'s ``objects``."""
    g = reader.geometry(uid)
    strata = object_strata(g, uid, root, s.seed) if s.convention == "paper" else None
    t0 = time.perf_counter()
    item, v = None, -1
    if ds is not None:
        rng = rng_for(s.seed, uid, "eval_view")
        v = int(rng.integers(num_views(reader, uid, pred.renders)))
        item = ds.item(uid, v, with_sdf=False)
    rot = item["rotation"] if item is not None else np.eye(3, dtype=np.float32)
    if pred.loaded is None:
        fn = oracle_field(g, rot)
    else:
        fn = network_field(pred.loaded, torch.from_numpy(item["inputs"])[None],
                           torch.from_numpy(item["mask"])[None],
                           torch.from_numpy(item["depth_range"])[None], s.chunk)
    axis, volume, n_eval = sample_grid(fn, s.resolution, s.box, level=pred.level,
                                       coarse=s.coarse, rule=s.rule)
    verts, faces = extract_mesh(volume, axis, pred.level, inside_low=pred.rep == "sdf")
    object_to_pred = np.eye(4)
    object_to_pred[:3, :3] = rot
    with warnings.catch_warnings():  # an empty prediction scores as the original's worst
        warnings.simplefilter("ignore", EmptyPredictionWarning)
        m = dict(score_against_object(
            verts, faces, g, object_to_pred=object_to_pred, pred_points=s.pred_points,
            gt_points=s.gt_points, convention=s.convention, iou_points=s.iou_points,
            compute_iou=None if s.convention == "occnet" else False, seed=s.seed, uid=uid))
    if strata is not None:
        at = to_frame(strata[0], rot)
        mesh_inside = (occupancy(verts, faces, at) if len(faces)
                       else np.zeros(len(at), bool))  # no mesh: IoU 0, as the original
        m["iou"] = iou_from_values(mesh_inside, strata[1])
        m["iou_values"] = iou_from_values(inside(fn(at), pred.rep), strata[1])
    m["seconds"] = time.perf_counter() - t0
    m["evaluated"] = int(n_eval)
    m["empty"] = len(faces) == 0
    category = str(table.get(uid, {}).get("category", g.get("attrs", {}).get("category", "")))
    m.update({"category": category, "view": v, "faces": int(len(faces))})
    if out_dir:
        write_prediction(out_dir, uid, verts, faces, item, to_frame(g["surface_points"], rot),
                         rot)
    return m


def _aggregate(objects: dict[str, dict]) -> dict[str, Any]:
    """:func:`evaluate`'s result from its per-object rows: the per-object means, the rows,
    :func:`averages` and the means per category and per seen / unseen group."""
    groups: dict[str, list[dict]] = defaultdict(list)
    for m in objects.values():
        groups[f"category/{m['category']}"].append(m)
        groups[group_of(m["category"])].append(m)
    return {"mean": mean_of(list(objects.values())), "objects": objects,
            "averages": averages(objects),
            "groups": {k: {"n": len(rows), **mean_of(rows)} for k, rows in sorted(groups.items())}}


def write_prediction(out_dir: Path, uid: str, verts: np.ndarray, faces: np.ndarray,
                     item: dict | None, gt_points: np.ndarray, rotation: np.ndarray) -> None:
    """OUT/<uid>.ply (the predicted mesh, in the run's frame; none for an empty mesh),
    OUT/<uid>.rotation.txt (the 3 x 3 rotation from the object frame to the run's frame, so
    the mesh can be scored against the object's stored truth) and, when there is a view,
    OUT/<uid>.png: the input view, the predicted surface and the ground truth, both projected
    through the view's camera (colour: depth)."""
    if len(faces):
        trimesh.Trimesh(verts, faces, process=False).export(out_dir / f"{uid}.ply")
    np.savetxt(out_dir / f"{uid}.rotation.txt", np.asarray(rotation, np.float64))
    if item is None:
        return
    to_cam = item["camera_rotation"] @ rotation.T  # the run's frame -> the camera frame
    h, w = item["rgb"].shape[:2]
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415 - plots only
    from matplotlib.figure import Figure  # noqa: PLC0415

    fig = Figure(figsize=(9, 3))
    FigureCanvasAgg(fig)  # no pyplot: no global figure state, no GUI backend
    axes = fig.subplots(1, 3)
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


def format_table(result: dict[str, Any], metrics: tuple[str, ...] = (
        "cd", "nc", "iou", "iou_values", "fs@0.5", "fs@1", "fs@2", "fs@5", "fs@10", "fs@20")
                 ) -> str:
    """The means per category, then for seen, unseen and all objects both averages, as a
    text table: ``<group>/object`` rows are per-object means (n objects), ``<group>/class``
    rows class-balanced means (n classes)."""
    cols = [m for m in metrics if m in result["mean"]]
    rows = [(k.removeprefix("category/"), g) for k, g in result["groups"].items()
            if k.startswith("category/")]
    avg = result.get("averages") or {"all": {"objects": len(result["objects"]),
                                             "per_object": result["mean"]}}
    for name in ("seen", "unseen", "all"):
        if name not in avg:
            continue
        rows.append((f"{name}/object", {"n": avg[name]["objects"], **avg[name]["per_object"]}))
        if "per_class" in avg[name]:
            rows.append((f"{name}/class", {"n": avg[name]["classes"],
                                           **avg[name]["per_class"]}))
    head = f"{'group':<14}{'n':>5}" + "".join(f"{c:>11}" for c in cols)
    lines = [head, "-" * len(head)]
    for name, g in rows:
        lines.append(f"{name:<14}{g['n']:>5}" + "".join(
            f"{g.get(c, float('nan')):>11.4f}" for c in cols))
    return "\n".join(lines)


__all__ = ["BOX", "RESOLUTION", "LoadedRun", "load_run", "auto_chunk", "network_field",
           "oracle_field", "grid_points", "predict_values", "extract_mesh", "sample_grid",
           "evaluate", "format_table", "mean_of", "class_mean_of", "averages", "group_of",
           "write_prediction", "extraction_plan", "COARSE_OCC"]
