"""`--executor slurm`: one SLURM array task per shard, through submitit (an optional extra).

Each array task writes its shard with `write_unit`, with the stage and settings its unit
carries (rendering with its own persistent Blender worker), and saves its `UnitResult`
beside the dataset (``OUT/.units/``); the driver merges the results as the tasks finish.
If the driver is gone before they do, `shapegen build --merge-only` merges what finished; a
rerun submits only the shards that are still missing.
Tests use submitit's local executor (``cluster="local"``), which runs the same tasks as local
processes.

A stage of more units than the cluster's ``MaxArraySize`` goes out as several arrays of at
most that many tasks (SLURM refuses a larger one); each array is recorded, one JSON line, in
``OUT/logs/slurm/arrays.jsonl`` (stage, job id, its shards) for `scancel` and `sacct`. The
results do not depend on the array that made them, so `--merge-only` merges the finished
tasks of every array.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import subprocess
import time
from pathlib import Path
from ..errors import InputError
from .units import (OnObject, OnResult, UnitResult, UnitSpec, compute_unit_geometry,
                    render_unit_alone, result_path, same_settings_runs, save_result,
                    write_unit)

log = logging.getLogger(__name__)

#: SLURM's own default MaxArraySize (array indices 0 to 1000).
DEFAULT_MAX_ARRAY_SIZE = 1001
#: Overrides the cluster's MaxArraySize (and --slurm-max-array-size's default).
MAX_ARRAY_ENV = "SHAPEGEN_SLURM_MAX_ARRAY_SIZE"


def parse_max_array_size(config_text: str) -> int | None:
    """MaxArraySize from the text of `scontrol show config` (``MaxArraySize = 1001``), or
    None when the text has no such line."""
    m = re.search(r"^\s*MaxArraySize\s*=\s*(\d+)\s*$", config_text, re.MULTILINE)
    return int(m.group(1)) if m and int(m.group(1)) >= 1 else None


def cluster_max_array_size() -> int:
    """The cluster's MaxArraySize as `scontrol show config` gives it; DEFAULT_MAX_ARRAY_SIZE
    where scontrol is absent, fails or does not say."""
    exe = shutil.which("scontrol")
    if exe is None:
        return DEFAULT_MAX_ARRAY_SIZE
    try:
        r = subprocess.run([exe, "show", "config"], capture_output=True, text=True,
                           timeout=30)
    except (OSError, subprocess.SubprocessError) as e:
        log.warning("scontrol show config: %s; arrays of at most %d tasks", e,
                    DEFAULT_MAX_ARRAY_SIZE)
        return DEFAULT_MAX_ARRAY_SIZE
    return parse_max_array_size(r.stdout) or DEFAULT_MAX_ARRAY_SIZE


def env_max_array_size() -> int | None:
    """SHAPEGEN_SLURM_MAX_ARRAY_SIZE as a number, None when unset; InputError when it is not a
    positive whole number."""
    text = os.environ.get(MAX_ARRAY_ENV, "").strip()
    if not text:
        return None
    if not text.isdigit() or int(text) < 1:
        raise InputError(f"{MAX_ARRAY_ENV}={text!r}: expected a positive whole number of "
                         f"tasks per SLURM array")
    return int(text)


def split_arrays(units: list, size: int) -> list[list]:
    """``units`` in order, cut into consecutive arrays of at most ``size``."""
    return [units[i:i + size] for i in range(0, len(units), size)]


def slurm_unit_task(spec: UnitSpec) -> UnitResult:
    """Body of one array task: the unit's shard, then its result saved for the merge."""
    if spec.stage.kind == "geometry":
        res = write_unit(spec, compute_unit_geometry(spec))
    else:
        res = render_unit_alone(spec, f"{spec.stage.name}-{Path(spec.shard_path).stem}")
    save_result(spec.out, res)
    return res


