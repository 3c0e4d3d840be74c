"""`--executor slurm`: one SLURM array task per shard, through submitit (an optional extra).

Each array task runs `run_unit` for its shard (rendering with its own persistent Blender
worker) and saves its `UnitResult` beside the dataset (``OUT/.units/``); the driver merges the
results as the tasks finish. If the driver is gone before they do, `shapegen build
--merge-only` merges what finished; a rerun submits only the shards that are still missing.
Tests use submitit's local executor (``cluster="local"``), which runs the same tasks as local
processes.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path
from typing import Any, Callable

from ..config import BuildConfig
from ..errors import InputError
from ..fileio import write_json_atomic
from .units import UnitResult, UnitSpec, geometry_results, run_unit

log = logging.getLogger(__name__)

UNITS_DIR = ".units"


def result_path(out: str | Path, shard_path: str) -> Path:
    return Path(out) / UNITS_DIR / (shard_path.replace("/", "__") + ".json")


def load_result(path: Path) -> UnitResult:
    return UnitResult(**json.loads(path.read_text()))


def slurm_unit_task(spec: UnitSpec, render_options: dict | None = None) -> UnitResult:
    """Body of one array task: the unit's shard, then its result saved for the merge."""
    if spec.stage == "geometry":
        res = run_unit(spec, geometry_results(spec.objects, spec.config))
    else:
        from .executors import make_render_workers, render_unit_results
        workers = make_render_workers(spec.scene, spec.config, spec.out,
                                      f"{spec.scene_name}-{Path(spec.shard_path).stem}",
                                      spec.backgrounds, render_options)
        try:
            res = run_unit(spec, render_unit_results(spec, workers))
        finally:
            for w in workers:
                w.close()
    path = result_path(spec.out, spec.shard_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, dataclasses.asdict(res))
    return res


class SlurmExecutor:
    """Submit units as a SLURM job array (or, with cluster="local", as local processes)."""

    def __init__(self, cfg: BuildConfig, *, slurm_partition: str | None = None,
                 slurm_gpus: int = 0, slurm_cpus: int = 8, slurm_mem_gb: int = 32,
                 slurm_time_min: int = 240, slurm_array_parallelism: int = 256,
                 cluster: str | None = None, render_options: dict | None = None,
                 poll_s: float = 2.0, **_: Any):
        try:
            import submitit
        except ImportError as e:  # pragma: no cover - depends on the install
            raise InputError("--executor slurm needs submitit: pip install "
                             "'shapegen[slurm]'") from e
        self.submitit = submitit
        self.cfg = cfg
        self.params = dict(timeout_min=slurm_time_min, mem_gb=slurm_mem_gb,
                           cpus_per_task=slurm_cpus, slurm_array_parallelism=
                           slurm_array_parallelism)
        if slurm_gpus:
            self.params["gpus_per_node"] = slurm_gpus
        if slurm_partition:
            self.params["slurm_partition"] = slurm_partition
        self.cluster = cluster
        self.render_options = render_options or {}
        self.poll_s = poll_s

    def run(self, stage, units: list[UnitSpec], on_object: Callable[[str, bool], None],
            on_unit: Callable[[UnitSpec, UnitResult], None]) -> None:
        out = Path(units[0].out)
        ex = self.submitit.AutoExecutor(folder=out / "logs" / "slurm" / "%j",
                                        cluster=self.cluster)
        params = dict(self.params)
        if ex.cluster != "slurm":  # submitit's local executor knows no slurm_* keys
            params = {k: v for k, v in params.items() if not k.startswith("slurm_")}
        ex.update_parameters(name=f"shapegen-{stage.plan_name.replace(':', '-')}", **params)
        for spec in units:  # a stale result of an earlier try must not be merged again
            result_path(spec.out, spec.shard_path).unlink(missing_ok=True)
        with ex.batch():
            jobs = [ex.submit(slurm_unit_task, spec, self.render_options) for spec in units]
        log.info("submitted %d %s tasks (job %s)", len(jobs), ex.cluster,
                 jobs[0].job_id if jobs else "-")
        pending = dict(zip(jobs, units))
        while pending:
            finished = [j for j in pending if j.done()]
            if not finished:
                time.sleep(self.poll_s)
                continue
            for job in finished:
                spec = pending.pop(job)
                try:
                    res = job.result()
                except Exception as e:  # noqa: BLE001 - a failed or cancelled array task
                    msg = f"slurm task {job.job_id} for {spec.shard_path} failed: " \
                          f"{type(e).__name__}: {str(e).strip().splitlines()[-1][:200]}"
                    res = UnitResult(shard_path=spec.shard_path, entry=None,
                                     failed={o.uid: msg for o in spec.objects},
                                     keys={o.uid: o.key for o in spec.objects},
                             transient=[o.uid for o in spec.objects])
                for o in spec.objects:
                    on_object(o.uid, o.uid in res.done)
                on_unit(spec, res)
                result_path(spec.out, spec.shard_path).unlink(missing_ok=True)

    def close(self) -> None:
        pass

    def __enter__(self) -> "SlurmExecutor":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def merge_pending(state) -> int:
    """Merge the saved results of planned units whose tasks finished; -> units merged."""
    from .build import Stage, merge_unit
    merged = 0
    for plan_name, plan in list(state.index.get("plans", {}).items()):
        kind, _, name = plan_name.partition(":")
        stage = Stage(kind=kind, name=name or "geometry",
                      directory="geometry" if kind == "geometry" else f"renders/{name}",
                      key=plan["key"])
        for unit in list(plan["units"]):
            path = result_path(state.out, unit["path"])
            if not path.is_file():
                continue
            res = load_result(path)
            if res.entry is not None and not (state.out / res.shard_path).is_file():
                continue
            merge_unit(state, stage, res)
            path.unlink(missing_ok=True)
            merged += 1
    return merged
