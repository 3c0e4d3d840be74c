"""Rewrite downloaded wheels without the files no Python code of theirs loads at run time, so
the GPU table's wheels can be carried to an offline node in a few tens of MB
(benchmarks/gpu_wheels.sh runs this on what it downloads).

    python3 benchmarks/slim_wheels.py DIR      # every DIR/*.whl, in place

What is left out (DROP): static libraries (``*.a``, link-time only), C/C++ headers (a wheel's
``include/`` folder, ``*.h``/``*.hpp``: compile-time only), documentation (a wheel's
``share/`` folder: libigl's PDF and man pages), test suites (every ``tests/`` package: run by
their authors, imported by nothing else) and scikit-image's sample images (``skimage/data/``
files other than Python: ``skimage.data``'s example pictures). Everything else, every Python
module and shared library included, is copied byte for byte with its zip attributes (the
shared libraries' permissions); the RECORD file loses exactly the lines of the files left
out, so the remaining entries and hashes stay the wheel's own. The standard library alone
(zipfile), so any python3 runs it.
"""

from __future__ import annotations

import argparse
import os
import sys
import zipfile
from pathlib import Path


def _left_out(name: str) -> bool:
    """Whether wheel member ``name`` (a POSIX path inside the wheel) is one DROP removes."""
    parts = name.split("/")
    if name.endswith("/") or parts[0].endswith(".dist-info"):
        return False
    if parts[0] in ("include", "share") or name.endswith((".a", ".h", ".hpp")):
        return True
    if "tests" in parts[:-1]:
        return True
    return name.startswith("skimage/data/") and not name.endswith(".py")


def slim_wheel(path: Path) -> tuple[int, int, int]:
    """Rewrite the wheel at ``path`` without the members DROP names (written beside it, then
    moved over it) -> (files left out, bytes before, bytes after)."""
    before = path.stat().st_size
    tmp = path.with_name(path.name + ".slim")
    dropped: set[str] = set()
    with zipfile.ZipFile(path) as src:
        members = src.infolist()
        dropped = {m.filename for m in members if _left_out(m.filename)}
        records = [m for m in members
                   if m.filename.endswith(".dist-info/RECORD") and m.filename.count("/") == 1]
        if len(records) != 1:
            raise ValueError(f"{path}: not a wheel (expected one <name>.dist-info/RECORD, "
                             f"found {len(records)})")
        if not dropped:
            return 0, before, before
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as dst:
            for m in members:
                if m.filename in dropped:
                    continue
                data = src.read(m)
                if m is records[0]:
                    # RECORD lines are "path,hash,size"; a path with a comma is quoted (CSV)
                    lines = data.decode("utf-8").splitlines(keepends=True)
                    data = "".join(ln for ln in lines
                                   if ln.split(",", 1)[0].strip('"') not in dropped
                                   ).encode("utf-8")
                dst.writestr(m, data, compress_type=zipfile.ZIP_DEFLATED)
    os.replace(tmp, path)
    return len(dropped), before, path.stat().st_size


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path, help="folder of .whl files, rewritten in place")
    args = ap.parse_args(argv)
    wheels = sorted(args.folder.glob("*.whl"))
    if not wheels:
        print(f"slim_wheels: no .whl files in {args.folder}", file=sys.stderr)
        return 2
    total_before = total_after = 0
    for w in wheels:
        n, before, after = slim_wheel(w)
        total_before, total_after = total_before + before, total_after + after
        if n:
            print(f"  {w.name}: {before / 1e6:.1f} -> {after / 1e6:.1f} MB ({n} files left out)")
    print(f"slim_wheels: {total_before / 1e6:.1f} -> {total_after / 1e6:.1f} MB in {len(wheels)} "
          f"wheels")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
