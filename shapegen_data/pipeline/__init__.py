"""Stages over work units, caching, and the local / Ray / SLURM executors.

Floors, each importing only from the floors below it (no import runs back up):

1. ``build.py``: `shapegen build` and `shapegen render`: sources, split, stages, the summary.
2. ``executors.py``: who runs the units: the `Executor` protocol (``run(units, on_result)``),
   the local executor, and `make_executor`.
3. ``ray_executor.py``, ``slurm_executor.py``: the same units on Ray or SLURM (ray and
   submitit are imported only when used).
4. ``merge.py``: the driver's side of every executor: `cut_into_units`, `merge_unit`,
   `merge_pending` (the index itself belongs to `shards.index.DatasetState`).
5. ``units.py``: one unit = one shard: `UnitSpec`, `ObjectOutcome`, `UnitResult`,
   `write_unit`, and the bodies every executor shares (geometry, render workers, saved
   results).
6. ``stage.py``: `Stage`, plain data (geometry, or one scene's render set).

``demo.py`` (`shapegen demo`) sits beside ``build.py`` and uses it.
"""

from .build import build_dataset, render_dataset

__all__ = ["build_dataset", "render_dataset"]
