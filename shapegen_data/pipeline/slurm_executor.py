"""`--executor slurm`: one SLURM array task per shard, through submitit (an optional extra).

Each array task runs `run_unit` for its shard (rendering with its own persistent Blender
worker) and saves its `UnitResult` beside the dataset (``OUT/.units/``); the driver merges the
results as the tasks finish. If the driver is gone before they do, `shapegen build
--merge-only` merges what finished; a rerun submits only the shards that are still missing.
Tests use submitit's local executor (``cluster="local"``), which runs the same tasks as local
processes.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Callable

from ..config import BuildConfig
from ..errors import InputError
from .stage import Stage
from .units import (UnitResult, UnitSpec, geometry_results, result_path, run_render_unit,
                    run_unit, save_result)

log = logging.getLogger(__name__)


def slurm_unit_task(spec: UnitSpec) -> UnitResult:
    """Body of one array task: the unit's shard, then its result saved for the merge."""
    if spec.stage.kind == "geometry":
        res = run_unit(spec, geometry_results(spec.objects, spec.config))
    else:
        res = run_render_unit(spec, f"{spec.stage.name}-{Path(spec.shard_path).stem}")
    save_result(spec.out, res)
    return res


class SlurmExecutor:
    """Submit units as a SLURM job array (or, with cluster="local", as local processes)."""

    def __init__(self, cfg: BuildConfig, *, slurm_partition: str | None = None,
                 slurm_gpus: int = 0, slurm_cpus: int = 8, slurm_mem_gb: int = 32,
                 slurm_time_min: int = 240, slurm_array_parallelism: int = 256,
                 cluster: str | None = None, poll_s: float = 2.0):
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
        self.poll_s = poll_s

    def run(self, stage: Stage, units: list[UnitSpec],
            on_object: Callable[[str, bool], None],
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
            jobs = [ex.submit(slurm_unit_task, spec) for spec in units]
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
                    last = (str(e).strip().splitlines() or [""])[-1][:200]
                    res = UnitResult.lost(spec, f"slurm task {job.job_id} for "
                                                f"{spec.shard_path} failed: "
                                                f"{type(e).__name__}: {last}")
                for o in spec.objects:
                    on_object(o.uid, o.uid in res.done)
                on_unit(spec, res)
                result_path(spec.out, spec.shard_path).unlink(missing_ok=True)

    def close(self) -> None:
        pass

    def __enter__(self) -> "SlurmExecutor":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["SlurmExecutor", "slurm_unit_task"]
