"""`shapegen build` and `shapegen render`: sources -> split -> stages -> shards -> index.

Each stage's output is keyed per object by (source sha256, the stage's configuration hash,
the stage's code version): a rerun skips what is done, a changed scene re-renders only that
scene, changed SDF settings recompute only geometry. Work is cut into units of one shard
each; a unit's shard is renamed into place when whole and the index is rewritten right after,
so a build killed at any moment resumes where it stopped.
"""

from __future__ import annotations

import importlib.metadata as md
import logging
import os
import platform
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from tqdm import tqdm

from .. import __version__
from ..config import (BuildConfig, CameraConfig, PoseConfig, SceneConfig, from_dict,
                      geometry_key, load_scene, profile_build, profile_pose_mode,
                      profile_scene, render_key, replace, replace_checked, stable_hash, to_dict)
from ..errors import InputError
from ..fileio import file_sha256
from ..render.backgrounds import bundled_backgrounds, resolve_backgrounds
from ..shards.index import DatasetState
from ..shards.schema import GEOMETRY_DIR, INDEX, RENDERS_DIR
from ..sources import Record, discover, safe_name
from ..splits import resolve_split, select
from .executors import make_executor
from .merge import cut_into_units, merge_pending, merge_unit
from .stage import Stage
from .units import ObjectSpec, UnitResult, UnitSpec

log = logging.getLogger(__name__)

STAGES = ("geometry", "render")


@dataclass
class StageReport:
    name: str
    done: int = 0
    skipped: int = 0
    failed: int = 0
    seconds: float = 0.0
    reasons: Counter | None = None


