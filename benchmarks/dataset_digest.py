"""Digest of a built dataset's content, to show that a change leaves the outputs byte-identical.

Every HDF5 dataset's dtype, shape and bytes, every attribute, and the index's tables are
hashed; values that record when or how long something ran (timings, dates, host names) are
left out, since two builds of the same input differ there and nowhere else. Prints one
digest per shard file and per index table, then the whole dataset's.

    .venv/bin/python benchmarks/dataset_digest.py --build OUT     # builds the sample dataset
    .venv/bin/python benchmarks/dataset_digest.py OUT             # an existing dataset
    .venv/bin/python benchmarks/dataset_digest.py A B             # compares two datasets

The sample build: the packaged ShapeNet sample tree, geometry at a 64^3 grid with 20,000
points, and the basic and lrbg scenes at 3 views, 48 px, 2 samples.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import shutil
import sqlite3
import sys
import tempfile
from pathlib import Path

import h5py
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

#: Keys whose values record a run, not its result.
VOLATILE = re.compile(r"(^_run$|timing|seconds|time|date|created|host|elapsed|pid|started|finished"
                      r"|duration|mtime|source_stat)", re.I)


def _clean(value):
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in sorted(value.items()) if not VOLATILE.search(k)}
    if isinstance(value, list):
        return [_clean(v) for v in value]
    return value


def _attr(value) -> str:
    if isinstance(value, bytes):
        value = value.decode()
    if isinstance(value, str):
        try:
            return json.dumps(_clean(json.loads(value)), sort_keys=True)
        except ValueError:
            return value
    return repr(np.asarray(value).tolist())


#: Attribute names left out on request (``--ignore-attr``): a change that adds a mark on
#: purpose can still be shown to leave everything else as it was.
IGNORED: set[str] = set()


def h5_digest(path: Path) -> str:
    h = hashlib.sha256()
    with h5py.File(path, "r") as f:
        items = []
        f.visititems(lambda name, obj: items.append((name, obj)))
        for name, obj in [("/", f)] + sorted(items, key=lambda t: t[0]):
            h.update(name.encode())
            for k in sorted(obj.attrs):
                if not VOLATILE.search(k) and k not in IGNORED:
                    h.update(f"{k}={_attr(obj.attrs[k])}".encode())
            if isinstance(obj, h5py.Dataset):
                arr = obj[()]
                h.update(f"{arr.dtype.str}{arr.shape}".encode())
                h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()


def index_digests(path: Path) -> dict[str, str]:
    out = {}
    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        tables = [r[0] for r in con.execute(
            "SELECT name FROM sqlite_master WHERE type='table' ORDER BY name")]
        for t in tables:
            cols = [r[1] for r in con.execute(f"PRAGMA table_info({t})")]
            rows = []
            for row in con.execute(f"SELECT * FROM {t} ORDER BY 1, 2" if len(cols) > 1
                                   else f"SELECT * FROM {t} ORDER BY 1"):
                rec = dict(zip(cols, row))
                if t == "meta" and VOLATILE.search(str(rec.get("key", ""))):
                    continue
                if t == "shards":
                    rec.pop("bytes", None)  # file sizes follow HDF5's allocation, not content
                for k, v in list(rec.items()):
                    if isinstance(v, str) and v[:1] in "[{":
                        try:
                            v = _clean(json.loads(v))
                            if t == "shards" and isinstance(v, dict):
                                v = {k2: v2 for k2, v2 in v.items()
                                     if k2 not in ("sha256", "bytes", "size")}
                            rec[k] = v
                        except ValueError:
                            pass
                rows.append(rec)
            out[f"index:{t}"] = hashlib.sha256(
                json.dumps(rows, sort_keys=True, default=str).encode()).hexdigest()
    finally:
        con.close()
    return out


def digest(out: Path) -> dict[str, str]:
    parts = {}
    for p in sorted(out.rglob("*.h5")):
        parts[str(p.relative_to(out))] = h5_digest(p)
    idx = out / "index.sqlite"
    if idx.exists():
        parts.update(index_digests(idx))
    whole = hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()
    parts["dataset"] = whole
    return parts


#: The sample inputs are copied here first, so builds from two checkouts record the same
#: source paths.
SAMPLES_COPY = Path(tempfile.gettempdir()) / "shapegen-digest-samples"


def build_sample(out: Path) -> None:
    from shapegen_data.cli import main
    shutil.rmtree(SAMPLES_COPY, ignore_errors=True)
    shutil.copytree(REPO / "shapegen_data" / "samples", SAMPLES_COPY)
    tree = SAMPLES_COPY / "shapenet" / "ShapeNetCore.v2"
    args = ["build", str(tree), "--source", "shapenet", "--out", str(out),
            "--scene", "basic", "--scene", "lrbg", "--views", "3", "--resolution", "48",
            "--samples", "2", "--grid-resolution", "64", "--sdf-points", "20000",
            "--surface-points", "20000", "--iou-points", "20000",
            "--backgrounds", str(SAMPLES_COPY / "backgrounds")]
    try:
        main(args, standalone_mode=False)
    except SystemExit as e:
        if e.code:
            raise


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("datasets", nargs="*", type=Path)
    ap.add_argument("--build", type=Path, help="build the sample dataset here first")
    ap.add_argument("--ignore-attr", action="append", default=[],
                    help="an HDF5 attribute name to leave out (repeatable)")
    a = ap.parse_args()
    IGNORED.update(a.ignore_attr)
    if a.build:
        build_sample(a.build)
        a.datasets.insert(0, a.build)
    digests = [digest(d) for d in a.datasets]
    for d, dg in zip(a.datasets, digests):
        print(f"# {d}")
        for k, v in dg.items():
            print(f"{v[:16]}  {k}")
    if len(digests) == 2:
        diff = sorted(k for k in set(digests[0]) | set(digests[1])
                      if digests[0].get(k) != digests[1].get(k))
        print("identical" if not diff else "differ: " + ", ".join(diff))
        return 0 if not diff else 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
