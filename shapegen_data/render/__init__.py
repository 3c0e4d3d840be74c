"""The only place that imports bpy (``blender.py``, in the worker's child process): scene
description (``plan``), the persistent render worker (``worker``), passes to arrays (``post``),
the names of what it makes in Blender and on disk (``names``).

Importing this package does not import bpy.
"""

from .job import RenderJob
from .worker import RenderWorker

__all__ = ["RenderJob", "RenderWorker"]
