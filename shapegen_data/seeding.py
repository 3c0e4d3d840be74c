"""Per-object randomness that derives from (seed, uid, stage, ...) alone.

The same inputs give the same draws on any machine, with any number of workers, in any order,
because no generator is shared between objects or stages.
"""

from __future__ import annotations

import hashlib

import numpy as np


def rng_for(seed: int, uid: str, stage: str, *extra: int | str) -> np.random.Generator:
    """A numpy Generator keyed by (seed, uid, stage, *extra), e.g. rng_for(0, uid, "pose", 3)."""
    key = "\0".join([str(int(seed)), uid, stage, *map(str, extra)]).encode()
    digest = hashlib.sha256(key).digest()
    words = np.frombuffer(digest, dtype=np.uint32)
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(words.tolist())))


__all__ = ["rng_for"]
