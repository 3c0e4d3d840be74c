"""Which objects of a large dataset get a page of their own: a stratified sample.

The overview's counts and histograms cover every object (they come from the index and from
the shards' attributes, no page needed); the pages, which cost tens of milliseconds and about
180 kB each, cover a sample: every stratum (category, split, failed or not) gets its share in
proportion to its size, and at least one page where the sample is large enough for that.
Within a stratum the objects are taken in the order of a hash of their uid, so the same
dataset gives the same sample on any machine and in any order, and a dataset that grows keeps
most of its sample.
"""

from __future__ import annotations

import hashlib
from collections import defaultdict
from typing import Hashable, Mapping



def _order(uid: str) -> bytes:
    return hashlib.blake2b(uid.encode(), digest_size=8).digest()


def allocate(sizes: Mapping[Hashable, int], n: int) -> dict[Hashable, int]:
    """Pages per stratum for ``n`` pages over strata of ``sizes`` objects: one each first
    (the largest strata first where ``n`` is smaller than their number), the rest in
    proportion to the strata's remaining objects (largest remainders), never more than a
    stratum holds. The counts add up to min(n, sum of sizes)."""
    total = sum(sizes.values())
    if n >= total:
        return dict(sizes)
    keys = sorted((k for k in sizes if sizes[k] > 0), key=lambda k: (-sizes[k], str(k)))
    out = {k: 0 for k in sizes}
    for k in keys[:n]:
        out[k] = 1
    left = n - min(n, len(keys))
    if left <= 0:
        return out
    rest = {k: sizes[k] - 1 for k in keys}
    pool = sum(rest.values())
    shares = {k: left * rest[k] / pool for k in keys}
    for k in keys:
        out[k] += int(shares[k])
    short = n - sum(out.values())
    for k in sorted(keys, key=lambda k: (-(shares[k] - int(shares[k])), str(k)))[:short]:
        out[k] += 1
    return out


def stratified_sample(strata: Mapping[str, Hashable], n: int) -> set[str]:
    """``n`` uids of ``strata`` (uid -> its stratum key), spread over the strata by
    `allocate`; every uid when ``n`` is 0 or at least their number."""
    if n <= 0 or n >= len(strata):
        return set(strata)
    members: dict[Hashable, list[str]] = defaultdict(list)
    for uid, key in strata.items():
        members[key].append(uid)
    counts = allocate({k: len(v) for k, v in members.items()}, n)
    chosen: set[str] = set()
    for key, uids in members.items():
        if counts[key]:
            chosen.update(sorted(uids, key=_order)[:counts[key]])
    return chosen


__all__ = ["allocate", "stratified_sample"]
