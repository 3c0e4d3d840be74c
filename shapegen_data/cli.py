"""The `shapegen` command line (CONTRACT.md). Thin: parses, calls the library, prints.

torch is imported only by the commands that train or evaluate a network (sdfnet/), bpy only
by the render worker's own process, so `shapegen build` never loads either. Each command
imports its library modules in its own body, so `shapegen --help`, `--version` and every
command's `--help` load click and nothing of numpy, h5py, trimesh, torch or bpy; this module
imports only `errors` and the config dataclasses (config.py, sdfnet/config.py) from the
package at start (tests/test_cli.py checks it).

The options that set a config value (`build`'s, `render`'s, `train`'s) are made from the config
dataclasses' fields: type, choices, default and help text (the field's ``doc``) come from the
field, so each default is written once, in the dataclass.

Exit status: 0 success; 1 the job ran but something failed or a check found a problem;
2 bad usage or bad input. Every failure prints a one-line cause.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import os
import sys
import types
import typing
from pathlib import Path

import click

from . import __version__
from .config import BUILD_OPTIONS, BuildConfig, ReportOptions, setting_default, setting_field
from .errors import InputError, ShapegenError
from .sdfnet.config import TrainConfig


def _exit_codes(fn):
    """Turn library errors into the contract's exit codes with a one-line cause."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            code = fn(*args, **kwargs)
            sys.stdout.flush()  # a closed pipe shows here, inside the handlers below
        except InputError as e:
            click.echo(f"shapegen: error: {e}", err=True)
            sys.exit(2)
        except ShapegenError as e:
            click.echo(f"shapegen: failed: {e}", err=True)
            if getattr(e, "exit_now", False):  # e.g. a dead Ray cluster: its client's exit
                sys.stderr.flush()             # handlers would wait on it, so skip them
                sys.stdout.flush()
                os._exit(1)
            sys.exit(1)
        except KeyboardInterrupt:
            click.echo("shapegen: interrupted; finished shards are kept, rerun to resume",
                       err=True)
            sys.exit(130)
        except (click.exceptions.Exit, click.ClickException, SystemExit):
            raise
        except BrokenPipeError:  # the reader went away (`| head`): not an error of ours
            devnull = os.open(os.devnull, os.O_WRONLY)  # no second error at exit's flush
            os.dup2(devnull, sys.stdout.fileno())
            sys.exit(0)
        except Exception as e:  # noqa: BLE001 - one line for the user; details with -vv
            logging.getLogger("shapegen").debug("unexpected error", exc_info=True)
            click.echo(f"shapegen: failed: {type(e).__name__}: {e} (rerun with -vv for the "
                       f"traceback)", err=True)
            sys.exit(1)
        sys.exit(int(code or 0))

    return wrapper


def _add_options(options):
    """A decorator adding the click ``options`` (decorators), in the order listed."""
    def deco(fn):
        for opt in reversed(options):
            fn = opt(fn)
        return fn
    return deco


def _help(doc: str) -> str:
    """A field's ``doc`` as a help sentence: capitalized, with a full stop."""
    doc = doc.strip()
    return doc[:1].upper() + doc[1:] + ("" if doc.endswith(".") else ".")


def _setting_option(cls: type, path: str, *decls: str, **extra):
    """A click option for the config field at ``path`` of dataclass ``cls`` ('poses.views';
    nested with dots): its type (int, float, str, bool; ``choices`` as a click.Choice, numbers
    by their text), its default (shown) and its help (the field's ``doc``) all from the field.
    ``decls``: the option's names (default ``--<field name>``); ``extra``: what only the
    command line has (a click type for paths, a flag's second name)."""
    f, hint = setting_field(cls, path)
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        hint = next(a for a in typing.get_args(hint) if a is not type(None))  # int | None
    default, meta = setting_default(f), f.metadata
    if not meta.get("doc"):
        raise TypeError(f"{cls.__name__}.{path} has no doc for its --help")
    kw: dict = {"default": default, "show_default": True, "help": _help(meta["doc"])}
    if meta.get("choices"):
        choices = meta["choices"]
        kw["type"] = click.Choice([str(c) for c in choices])
        if default is not None:
            kw["default"] = str(default)
        if hint is not str:  # --dof 2: the field's int, not the text
            kw["callback"] = lambda ctx, param, v: v if v is None else hint(v)
    elif hint is bool:
        if not any("/" in d for d in decls):  # "--amp/--no-amp" makes its own flag pair
            kw["is_flag"] = True
    elif hint in (int, float, str):
        kw["type"] = hint
    else:
        raise TypeError(f"{cls.__name__}.{path}: no command-line form for {hint}")
    kw.update(extra)
    decls = decls or (f"--{path.rpartition('.')[2].replace('_', '-')}",)
    return click.option(*decls, **kw)


