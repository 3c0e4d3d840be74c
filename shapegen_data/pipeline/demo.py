"""`shapegen demo`: the pipeline on the bundled sample meshes and photos."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from ..sources import discover
from ..splits import make_split, write_split

SAMPLES = Path(__file__).resolve().parents[1] / "samples"


def run_demo(out: Path, echo: Callable[[str], None] = print) -> int:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for source, root, preset in [("shapenet", SAMPLES / "shapenet" / "ShapeNetCore.v2",
                                  "shapenet-13-42"),
                                 ("abc", SAMPLES / "abc", "abc-30k")]:
        records = discover(root, source)
        split = make_split(records, preset)
        path = out / f"split-{source}.json"
        write_split(split, path)
        counts = {s: sum(len(v) for v in split[s].values()) for s in split}
        echo(f"{source}: {len(records)} models under {root}")
        for r in records:
            echo(f"  {r.uid}  category={r.category} ({r.category_name})")
        echo(f"  split {preset}: {counts} -> {path}")
    return 0