def _record_array(out: Path, stage_name: str, jobs: list, units: list[UnitSpec]) -> None:
    """One line of OUT/logs/slurm/arrays.jsonl: the array's stage, its job id (the first
    task's, "<array>_0" on SLURM) and each task's job id and shard, appended."""
    path = out / "logs" / "slurm" / "arrays.jsonl"
    path.parent.mkdir(parents=True, exist_ok=True)
    line = json.dumps({"stage": stage_name, "job": str(jobs[0].job_id) if jobs else "",
                       "tasks": [[str(j.job_id), u.shard_path] for j, u in zip(jobs, units)]})
    with open(path, "a") as f:
        f.write(line + "\n")


class SlurmExecutor:
    """Submit units as a SLURM job array (or, with cluster="local", as local processes)."""

    def __init__(self, *, slurm_partition: str | None = None,
                 slurm_gpus: int = 0, slurm_cpus: int = 8, slurm_mem_gb: int = 32,
                 slurm_time_min: int = 240, slurm_array_parallelism: int = 256,
                 slurm_max_array_size: int | None = None,
                 cluster: str | None = None, poll_s: float = 2.0):
        """``slurm_max_array_size``: tasks per array at most (default: SHAPEGEN_SLURM_MAX_
        ARRAY_SIZE, else the cluster's MaxArraySize, else 1001)."""
        try:
            import submitit
        except ImportError as e:  # pragma: no cover - depends on the install
            raise InputError("--executor slurm needs submitit: pip install "
                             "'shapegen[slurm]'") from e
        self.submitit = submitit
        self.params = dict(timeout_min=slurm_time_min, mem_gb=slurm_mem_gb,
                           cpus_per_task=slurm_cpus, slurm_array_parallelism=
                           slurm_array_parallelism)
        if slurm_gpus:
            self.params["gpus_per_node"] = slurm_gpus
        if slurm_partition:
            self.params["slurm_partition"] = slurm_partition
        self.cluster = cluster
        self.poll_s = poll_s
        self.max_array_size = slurm_max_array_size or env_max_array_size()

    def run(self, units: list[UnitSpec], on_result: OnResult,
            on_object: OnObject | None = None) -> None:
        for spec in units:  # a stale result of an earlier try must not be merged again
            result_path(spec.out, spec.shard_path).unlink(missing_ok=True)
        pending: dict = {}
        for run in same_settings_runs(units):
            pending.update(self._submit(run))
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
                if on_object is not None:  # a task's objects are known only when it is back
                    for o in spec.objects:
                        on_object(o.uid, o.uid in res.done)
                on_result(spec, res)
                result_path(spec.out, spec.shard_path).unlink(missing_ok=True)

    def _submit(self, units: list[UnitSpec]) -> dict:
        """Submit units of one stage as arrays of at most the cluster's size, each recorded
        in OUT/logs/slurm/arrays.jsonl; -> {job: unit}."""
        out, stage = Path(units[0].out), units[0].stage
        ex = self.submitit.AutoExecutor(folder=out / "logs" / "slurm" / "%j",
                                        cluster=self.cluster)
        params = dict(self.params)
        if ex.cluster != "slurm":  # submitit's local executor knows no slurm_* keys
            params = {k: v for k, v in params.items() if not k.startswith("slurm_")}
        ex.update_parameters(name=f"shapegen-{stage.index_name.replace(':', '-')}", **params)
        size = self.max_array_size or (cluster_max_array_size() if ex.cluster == "slurm"
                                       else DEFAULT_MAX_ARRAY_SIZE)
        submitted = {}
        arrays = split_arrays(units, size)
        for k, part in enumerate(arrays):
            with ex.batch():
                jobs = [ex.submit(slurm_unit_task, spec) for spec in part]
            submitted.update(zip(jobs, part))
            _record_array(out, stage.index_name, jobs, part)
            log.info("submitted array %d of %d: %d %s tasks (job %s)", k + 1, len(arrays),
                     len(jobs), ex.cluster, jobs[0].job_id if jobs else "-")
        return submitted

    def close(self) -> None:
        pass

    def __enter__(self) -> "SlurmExecutor":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["SlurmExecutor", "slurm_unit_task", "parse_max_array_size", "split_arrays",
           "cluster_max_array_size", "DEFAULT_MAX_ARRAY_SIZE"]