def _build_option(name: str, **extra):
    """The option ``--<name>`` of `shapegen build`/`render`, made from the BuildConfig field
    BUILD_OPTIONS[name]; its parameter is named ``name``."""
    return _setting_option(BuildConfig, BUILD_OPTIONS[name], f"--{name.replace('_', '-')}",
                           name, **extra)


def _train_option(name: str, *decls: str, **extra):
    """An option of `shapegen train`, made from the TrainConfig field ``name``."""
    return _setting_option(TrainConfig, name, *(decls or (f"--{name.replace('_', '-')}",)),
                           name, **extra)


def _report_option(name: str, **extra):
    """An option of `shapegen report`, made from the ReportOptions field ``name``."""
    return _setting_option(ReportOptions, name, f"--{name.replace('_', '-')}", name, **extra)


def _given(opts: dict, names) -> dict:
    """The options among ``names`` given on the command line (removed from ``opts``, given or
    not): those left out keep the config's default, or a preset's or profile's value."""
    ctx = click.get_current_context()
    out = {}
    for n in names:
        value = opts.pop(n)
        if ctx.get_parameter_source(n) is not click.core.ParameterSource.DEFAULT:
            out[n] = value
    return out


def _require_dataset(out: Path) -> None:
    from .shards.reader import require_dataset
    require_dataset(out)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="shapegen")
@click.option("-v", "--verbose", count=True, help="More log output (-vv for debug).")
def main(verbose: int) -> None:
    """Build training and test data for single-image 3D shape reconstruction (SDFNet).

    Meshes in (ShapeNetCore.v2, ABC, or a folder), sharded HDF5 datasets out: watertight
    meshes, near-surface signed distances, and Cycles renders (RGB, depth, normals,
    silhouettes) under the Basic and LRBg conditions; then train and evaluate SDFNet on them.
    """
    level = logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    logging.captureWarnings(True)


#: --profile, the same on build and render
_profile_option = click.option(
    "--profile", type=click.Choice(["paper"]), default=None,
    help="paper: every choice of the original at once (original poses and light jitter, fixed "
         "samples, the nearest denoiser, SUN backgrounds required via --backgrounds); "
         "default: the presets with our corrections.")


def _executor_options(fn):
    """The Ray and SLURM options, shared by `build` and `render`."""
    opts = [
        click.option("--ray-render-cpus", type=click.IntRange(min=1), default=None,
                     help="Cores per render actor on a CPU Ray cluster (default: one actor "
                          "per node using all its cores)."),
        click.option("--ray-window", type=click.IntRange(min=1), default=None,
                     help="Geometry units in flight on the Ray cluster at most (default: 2 "
                          "per CPU of the live cluster)."),
        click.option("--slurm-partition", default=None,
                     help="SLURM partition (--executor slurm)."),
        click.option("--slurm-gpus", type=click.IntRange(min=0), default=0, show_default=True,
                     help="GPUs per SLURM array task."),
        click.option("--slurm-cpus", type=click.IntRange(min=1), default=8, show_default=True,
                     help="CPUs per SLURM array task."),
        click.option("--slurm-mem-gb", type=click.IntRange(min=1), default=32,
                     show_default=True, help="Memory per SLURM array task (GB)."),
        click.option("--slurm-time-min", type=click.IntRange(min=1), default=240,
                     show_default=True, help="Time limit per SLURM array task (minutes)."),
        click.option("--slurm-array-parallelism", type=click.IntRange(min=1), default=256,
                     show_default=True, help="At most this many array tasks run at once (per "
                                             "array, where a stage needs several)."),
        click.option("--slurm-max-array-size", type=click.IntRange(min=1), default=None,
                     help="Tasks per SLURM array at most (default: "
                          "SHAPEGEN_SLURM_MAX_ARRAY_SIZE, else the cluster's MaxArraySize "
                          "from `scontrol show config`, else 1001)."),
        click.option("--slurm-cluster", type=click.Choice(["auto", "slurm", "local"]),
                     default="auto", show_default=True,
                     help="local: run the array tasks as processes on this machine (to try "
                          "a SLURM set-up without a cluster)."),
    ]
    return _add_options(opts)(fn)