# --------------------------------------------------------------------------- helpers
def versions() -> dict[str, str]:
    out = {"shapegen": __version__, "python": platform.python_version()}
    for pkg in ("bpy", "numpy", "h5py", "trimesh", "manifold3d", "pymeshlab", "libigl",
                "scikit-image", "OpenEXR"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


def _backgrounds_fingerprint(files: tuple[str, ...]) -> list:
    # Names and sizes: cheap for 100K photos, and a changed photo almost always changes size.
    return [[Path(f).name, os.path.getsize(f)] for f in files]


def make_stage_geometry(cfg: BuildConfig) -> Stage:
    return Stage("geometry", "geometry", GEOMETRY_DIR, geometry_key(cfg))


def make_stage_render(cfg: BuildConfig, scene: SceneConfig, name: str,
                      backgrounds_dir: str | Path | None) -> Stage:
    bgs: tuple[str, ...] = ()
    key = render_key(cfg, scene)
    if scene.background.mode == "photos":
        bgs = resolve_backgrounds(scene.background.directory or backgrounds_dir)
        key = stable_hash(key, _backgrounds_fingerprint(bgs))
    return Stage("render", name, f"{RENDERS_DIR}/{name}", key, scene, bgs)


#: Above this many objects a photo render set on the bundled photos is worth a warning: the
#: paper composites random SUN397 scenes, and five pictures behind every object of a real
#: build is a different dataset (a demo or a test is fine).
BUNDLED_BACKGROUNDS_WARN_OBJECTS = 100
SUN397_LAYOUT = ("the SUN397 images (SUN397/<letter>/<category>/*.jpg, e.g. "
                 "SUN397/a/abbey/sun_aaalbzqrimafwbiv.jpg; any folder tree of photos is read)")


def check_backgrounds(scene: SceneConfig, name: str, backgrounds: str | Path | None,
                      n_objects: int, profile: str | None) -> tuple[bool, str | None]:
    """Where render set ``name`` takes its photos from, checked before any work:
    -> (whether it falls back to the bundled photos, a warning line for the summary or None).

    A colour background, the scene's own ``directory`` or ``--backgrounds`` is no fallback.
    Under ``--profile paper`` a fallback is an InputError naming the flag and the SUN397
    layout; otherwise it warns when more than BUNDLED_BACKGROUNDS_WARN_OBJECTS objects would
    sit on the bundled photos."""
    if scene.background.mode != "photos" or scene.background.directory or backgrounds:
        return False, None
    if profile == "paper":
        raise InputError(f"--profile paper: scene '{name}' composites photo backgrounds, "
                         f"so it needs --backgrounds DIR with {SUN397_LAYOUT}; the bundled "
                         f"photos in {bundled_backgrounds()} are not the paper's")
    if n_objects > BUNDLED_BACKGROUNDS_WARN_OBJECTS:
        return True, (f"warning: render set '{name}': {n_objects} objects on the bundled "
                      f"background photos ({bundled_backgrounds()}); the paper composites "
                      f"random SUN397 scenes: pass --backgrounds DIR with {SUN397_LAYOUT}")
    return True, None


def _source_sha(state: DatasetState, rec: Record) -> tuple[str, list[int]]:
    """(sha256 of the source file, its [size, mtime_ns]); the hash is reused from the index
    while size and mtime match the ones stored with it. Stores nothing: the stat belongs in
    the entry only beside the hash it was taken with, so only a caller that adopts the hash
    stores both (a caller that keeps the old hash and stored the new stat would make later
    runs trust the old hash for the edited file)."""
    st = rec.path.stat()
    entry = state.objects.get(rec.uid, {})
    stat = [st.st_size, st.st_mtime_ns]
    if entry.get("source_stat") == stat and entry.get("source_sha256"):
        return entry["source_sha256"], stat
    return file_sha256(rec.path), stat


def _progress(total: int, desc: str) -> tqdm:
    return tqdm(total=total, desc=desc, unit="obj", dynamic_ncols=True, disable=None,
                file=sys.stderr, smoothing=0.1)


# --------------------------------------------------------------------------- running
def run_stage(state: DatasetState, stage: Stage, records: list[Record], cfg: BuildConfig,
              root: str, executor, retry_failed: bool = False) -> StageReport:
    report = StageReport(stage.name if stage.kind == "render" else "geometry",
                         reasons=Counter())
    t0 = time.perf_counter()
    pending: list[ObjectSpec] = []
    geo_key = geometry_key(cfg)  # once, not per object: the scan reads every record
    # one batched read of every entry, none kept: the scan only reads
    for rec, entry in zip(records, state.objects.read_many([r.uid for r in records])):
        if entry is None:
            raise KeyError(rec.uid)
        object_key = stage.object_key(entry["source_sha256"])
        if stage.is_done(entry, object_key):
            report.skipped += 1
            continue
        known = state.failure(rec.uid, stage.index_name)
        if known and retry_failed:
            state.clear_failure(rec.uid, stage.index_name)  # tried afresh, attempts from 1
        elif known and known.get("key") == object_key:
            report.failed += 1  # the same input failed before (or too often): not retried
            report.reasons[_reason(known["error"])] += 1
            continue
        norm = (None, None)
        if (entry.get("norm_center") is not None
                and entry.get("geometry_key") == stable_hash(geo_key, entry["source_sha256"])):
            norm = (tuple(entry["norm_center"]), entry["norm_scale"])
        pending.append(ObjectSpec(uid=rec.uid, dataset=rec.dataset, category=rec.category,
                                  path=str(rec.path), rel_path=rec.rel_path,
                                  source_sha256=entry["source_sha256"],
                                  object_key=object_key,
                                  norm_center=norm[0], norm_scale=norm[1]))
    if not pending:
        report.seconds = time.perf_counter() - t0
        return report
    units = cut_into_units(state, stage, pending, cfg, root)
    label = "geometry" if stage.kind == "geometry" else f"render {stage.name}"
    bar = _progress(len(pending), label)

    def on_object(uid: str, ok: bool) -> None:
        bar.update(1)

    def on_result(spec: UnitSpec, res: UnitResult) -> None:
        merge_unit(state, spec.stage, res)
        report.done += len(res.done)
        report.failed += len(res.failed)
        for err in res.failed.values():
            report.reasons[_reason(err)] += 1

    try:
        executor.run(units, on_result, on_object)
    finally:
        bar.close()
    state.collect_garbage()
    report.seconds = time.perf_counter() - t0
    return report


def _reason(error: str) -> str:
    """The cause of a failure message ('<file>: <cause>'), for counting in the summary."""
    return error.split(": ", 1)[-1][:80]


def _prepare_objects(state: DatasetState, records: list[Record], subsets: dict[str, str]
                     ) -> list[Record]:
    """Index entries for the records, with their source hashes; -> the records whose source
    could be read (the others are recorded as failures of the 'source' stage)."""
    readable = []
    for rec in records:
        entry = state.objects.setdefault(rec.uid, {})
        entry.update(dataset=rec.dataset, category=rec.category,
                     category_name=rec.category_name, model_id=rec.model_id,
                     split=subsets.get(rec.uid, ""), source_path=rec.rel_path)
        entry.setdefault("renders", {})
        try:
            entry["source_sha256"], entry["source_stat"] = _source_sha(state, rec)
        except OSError as e:
            state.record_failure(rec.uid, "source", f"{rec.path}: unreadable source "
                                 f"({e.strerror or e})", "", cls="transient")
            continue
        state.clear_failure(rec.uid, "source")
        readable.append(rec)
    return readable


def _summarize(reports: list[StageReport], state: DatasetState, seconds: float,
               echo: Callable[[str], None], warnings: tuple[str, ...] | list[str] = ()) -> int:
    n_shards, total_bytes = state.shard_totals()
    failed_any = False
    for r in reports:
        line = (f"{r.name}: {r.done} built, {r.skipped} already done, {r.failed} failed "
                f"({r.seconds:.1f} s)")
        echo(line)
        if r.failed:
            failed_any = True
            for reason, n in (r.reasons or Counter()).most_common(5):
                echo(f"  {n} x {reason}")
    failures = sum(len(stages) for stages in state.failures().values())
    echo(f"dataset: {len(state.objects)} objects, {n_shards} shards, "
         f"{total_bytes / 1e6:.1f} MB, {seconds:.1f} s"
         + (f"; {failures} failure(s) listed in {state.out / 'failures.jsonl'}"
            if failures else ""))
    for w in warnings:
        echo(w)
    return 1 if failed_any else 0


def _render_entry(cfg: BuildConfig, scene: SceneConfig, stage: Stage,
                  profile: str | None = None, bundled: bool = False) -> dict:
    """The index's record of a render set: its scene, and the poses it was rendered with;
    ``profile``: the --profile it was made under (None: none); ``bundled_backgrounds``: its
    photos are the bundled ones (a fallback; never under --profile paper)."""
    # "camera" is the build's (what `shapegen render` starts from); "render_camera" the one
    # the images were made with, after the values the scene fixes (the abc presets' 224 px).
    return {"scene": to_dict(scene), "scene_hash": stable_hash(scene), "key": stage.key,
            "render_camera": to_dict(scene.render_camera(cfg.camera)),
            "seed": cfg.seed, "camera": to_dict(cfg.camera), "poses": to_dict(cfg.poses),
            "backgrounds": len(stage.backgrounds), "profile": profile,
            "bundled_backgrounds": bundled}


def _with_samples(scene: SceneConfig, samples: int | None) -> SceneConfig:
    """The scene with --samples applied, validated like a preset value."""
    if samples is None:
        return scene
    return replace_checked(scene, "--samples", **{"cycles.samples": samples})


def _parse_stages(stages: str) -> set[str]:
    out = {s.strip() for s in stages.split(",") if s.strip()}
    bad = out - set(STAGES)
    if bad or not out:
        raise InputError(f"--stages {stages!r}: expected a comma-separated list of "
                         f"{', '.join(STAGES)}")
    return out


def build_dataset(root, out, cfg: BuildConfig | None = None, *, source="shapenet", split=None,
                  subset="all", scenes=(), samples=None, backgrounds=None, categories=None,
                  profile: str | None = None, limit=None, stages="geometry,render",
                  executor="local", ray_address=None, executor_options: dict | None = None,
                  merge_only=False, retry_failed=False,
                  echo: Callable[[str], None] | None = None) -> int:
    """Build (or resume) the dataset at ``out`` from the tree at ``root``; -> exit status.

    ``cfg``: every setting of the build (None: BuildConfig's defaults; `config.build_config`
    makes one from the command line's option names). The rest says what to build from and
    how to run it: ``scenes`` (preset names or TOML files; default basic and lrbg),
    ``samples`` (Cycles samples over the scenes' own), ``profile`` ("paper": every original
    choice, config.PAPER_SCENE over the scenes and PAPER_BUILD over ``cfg``; photo scenes
    need ``backgrounds``), ``categories`` (an LVIS-style category file for the objaverse
    source)."""
    echo = echo or (lambda s: print(s, file=sys.stderr))
    t0 = time.perf_counter()
    todo = _parse_stages(stages)
    cfg = profile_build(BuildConfig() if cfg is None else cfg, profile)
    # the profile first, so --samples (a size, like --views) still wins over the scene's count
    scene_cfgs = [_with_samples(profile_scene(load_scene(s), profile), samples)
                  for s in (scenes or ("basic", "lrbg"))]
    if limit is not None and limit < 1:
        raise InputError(f"--limit {limit}: expected a positive number of objects")
    names = [safe_name(s.name) for s in scene_cfgs]
    if len(set(names)) != len(names):
        raise InputError(f"--scene: two scenes share the name {names}")
    if "render" in todo:  # a paper build without SUN backgrounds stops before any work
        for scene, name in zip(scene_cfgs, names):
            check_backgrounds(scene, name, backgrounds, 0, profile)
    records = discover(root, source, categories)
    subsets = resolve_split(records, source, split)
    chosen = select(records, subsets, subset)
    if limit is not None:
        chosen = chosen[:limit]
    if not chosen:
        raise InputError(f"{root}: no objects in subset '{subset}' of the split")
    root_s = str(Path(root).resolve())
    with DatasetState(out) as state:
        if merge_only:  # SLURM tasks may still be writing: leave their temporaries alone
            n = merge_pending(state)
            echo(f"merged {n} finished unit(s) into {state.out / INDEX}; "
                 f"{state.pending_units()} still pending")
            return 0
        if merge_pending(state):  # finished SLURM tasks of a driver that is gone
            echo("merged the saved results of finished tasks of an earlier run")
        state.remove_stale_temporaries()
        prev_root = state.index.get("root")
        if prev_root and prev_root != root_s:
            log.warning("%s was built from %s; now building from %s", out, prev_root, root_s)
        state.index.update(root=root_s, source=source, config=to_dict(cfg),
                           config_hash=stable_hash(cfg), versions=versions())
        unreadable = len(chosen)
        chosen = _prepare_objects(state, chosen, subsets)
        unreadable -= len(chosen)
        stage_list: list[Stage] = []
        warnings: list[str] = []
        if "geometry" in todo:
            stage_list.append(make_stage_geometry(cfg))
        if "render" in todo:
            for scene, name in zip(scene_cfgs, names):
                st = make_stage_render(cfg, scene, name, backgrounds)
                stage_list.append(st)
                bundled, warn = check_backgrounds(scene, name, backgrounds, len(chosen),
                                                  profile)
                warnings += [warn] if warn else []
                state.index["renders"][name] = _render_entry(cfg, scene, st, profile, bundled)
        state.save()
        reports = []
        if unreadable:
            reports.append(StageReport("source", failed=unreadable,
                                       reasons=Counter({"unreadable source": unreadable})))
        with make_executor(executor, cfg, ray_address=ray_address,
                           **(executor_options or {})) as ex:
            for st in stage_list:
                reports.append(run_stage(state, st, chosen, cfg, root_s, ex, retry_failed))
        return _summarize(reports, state, time.perf_counter() - t0, echo, warnings)


def render_dataset(out, machine: BuildConfig | None = None, *, scene, name=None, subset="all",
                   samples=None, backgrounds=None, executor="local", ray_address=None,
                   retry_failed=False, echo: Callable[[str], None] | None = None,
                   executor_options: dict | None = None, profile: str | None = None) -> int:
    """Render the objects of an existing dataset with ``scene`` into ``renders/<name>``,
    with the poses of its existing render sets (paired data); geometry is untouched.
    ``machine``: how this machine runs it, its ``workers``, ``device``, ``render_worker``
    and ``geometry_threads`` (None: BuildConfig's defaults); what is rendered (camera,
    poses, seed) comes from the dataset's index. ``profile``: as for `build_dataset`;
    "paper" also needs the dataset's poses to be the original's (2-DOF, or 3-DOF built with
    the original rotation)."""
    machine = BuildConfig() if machine is None else machine
    echo = echo or (lambda s: print(s, file=sys.stderr))
    t0 = time.perf_counter()
    scene_cfg = _with_samples(profile_scene(load_scene(scene), profile), samples)
    name = safe_name(name or scene_cfg.name)
    check_backgrounds(scene_cfg, name, backgrounds, 0, profile)
    with DatasetState(out, create=False) as state:
        state.remove_stale_temporaries()
        index = state.index
        where = f"{Path(out) / INDEX}"
        cfg = replace(from_dict(BuildConfig, index["config"], where),
                      workers=machine.workers, device=machine.device,
                      render_worker=machine.render_worker,
                      geometry_threads=machine.geometry_threads)
        # Poses come from the render sets already there (a later `build --stages geometry`
        # with other pose options rewrites the config, not those sets).
        existing = [e for n, e in sorted(index["renders"].items()) if n != name and "poses" in e]
        if existing:
            e = existing[0]
            cfg = replace(cfg, seed=int(e.get("seed", cfg.seed)),
                          camera=from_dict(CameraConfig, e["camera"], where),
                          poses=from_dict(PoseConfig, e["poses"], where))
        if (profile is not None and cfg.poses.dof == 3
                and cfg.poses.rotation != profile_pose_mode(profile, None)):
            raise InputError(f"--profile {profile}: {out} was posed with --pose-mode "
                             f"{cfg.poses.rotation}; rebuild it with --profile {profile} for "
                             f"the original's poses")
        root = Path(index["root"])
        uids = sorted(u for u, o in state.objects.items()
                      if (subset == "all" or o.get("split") == subset)
                      and o.get("source_sha256"))
        if not uids:
            raise InputError(f"{out}: no objects in subset '{subset}'")
        recs, problems = [], 0
        for u in uids:
            o = state.objects[u]
            rec = Record(uid=u, dataset=o["dataset"], category=o["category"],
                         model_id=o.get("model_id", u), path=root / o["source_path"],
                         rel_path=o["source_path"],
                         category_name=o.get("category_name", o["category"]))
            why = None
            if not rec.path.is_file():
                why = f"{rec.path}: source mesh not found"
            elif _source_sha(state, rec)[0] != o["source_sha256"]:  # the entry keeps its stat
                why = (f"{rec.path}: source changed since the dataset was built "
                       f"(rerun shapegen build to update its geometry)")
            if why:
                state.record_failure(u, f"render:{name}", why, "")
                problems += 1
                continue
            recs.append(rec)
        if not recs:
            state.save()
            raise InputError(f"{out}: none of the {len(uids)} source meshes is readable under "
                             f"{root} (moved? the dataset was built from there)")
        st = make_stage_render(cfg, scene_cfg, name, backgrounds)
        bundled, warn = check_backgrounds(scene_cfg, name, backgrounds, len(recs), profile)
        index["renders"][name] = _render_entry(cfg, scene_cfg, st, profile, bundled)
        state.save()
        with make_executor(executor, cfg, ray_address=ray_address,
                           **(executor_options or {})) as ex:
            rep = run_stage(state, st, recs, cfg, str(root), ex, retry_failed)
        rep.failed += problems
        if problems:
            rep.reasons["source missing or changed"] += problems
        return _summarize([rep], state, time.perf_counter() - t0, echo,
                          [warn] if warn else [])
