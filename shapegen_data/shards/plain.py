"""Plain HDF5 files for other programs' layouts (``shapegen export``): named arrays at the
root, nothing of the shard schema. Kept here because h5py lives behind ``shards/`` only."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from ..errors import ShardError


def write_plain_h5(path: str | Path, arrays: dict[str, np.ndarray], *,
                   compression: str | None = "gzip", level: int = 4) -> Path:
    """Write each array as a root dataset of ``path`` (dtypes kept as given), written under a
    temporary name and renamed into place."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with h5py.File(tmp, "w") as f:
            for name, a in arrays.items():
                a = np.asarray(a)
                opts = dict(compression=compression, compression_opts=level) \
                    if compression and a.size else {}
                f.create_dataset(name, data=a, **opts)
        tmp.replace(path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise ShardError(f"{path}: cannot write ({e})") from e
    return path


def read_plain_h5(path: str | Path) -> dict[str, np.ndarray]:
    """Every root dataset of ``path`` as an array."""
    try:
        with h5py.File(path, "r") as f:
            return {k: f[k][()] for k in f.keys()}
    except OSError as e:
        raise ShardError(f"{path}: cannot read ({e})") from e


__all__ = ["write_plain_h5", "read_plain_h5"]