def _pop_executor_options(opts: dict) -> dict | None:
    """The chosen executor's own options out of the parsed command line (removed from it)."""
    slurm = {k: opts.pop(k) for k in list(opts) if k.startswith("slurm_")}
    cluster = slurm.pop("slurm_cluster")
    slurm["cluster"] = None if cluster == "auto" else cluster
    ray = {"render_cpus": opts.pop("ray_render_cpus"), "window": opts.pop("ray_window")}
    return {"slurm": slurm, "ray": ray}.get(opts["executor"])


# --------------------------------------------------------------------------- build / render
@main.command()
@click.argument("root", type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path),
              help="Dataset folder to write (created; reruns resume).")
@click.option("--source", type=click.Choice(["shapenet", "abc", "folder", "objaverse"]),
              default="shapenet", show_default=True, help="Layout of ROOT.")
@click.option("--categories", type=click.Path(path_type=Path), default=None,
              help="objaverse: an LVIS-style category file {category: [uid, ...]} (Objaverse's "
                   "lvis-annotations.json); only the objects it names are built.")
@click.option("--split", "split", default=None,
              help="Split file (JSON) or preset name; default: the source's preset.")
@click.option("--subset", type=click.Choice(["train", "val", "test", "all"]), default="all",
              show_default=True, help="Which subset of the split to build.")
@click.option("--scene", "scenes", multiple=True,
              help="Scene preset name (basic, lrbg, abc-basic, abc-lrbg) or TOML file; "
                   "repeatable. Default: basic and lrbg.")
@_build_option("dof")
@_build_option("pose_mode")
@_build_option("views")
@_build_option("resolution")
@click.option("--samples", type=int, default=None, help="Cycles samples (default: the scene's).")
@click.option("--backgrounds", type=click.Path(path_type=Path), default=None,
              help="Folder of background photos (SUN397-style); default: the bundled ones.")
@_profile_option
@_build_option("sdf_points")
@_build_option("surface_points")
@_build_option("iou_points")
@_build_option("grid_resolution")
@_build_option("sdf_layout")
@_build_option("watertight_offset")
@_build_option("shard_size")
@_build_option("workers")
@click.option("--executor", type=click.Choice(["local", "ray", "slurm"]), default="local",
              show_default=True, help="Who runs the work: this machine, a Ray cluster, or "
                                      "SLURM array jobs.")
@click.option("--limit", type=int, default=None, help="Build at most N objects.")
@_build_option("seed")
@click.option("--stages", default="geometry,render", show_default=True,
              help="Comma-separated stages to run: geometry, render.")
@_build_option("device")
@click.option("--ray-address", default=None, help="Ray cluster to join (or RAY_ADDRESS).")
@click.option("--merge-only", is_flag=True,
              help="Only merge the shards of finished SLURM tasks into the index.")
@click.option("--retry-failed", is_flag=True,
              help="Try again the objects whose failures are remembered (input failures, "
                   "and crashes that reached 3 attempts).")
@_executor_options
@_exit_codes
def build(root, out, **opts):
    """Build a dataset from the meshes under ROOT into OUT (geometry, renders, shards).

    Sources -> split -> geometry (watertight mesh, SDF, surface and IoU points) -> render
    (one set per scene) -> HDF5 shards -> OUT/index.sqlite. Failures go to OUT/failures.jsonl and
    the build goes on; a rerun resumes and skips what is done.
    """
    from .config import build_config
    from .pipeline.build import build_dataset

    cfg = build_config(opts["profile"], **_given(opts, BUILD_OPTIONS))
    options = _pop_executor_options(opts)
    return build_dataset(root, out, cfg, executor_options=options, echo=click.echo, **opts)


@main.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--scene", required=True, help="Scene preset name or TOML file.")
@click.option("--name", default=None, help="Name of the new render set (default: the scene's).")
@click.option("--subset", type=click.Choice(["train", "val", "test", "all"]), default="all",
              show_default=True, help="Which subset of the dataset's split to render.")
@click.option("--samples", type=int, default=None, help="Cycles samples (default: the scene's).")
@click.option("--backgrounds", type=click.Path(path_type=Path), default=None,
              help="Folder of background photos (SUN397-style); default: the bundled ones.")
@_profile_option
@_build_option("workers")
@_build_option("device")
@click.option("--executor", type=click.Choice(["local", "ray", "slurm"]), default="local",
              show_default=True, help="Who runs the work: this machine, a Ray cluster, or "
                                      "SLURM array jobs.")
