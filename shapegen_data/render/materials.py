"""Material libraries (MTL) read and made safe before Blender sees them (no bpy here).

Blender's OBJ importer reads every texture an MTL names. To refuse paths that lead outside the
dataset root without ever opening them, the OBJ is handed to Blender with its ``mtllib`` lines
pointing at a sanitized copy: texture paths resolved to absolute ones inside the root, missing
or refused ones dropped (the material keeps its flat ``Kd`` colour) with a warning each.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

#: MTL statements that name a file: every ``map_*`` (Blender's own rule), and these.
_MAP_KEYS = {"bump", "disp", "decal", "refl", "norm"}


def _names_file(key: str) -> bool:
    return key.startswith("map_") or key.startswith("refl") or key in _MAP_KEYS
#: Options of map statements: those taking one word, and those taking up to n numbers.
_WORD_OPTIONS = {"-blendu", "-blendv", "-cc", "-clamp", "-imfchan", "-type"}
_NUMBER_OPTIONS = {"-mm": 2, "-o": 3, "-s": 3, "-t": 3, "-texres": 1, "-bm": 1, "-boost": 1}
_MTLLIB = re.compile(rb"^[ \t]*mtllib[ \t]+(.*?)[ \t]*\r?$", re.MULTILINE)


@dataclass
class SanitizedObj:
    """obj_path: the OBJ to import (a rewritten copy when it names material libraries);
    warnings: one line per dropped library or texture; textures: the texture files kept."""

    obj_path: Path
    warnings: list[str] = field(default_factory=list)
    textures: list[str] = field(default_factory=list)


def inside(path: str | os.PathLike, root: str | os.PathLike) -> bool:
    """Whether ``path`` (symlinks and '..' resolved, file not opened) lies under ``root``."""
    p = os.path.realpath(path)
    r = os.path.realpath(root)
    try:
        return os.path.commonpath([p, r]) == r
    except ValueError:  # different drives
        return False


def _split_map(args: list[str]) -> tuple[list[str], str]:
    """(options, file name) of a map statement's arguments."""
    i = 0
    while i < len(args):
        opt = args[i].lower()
        if opt in _WORD_OPTIONS:
            i += 2
        elif opt in _NUMBER_OPTIONS:
            j = i + 1
            while j < len(args) and j <= i + _NUMBER_OPTIONS[opt] and _is_number(args[j]):
                j += 1
            i = j
        else:
            break
    return args[:i], " ".join(args[i:])


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def sanitize_mtl(mtl_path: Path, root: Path, out_path: Path, where: str) -> tuple[list[str], list[str]]:
    """Write a copy of ``mtl_path`` to ``out_path`` with absolute texture paths inside ``root``;
    return (warnings, kept textures). The MTL itself must already be known to be inside root."""
    warnings: list[str] = []
    kept: list[str] = []
    lines_out: list[str] = []
    material = "?"
    text = mtl_path.read_text(errors="replace")
    for line in text.splitlines():
        parts = line.strip().split()
        if not parts:
            lines_out.append(line)
            continue
        key = parts[0].lower()
        if key == "newmtl":
            material = " ".join(parts[1:])
        if not _names_file(key):
            lines_out.append(line)
            continue
        opts, name = _split_map(parts[1:])
        name = name.replace("\\", "/")
        if not name:
            continue
        tex = Path(name) if os.path.isabs(name) else mtl_path.parent / name
        if not inside(tex, root):
            warnings.append(f"{where}: texture '{name}' of material '{material}' leads outside "
                            f"the dataset root: refused, flat colour used")
            continue
        if not os.path.isfile(tex):
            warnings.append(f"{where}: missing texture '{name}' of material '{material}': "
                            f"flat colour used")
            continue
        real = os.path.realpath(tex)
        kept.append(real)
        lines_out.append(" ".join([parts[0], *opts, real]))
    out_path.write_text("\n".join(lines_out) + "\n")
    return warnings, kept


def sanitize_obj(obj_path: str | os.PathLike, root: str | os.PathLike, work_dir: Path,
                 where: str) -> SanitizedObj:
    """Make ``obj_path`` safe to import: every ``mtllib`` it names is checked against ``root``
    and replaced by a sanitized copy in ``work_dir``. Raises FileNotFoundError for the OBJ."""
    obj_path = Path(obj_path)
    root = Path(root)
    data = obj_path.read_bytes()
    libs = _MTLLIB.findall(data)
    if not libs:
        # Without an mtllib line Blender reads <stem>.mtl beside the OBJ on its own: import
        # through a link in work_dir instead, with that library sanitized if there is one.
        link = work_dir / "model.obj"
        link.unlink(missing_ok=True)
        os.symlink(os.path.realpath(obj_path), link)
        result = SanitizedObj(link)
        default = obj_path.with_suffix(".mtl")
        if default.is_file() and inside(default, root):
            w, kept = sanitize_mtl(default, root, work_dir / "model.mtl", where)
            result.warnings += w
            result.textures += kept
        return result
    result = SanitizedObj(work_dir / "model.obj")
    new_names: list[str] = []
    names: list[str] = []
    for raw in libs:
        line = raw.decode("utf-8", "replace").replace("\\", "/")
        whole = Path(line) if os.path.isabs(line) else obj_path.parent / line
        # several libraries may share one line; a name with spaces is taken whole if it exists
        names += [line] if (" " in line and inside(whole, root) and whole.is_file()) \
            else line.split()
    for k, name in enumerate(names):
        mtl = Path(name) if os.path.isabs(name) else obj_path.parent / name
        if not inside(mtl, root):
            result.warnings.append(f"{where}: material library '{name}' leads outside the "
                                   f"dataset root: refused, default material used")
            continue
        if not mtl.is_file():
            result.warnings.append(f"{where}: missing material library '{name}': default "
                                   f"material used")
            continue
        out = work_dir / f"materials_{k}.mtl"
        w, kept = sanitize_mtl(mtl, root, out, where)
        result.warnings += w
        result.textures += kept
        new_names.append(out.name)

    def repl(_m: re.Match, it=iter(range(len(libs)))) -> bytes:
        return b"mtllib " + " ".join(new_names).encode() if next(it) == 0 else b""

    result.obj_path.write_bytes(_MTLLIB.sub(repl, data))
    return result


__all__ = ["SanitizedObj", "inside", "sanitize_mtl", "sanitize_obj"]
