"""The dataset's ``index.json``: the one list of shards, objects, render sets and failures.

The index is rewritten atomically after every finished shard, so a build killed at any moment
leaves an index that lists exactly the shards that are whole; ``failures.jsonl`` is rewritten
from the index's failure records at the same time.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..fileio import write_json_atomic, write_text_atomic
from .reader import read_index
from .schema import FAILURES, INDEX, SCHEMA


def empty_index() -> dict:
    return {"schema": SCHEMA, "config": {}, "config_hash": "", "objects": {}, "shards": [],
            "renders": {}, "failures": {}, "plans": {}}


class DatasetState:
    """The index of one dataset being built, held under an exclusive lock on ``OUT/.lock``."""

    def __init__(self, out: str | Path, *, create: bool = True):
        self.out = Path(out)
        if self.out.exists() and not self.out.is_dir():
            raise InputError(f"{self.out}: exists and is not a directory")
        if not create and not (self.out / INDEX).exists():
            raise InputError(f"{self.out}: not a shapegen dataset (no {INDEX})")
        self.out.mkdir(parents=True, exist_ok=True)
        self._lock = open(self.out / ".lock", "w")
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock.close()
            raise InputError(f"{self.out}: another shapegen process is writing this dataset")
        self.index = read_index(self.out) if (self.out / INDEX).exists() else empty_index()
        for k, v in empty_index().items():
            self.index.setdefault(k, v)

    # ----------------------------------------------------------------- objects
    @property
    def objects(self) -> dict[str, dict]:
        return self.index["objects"]

    def shard_entries(self, directory: str) -> list[dict]:
        prefix = directory.rstrip("/") + "/"
        return [s for s in self.index["shards"] if s["path"].startswith(prefix)]

    def next_shard_number(self, directory: str) -> int:
        nums = [int(Path(s["path"]).stem.split("-")[1]) for s in self.shard_entries(directory)]
        for plan in self.index["plans"].values():
            for unit in plan.get("units", []):
                if unit["path"].startswith(directory.rstrip("/") + "/"):
                    nums.append(int(Path(unit["path"]).stem.split("-")[1]))
        return max(nums, default=-1) + 1

    # ----------------------------------------------------------------- plans
    def plan(self, name: str) -> dict | None:
        """The unit plan of stage ``name`` (geometry | render:<scene>) a run left: {key,
        units: [{path, uids}]}, or None."""
        return self.index["plans"].get(name)

    def plans(self) -> list[tuple[str, dict]]:
        """(stage name, plan) of every plan with units still to finish (a copy)."""
        return [(n, {"key": p["key"], "units": [dict(u) for u in p["units"]]})
                for n, p in sorted(self.index["plans"].items())]

    def pending_units(self) -> int:
        return sum(len(p["units"]) for p in self.index["plans"].values())

    def set_plan(self, name: str, key: str, units: list[tuple[str, list[str]]]) -> None:
        """Replace stage ``name``'s plan by ``units``, (shard path, uids) each."""
        self.index["plans"][name] = {"key": key,
                                     "units": [{"path": p, "uids": list(u)} for p, u in units]}

    def finish_unit(self, name: str, shard_path: str) -> None:
        """Strike a finished unit from stage ``name``'s plan (the plan goes when empty)."""
        plan = self.index["plans"].get(name)
        if plan:
            plan["units"] = [u for u in plan["units"] if u["path"] != shard_path]
            if not plan["units"]:
                del self.index["plans"][name]

    # ----------------------------------------------------------------- shards
    def add_shard(self, entry: dict) -> None:
        """List a finished shard (replacing any entry of the same path)."""
        self.index["shards"] = [s for s in self.index["shards"] if s["path"] != entry["path"]]
        self.index["shards"].append(entry)
        self.index["shards"].sort(key=lambda s: s["path"])

    def record_failure(self, uid: str, stage: str, error: str, key: str, *,
                       cls: str = "input", attempts: int = 1, tried_key: str = "") -> None:
        """Remember that ``uid`` failed at ``stage``. ``key`` is the input's stage key while
        the failure is remembered (skipped until the input changes or ``--retry-failed``),
        "" while a later run should try again. ``cls``: "input" (the object's own fault) or
        "transient" (a crash, a hang, a lost worker); ``attempts``: tries so far of the input
        whose stage key is ``tried_key``."""
        if cls not in ("input", "transient"):
            raise ValueError(f"failure class must be input or transient, not {cls!r}")
        self.index["failures"].setdefault(uid, {})[stage] = {
            "error": error, "key": key, "class": cls, "attempts": int(attempts),
            "tried_key": tried_key}

    def clear_failure(self, uid: str, stage: str) -> None:
        f = self.index["failures"].get(uid)
        if f and stage in f:
            del f[stage]
            if not f:
                del self.index["failures"][uid]

    def failure(self, uid: str, stage: str) -> dict | None:
        return self.index["failures"].get(uid, {}).get(stage)

    def collect_garbage(self) -> list[str]:
        """Unlist and delete shards no object points to any more; -> their paths."""
        used = set()
        for o in self.objects.values():
            if o.get("geometry"):
                used.add(o["geometry"])
            used.update(o.get("renders", {}).values())
        dead = [s["path"] for s in self.index["shards"] if s["path"] not in used]
        if dead:
            self.index["shards"] = [s for s in self.index["shards"] if s["path"] in used]
            self.save()
            for p in dead:
                (self.out / p).unlink(missing_ok=True)
        return dead

    # ----------------------------------------------------------------- persistence
    def save(self) -> None:
        """Rewrite index.json and failures.jsonl atomically."""
        write_json_atomic(self.out / INDEX, self.index)
        lines = []
        for uid in sorted(self.index["failures"]):
            for stage, f in sorted(self.index["failures"][uid].items()):
                lines.append(json.dumps({"uid": uid, "stage": stage, "error": f["error"],
                                         "class": f.get("class", "input"),
                                         "attempts": int(f.get("attempts", 1))},
                                        sort_keys=True))
        write_text_atomic(self.out / FAILURES, "".join(line + "\n" for line in lines))

    def close(self) -> None:
        if not self._lock.closed:
            fcntl.flock(self._lock, fcntl.LOCK_UN)
            self._lock.close()

    def __enter__(self) -> "DatasetState":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def remove_stale_temporaries(self) -> None:
        """Delete temporary files that dead processes of this host left (never a listed
        shard, never a file another live process or another node is still writing)."""
        host = socket.gethostname()
        for tmp in self.out.rglob(".*.tmp-*"):
            owner, _, pid = tmp.name.rpartition(".tmp-")[2].rpartition("-")
            if owner != host or not pid.isdigit() or _alive(int(pid)):
                continue
            tmp.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