@click.option("--ray-address", default=None, help="Ray cluster to join (or RAY_ADDRESS).")
@click.option("--retry-failed", is_flag=True,
              help="Try again the objects whose render failures are remembered.")
@_executor_options
@_exit_codes
def render(out, **opts):
    """(Re)render an existing dataset with a scene, reusing its geometry and poses."""
    from .config import build_config
    from .pipeline import render_dataset

    # how this machine runs it (workers, device); what is rendered comes from the dataset
    machine = build_config(**_given(opts, ("workers", "device")))
    options = _pop_executor_options(opts)
    return render_dataset(out, machine, executor_options=options, echo=click.echo, **opts)


# --------------------------------------------------------------------------- checks
@main.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--pixels", type=int, default=2000, show_default=True,
              help="Depth pixels per view back-projected onto the mesh.")
@click.option("--workers", type=int, default=0,
              help="Processes checking shards in parallel (0: one per core).")
@_exit_codes
def verify(out, pixels, workers):
    """Check a dataset: checksums, schema, shapes, NaNs, mask vs depth, depth vs mesh."""
    from .shards.verify import print_report, verify_report

    _require_dataset(out)
    if workers < 0:
        raise InputError(f"--workers {workers}: expected 0 (one per core) or more")
    if workers == 0:
        from .pipeline.executors import cpu_count
        workers = cpu_count()
    return print_report(out, verify_report(out, pixels=pixels, workers=workers), click.echo)


@main.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--uid", default=None, help="Show one object.")
@click.option("--preview", type=click.Path(path_type=Path), default=None,
              help="Write a contact sheet PNG (RGB, depth, normals, mask).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@click.option("--index", "as_index", is_flag=True,
              help="Print the whole index as one JSON object (the form of schema 1's index).")
@_exit_codes
def inspect(out, uid, preview, as_json, as_index):
    """Counts per split and category, sizes and failures of a dataset."""
    from .shards.inspect import inspect_dataset

    _require_dataset(out)
    if as_index and (uid or preview):
        raise InputError("--index prints the whole index; it takes no --uid or --preview")
    return inspect_dataset(out, uid=uid, preview=preview, as_json=as_json, as_index=as_index,
                           echo=click.echo)


@main.command()
@click.argument("out", type=click.Path(path_type=Path))
@_exit_codes
def migrate(out):
    """Convert a dataset of schema shapegen/1 (a JSON index) to shapegen/2 (index.sqlite),
    once, atomically; the old index file is kept beside it, renamed with the suffix
    .schema1."""
    from .shards.index import DatasetState
    _require_dataset(out)
    with DatasetState(out, create=False) as st:  # under the lock; opening converts
        converted = st.migrated
    click.echo(f"migrate: {out} " + ("converted to shapegen/2 (index.sqlite)" if converted
                                     else "is already shapegen/2"))
    return 0


@main.command()
@click.argument("root", type=click.Path(path_type=Path))
@click.option("--source", type=click.Choice(["shapenet", "abc", "objaverse"]), required=True)
@click.option("--preset", required=True,
              help="Split preset: shapenet-13-42, abc-30k, objaverse-counts, or your own .toml "
                   "(a copy of one in splits/).")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Split file.")
@click.option("--categories", type=click.Path(path_type=Path), default=None,
              help="objaverse: an LVIS-style category file {category: [uid, ...]}.")
@_exit_codes
def split(root, source, preset, out, categories):
    """Write a split file (the original project's JSON form) for the models under ROOT."""
    from .sources import discover
    from .splits import make_split, write_split

    records = discover(root, source, categories)
    s = make_split(records, preset)
    write_split(s, out)
    counts = {k: sum(len(v) for v in s[k].values()) for k in s}
    click.echo(f"split: {len(records)} models -> train {counts['train']}, val {counts['val']}, "
               f"test {counts['test']}; wrote {out}")


# --------------------------------------------------------------------------- evaluation
@main.command()
@click.argument("pred_mesh", type=click.Path(path_type=Path))
@click.argument("gt_mesh", type=click.Path(path_type=Path))
@click.option("--pred-points", type=int, default=None,
              help="Points sampled on the prediction (default: 300000 paper, 100000 occnet).")
@click.option("--gt-points", type=int, default=100_000, show_default=True)
@click.option("--thresholds", default=None,
              help="F-score thresholds in %% of the unit side, comma-separated.")
