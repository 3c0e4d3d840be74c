"""`shapegen demo`: the whole pipeline on the bundled sample meshes and photos.

Splits, builds (geometry, basic and lrbg renders, at small sizes so it finishes in a few
minutes on two cores), verifies and previews one ShapeNet-layout and one ABC-layout dataset.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

from ..config import build_config
from ..report import write_report
from ..shards.inspect import write_preview
from ..shards.schema import INDEX
from ..shards.verify import verify_dataset
from ..sources import discover
from ..splits import make_split, write_split
from .build import build_dataset

SAMPLES = Path(__file__).resolve().parents[1] / "samples"

#: Small enough for a few minutes on two cores; every other value is the paper's default.
DEMO_BUILD = build_config(views=6, resolution=128, sdf_points=20_000, surface_points=20_000,
                          iou_points=20_000, grid_resolution=128)
DEMO_SAMPLES = 8  # Cycles samples, over the scenes' own


def run_demo(out: Path, echo: Callable[[str], None] = print) -> int:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    status = 0
    for source, root, preset in [("shapenet", SAMPLES / "shapenet" / "ShapeNetCore.v2",
                                  "shapenet-13-42"),
                                 ("abc", SAMPLES / "abc", "abc-30k")]:
        records = discover(root, source)
        split = make_split(records, preset)
        split_file = out / f"split-{source}.json"
        write_split(split, split_file)
        counts = {s: sum(len(v) for v in split[s].values()) for s in split}
        echo(f"== {source}: {len(records)} sample models, split {preset} {counts} "
             f"-> {split_file}")
        ds = out / source
        code = build_dataset(root, ds, DEMO_BUILD, source=source, split=str(split_file),
                             samples=DEMO_SAMPLES, backgrounds=SAMPLES / "backgrounds",
                             echo=echo)
        status = max(status, code)
        problems = verify_dataset(ds)
        for p in problems:
            echo(f"verify: {p}")
        echo(f"verify: {'OK' if not problems else f'{len(problems)} problem(s)'}")
        status = max(status, 1 if problems else 0)
        png = write_preview(ds, out / f"preview-{source}.png", objects=3, views=3)
        echo(f"dataset: {ds}  (index {ds / INDEX})")
        echo(f"preview: {png}")
        site = out / ("report" if source == "shapenet" else f"report-{source}")
        status = max(status, write_report(ds, site, echo=echo))
    echo(f"demo finished in {time.perf_counter() - t0:.0f} s; read the data with "
         f"shapegen_data.shards.open_dataset('{out / 'shapenet'}')")
    return status
