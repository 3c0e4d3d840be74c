"""Small file helpers shared by every stage: content hashes and atomic JSON writes."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import socket
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ShardError


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-able: {type(o).__name__}")


def write_json_atomic(path: str | Path, obj: Any) -> None:
    """Write JSON to ``path`` atomically (temporary file, fsync, rename): a reader sees the old
    or the new file, never a part; a full disk leaves the old one intact (ShardError)."""
    write_text_atomic(path, json.dumps(obj, indent=1, sort_keys=True, default=json_default)
                      + "\n")


def write_text_atomic(path: str | Path, text: str) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{socket.gethostname()}-{os.getpid()}")
    try:
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        if getattr(e, "errno", None) == errno.ENOSPC:
            raise ShardError(f"{path}: disk full; the previous version is intact") from e
        raise ShardError(f"{path}: cannot write ({e})") from e