@click.option("--convention", type=click.Choice(["paper", "occnet"]), default="paper",
              show_default=True,
              help="paper: SDFNet's (CD without the 0.5 factor, IoU on the original's "
                   "strata of the ground truth's signed distances); occnet: Occupancy "
                   "Networks' (CD-L1 with the 0.5 factor, uniform IoU, 100000 points).")
@click.option("--iou-points", type=int, default=100_000, show_default=True,
              help="Points for the uniform IoU (the strata are the original's 32768).")
@click.option("--normalize", is_flag=True,
              help="Put both meshes in the ground truth's normalized frame first "
                   "(bounding-box centre at the origin, longest side 1).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@_exit_codes
def metrics(pred_mesh, gt_mesh, as_json, **opts):
    """Chamfer distance, normal consistency, F-scores and IoU of PRED_MESH against GT_MESH."""
    from .eval.cli import metrics_command

    return metrics_command(pred_mesh, gt_mesh, as_json=as_json, echo=click.echo, **opts)


@main.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--samples", default="10000,100000", show_default=True,
              help="Point counts N, comma-separated.")
@click.option("--plot", type=click.Path(path_type=Path), default=None)
@click.option("--limit", type=int, default=None, help="At most N objects.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--json", "as_json", is_flag=True)
@_exit_codes
def floor(out, as_json, **opts):
    """The sampling floor: each surface scored against a second sampling of itself."""
    from .eval.cli import floor_command

    return floor_command(out, as_json=as_json, echo=click.echo, **opts)


# --------------------------------------------------------------------------- trainer
@main.group()
def train() -> None:
    """Train the bundled models (2.5D estimator, SDFNet) on a dataset's shards."""


_common_train = [
    click.argument("out", type=click.Path(path_type=Path)),
    click.option("--renders", required=True, help="Render set to train on (e.g. lrbg)."),
    click.option("--out", "run_dir", required=True, type=click.Path(path_type=Path),
                 help="Run directory (checkpoint.pt, best.pt, log.jsonl); resumes if present."),
    click.option("--preset", type=click.Choice(["paper", "small"]), default=None,
                 help="paper (the default): the original's regime; small: batch 8, 1000 "
                      "steps, validation every 500 steps on 64 objects x 2048 points. "
                      "Options given explicitly win."),
    *[_train_option(n) for n in ("subset", "steps", "epochs", "batch_size", "device",
                                 "workers", "seed", "threads")],
    _train_option("amp", "--amp/--no-amp"),
    *[_train_option(n) for n in ("image_size", "lr", "log_every", "val_every", "val_objects",
                                 "val_points", "checkpoint_every")],
]

#: `train sdfnet`'s own options that set a TrainConfig value
_sdfnet_train = [
    _train_option("input_kind", "--input"),
    _train_option("coords"),
    _train_option("rep"),
]


def _train_settings(opts: dict) -> dict:
    """The parsed `train` options with the TrainConfig settings left out where not given
    on the command line (a preset's value or TrainConfig's default applies)."""
    names = [f.name for f in dataclasses.fields(TrainConfig) if f.name in opts]
    given = _given(opts, names)  # first: it takes the settings out of opts
    return {**opts, **given}


@train.command("estimator")
@_add_options(_common_train)
@_exit_codes
def train_estimator(out, **opts):
    """Train the 2.5D sketch estimator (RGB -> depth and normals, MSE)."""
    from .sdfnet.cli import train_estimator_command

    return train_estimator_command(out, echo=click.echo, **_train_settings(opts))


@train.command("sdfnet")
@_add_options(_common_train)
@_add_options(_sdfnet_train)
@_train_option("estimator", type=click.Path(path_type=Path))
@_train_option("points")
@_train_option("depth_8bit", "--depth-8bit/--depth-float")
@_exit_codes
def train_sdfnet(out, **opts):
    """Train SDFNet (or the OccNet VC baseline with --rep occ)."""
    from .sdfnet.cli import train_sdfnet_command

    return train_sdfnet_command(out, echo=click.echo, **_train_settings(opts))


@main.command("eval")
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--checkpoint", default=None, type=click.Path(path_type=Path),
              help="Run directory (its best.pt; checkpoint.pt with --last) or a .pt file.")
@click.option("--last", is_flag=True, help="Use the run's last checkpoint, not best.pt.")
@click.option("--oracle", is_flag=True,
              help="No network: the exact signed distance of each watertight mesh, through "
                   "the same grid, marching cubes and scoring (the reconstruction floor).")
@click.option("--coords", type=click.Choice(["oc", "2dof", "3dof"]), default=None,
              help="Frame (default: the run's; oc for --oracle).")
@click.option("--renders", default=None, help="Render set to test on (default: the run's).")
@click.option("--subset", default="test", show_default=True)
@click.option("--resolution", type=int, default=64, show_default=True,
              help="Grid cells a side over the box of side 1.7 (the original's 64).")
@click.option("--coarse", type=int, default=None,
              help="Extraction. Default: SDF (networks and --oracle alike) on every grid "
                   "node, as the original; occupancy by the original's MISE from 16 cells. "
                   "0: every node. N: coarse to fine from N cells; for SDF it refines every "
                   "cell with a corner within sqrt(3) x the cell's side of the surface "
                   "level, which gives the dense mesh exactly for an exact distance (the "
                   "oracle) and for any network whose values change by at most 1 per unit "
                   "of length (a steeper dip inside a cell can be missed); for occupancy, "
                   "where values straddle the level.")
@click.option("--convention", type=click.Choice(["paper", "occnet"]), default="paper",
              show_default=True)
@click.option("--limit", type=int, default=None)
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto")
@click.option("--write-meshes", type=click.Path(path_type=Path), default=None,
              help="Folder for predicted meshes and side-by-side PNGs.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--pred-points", type=int, default=None,
              help="Points sampled on each predicted mesh (default: 300000 paper, 100000 "
                   "occnet).")
@click.option("--iou-points", type=int, default=100_000, show_default=True,
              help="Points for the occnet convention's uniform IoU.")
@click.option("--report", type=click.Path(path_type=Path), default=None,
              help="Also write a JSON file with the means per category and seen/unseen class.")
@click.option("--json", "as_json", is_flag=True)
@_exit_codes
def eval_(out, as_json, **opts):
    """Reconstruct each test object from one view and score it against its ground truth."""
    from .sdfnet.cli import eval_command

    return eval_command(out, as_json=as_json, echo=click.echo, **opts)


# --------------------------------------------------------------------------- report / export
@main.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--out", "dest", required=True, type=click.Path(path_type=Path),
              help="Folder for the site (index.html and the rest; opens from disk).")
@click.option("--workers", type=int, default=0, help="Worker processes (0: one per core).")
@_report_option("tile")
@_report_option("mesh_faces")
@_report_option("points")
@_report_option("page_size")
@click.option("--no-source", is_flag=True, help="Leave the source meshes out of the 3D view.")
@_report_option("objects", type=click.IntRange(min=0))
@_exit_codes
def report(out, dest, workers, tile, mesh_faces, points, page_size, no_source, objects):
    """Write a static HTML site of dataset OUT: overview, failures, shard listings and a page
    per object (every view of each scene, a 3D view of the watertight and source meshes)."""
    from .report import ReportOptions, write_report

    _require_dataset(out)
    opts = ReportOptions(tile=tile, mesh_faces=mesh_faces, points=points, page_size=page_size,
                         source=not no_source, objects=objects)
    return write_report(out, dest, workers=workers, options=opts, echo=click.echo)


@main.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--layout", type=click.Choice(["sdfnet-original"]), required=True,
              help="sdfnet-original: the files the original SDFNet code reads.")
@click.option("--scene", required=True, help="Render set to export (e.g. lrbg).")
@click.option("--out", "dest", required=True, type=click.Path(path_type=Path),
              help="Folder to write.")
@click.option("--subset", type=click.Choice(["train", "val", "test", "all"]), default="all",
              show_default=True)
@click.option("--workers", type=int, default=0, help="Worker processes (0: one per core).")
@_exit_codes
def export(out, layout, scene, dest, subset, workers):
    """Write one render set and the geometry of OUT in another code's on-disk layout; objects
    whose geometry or render failed are left out and listed in DIR/excluded.json."""
    from .export import export_sdfnet_original

    _require_dataset(out)
    return export_sdfnet_original(out, dest, scene, subset=subset, workers=workers,
                                  echo=click.echo)


# --------------------------------------------------------------------------- demo
@main.command()
@click.option("--out", type=click.Path(path_type=Path), default=Path("demo_out"),
              show_default=True)
@_exit_codes
def demo(out):
    """Run the pipeline on the bundled sample meshes and photos."""
    from .pipeline.demo import run_demo

    return run_demo(out, echo=click.echo)


if __name__ == "__main__":  # pragma: no cover
    main()
