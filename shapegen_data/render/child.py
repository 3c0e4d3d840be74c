"""The render worker's child process: imports bpy once, then renders object after object.

Started by ``worker.RenderWorker`` as ``python -m shapegen_data.render.child FD LOG DEVICE
THREADS`` (a fresh interpreter, never a fork). FD is its end of a
``multiprocessing.connection`` pipe; Blender's own output (C level included) goes to LOG.
Messages in: ("init", settings), ("render", plan), ("quit",). Messages out: ("ready", info),
("ok", result), ("input_error", message) when the object itself cannot be loaded (Blender's
importer drops its faces, a material it cannot set up: the same input fails again, so it is
remembered), ("error", message) for any other failure (retried on a later run).
"""

from __future__ import annotations

import glob
import os
import shutil
import sys
import tempfile
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np

from .backgrounds import PhotoCache
from .names import TEMP_PREFIX
from .post import composite, data_passes, srgb_decode, srgb_encode, to_uint8


def _redirect_output(log_path: str) -> None:
    """Point fds 1 and 2 at the log file so Blender's C-level prints never reach the
    terminal."""
    fd = os.open(log_path or os.devnull, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    sys.stdout.flush()
    sys.stderr.flush()
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)


class ObjectInputError(Exception):
    """The object could not be loaded into the scene: a property of the input."""


def _faults() -> dict[str, str]:
    """Fault injection for tests: SHAPEGEN_RENDER_FAULTS='crash:UID,hang:UID,input:UID'."""
    out = {}
    for item in os.environ.get("SHAPEGEN_RENDER_FAULTS", "").split(","):
        kind, _, uid = item.partition(":")
        if uid:
            out[uid] = kind
    return out


def render_object(plan, photos, log, renderer, fault: str | None = None) -> dict:
    """Render every view of ``plan`` through ``renderer`` (a ``blender.BlenderRenderer``);
    returns the arrays (V, ...), warnings and timing. ObjectInputError when the object cannot
    be loaded (its file or materials)."""
    from . import blender  # bpy's; imported by main before the first object

    t0 = time.perf_counter()
    c0 = time.process_time()
    work = blender.temp_dir()
    scene, R = plan.scene, plan.camera.resolution
    try:
        renderer.setup_scene(R, scene.cycles, float(scene.lights.ambient), albedo=scene.albedo)
        try:
            if fault == "input":
                raise RuntimeError(f"{plan.job.mesh_path}: injected input failure")
            warnings = renderer.load_object(plan, Path(work))
        except Exception as e:  # noqa: BLE001 - whatever the importer or materials raise
            raise ObjectInputError(f"cannot load the object into Blender: "
                                   f"{type(e).__name__}: {e}") from e
        t_load = time.perf_counter() - t0
        V = len(plan.views)
        rgb = np.zeros((V, R, R, 3), np.uint8)
        depth = np.zeros((V, R, R), np.float32)
        normal = np.zeros((V, R, R, 3), np.float16)
        mask = np.zeros((V, R, R), bool)
        albedo = np.zeros((V, R, R, 3), np.uint8) if scene.albedo else None
        t_cycles = 0.0
        t_post = [0.0]
        flat = np.asarray(tuple(scene.background.color), np.float32)
        flat_bg = np.broadcast_to(srgb_decode(flat), (R, R, 3))

        def post(v, view, exr, box):
            """View v's passes into the arrays (its own rows of each: threads never meet)."""
            t = time.perf_counter()
            p = blender.read_passes(exr)
            os.unlink(exr)
            bg = photos.crop(view.background.photo, view.background.box, R) \
                if view.background is not None else flat_bg
            x0, y0, x1, y1 = box or (0, 0, R, R)
            if box is None:
                rgb[v] = composite(p["Combined"], bg)
            else:  # the rest of the frame is the background alone
                rgb[v] = to_uint8(srgb_encode(bg))
                rgb[v, y0:y1, x0:x1] = composite(p["Combined"], bg[y0:y1, x0:x1])
            win = (slice(y0, y1), slice(x0, x1))
            K = np.array(plan.K, dtype=np.float64)
            K[0, 2] -= x0  # the box's own pixel grid
            K[1, 2] -= y0
            mask[v][win], depth[v][win], n = data_passes(p["Depth"], p["Normal"], K,
                                                          view.world_to_camera)
            normal[v][win] = n
            if albedo is not None:
                albedo[v][win] = np.where(mask[v][win][..., None],
                                          to_uint8(srgb_encode(p["Diffuse Color"])), 0)
            t_post[0] += time.perf_counter() - t

        # Each view's read-back and post-processing run on a second thread while Cycles
        # renders the next view (bpy releases the GIL while it renders); Blender's own steps
        # between renders (sync, EXR writing) leave a core free for it. post_s therefore
        # overlaps cycles_s: the two no longer add up to the object's time.
        with ThreadPoolExecutor(1, thread_name_prefix="shapegen-post") as pool:
            pending = None
            for v, view in enumerate(plan.views):
                exr = os.path.join(work, f"view_{v:03d}.exr")
                dt, box = renderer.render_view(plan, view, exr)
                t_cycles += dt
                if pending is not None:
                    pending.result()  # a failed view stops the object here
                pending = pool.submit(post, v, view, exr, box)
            if pending is not None:
                pending.result()
        t = time.perf_counter()
        purged = renderer.clear_object()
        t_clear = time.perf_counter() - t
    finally:
        shutil.rmtree(work, ignore_errors=True)
    out = {"rgb": rgb, "depth": depth, "normal": normal, "mask": mask,
           "warnings": warnings,
           "timing": {"child_s": time.perf_counter() - t0, "load_s": t_load,
                      "cpu_s": time.process_time() - c0,
                      "cycles_s": t_cycles, "post_s": t_post[0], "clear_s": t_clear},
           "purged_ids": purged, "rss_mb": blender.rss_mb()}
    if albedo is not None:
        out["albedo"] = albedo
    for w in warnings:
        log(f"warning: {w}")
    return out


def _exit_with_parent() -> None:
    """End this process when the worker that started it is gone, even mid-render (a parent
    killed with SIGKILL cannot tell its child, and a hung Cycles never reads the pipe)."""
    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(3)

    threading.Thread(target=watch, daemon=True, name="parent-watch").start()


def _remove_stale_scratch() -> None:
    """Scratch folders of render children that died without cleaning up (timeouts, crashes)."""
    for base in ("/dev/shm", tempfile.gettempdir()):
        for d in glob.glob(os.path.join(base, f"{TEMP_PREFIX}*-*")):
            pid = os.path.basename(d)[len(TEMP_PREFIX):].split("-", 1)[0]
            if not pid.isdigit() or int(pid) == os.getpid():
                continue
            try:
                os.kill(int(pid), 0)
            except ProcessLookupError:
                shutil.rmtree(d, ignore_errors=True)
            except PermissionError:
                pass


def main(argv: list[str]) -> int:
    fd, log_path, device, threads = int(argv[0]), argv[1], argv[2], int(argv[3])
    _exit_with_parent()
    _redirect_output(log_path)
    _remove_stale_scratch()
    conn = Connection(fd)

    def log(msg: str) -> None:
        print(f"[shapegen render {os.getpid()}] {msg}", flush=True)

    try:
        import bpy  # noqa: F401 - once per process
        from . import blender
        renderer = blender.BlenderRenderer(device, threads)
        log(renderer.device_log)
    except Exception as e:  # noqa: BLE001
        conn.send(("error", f"worker start failed: {type(e).__name__}: {e}"))
        return 1
    conn.send(("ready", {"device": renderer.device, "devices": renderer.device_names,
                         "log": renderer.device_log,
                         "pid": os.getpid(), "blender": bpy.app.version_string}))
    photos = PhotoCache([])
    faults = _faults()
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return 0
        if msg[0] == "quit":
            return 0
        if msg[0] == "photos":
            photos = PhotoCache(msg[1])
            continue
        plan = msg[1]
        log(f"object {plan.job.uid}: {plan.job.mesh_path}")
        fault = faults.get(plan.job.uid)
        if fault == "crash":
            os.abort()
        if fault == "hang":
            time.sleep(1e6)
        try:
            conn.send(("ok", render_object(plan, photos, log, renderer, fault)))
        except Exception as e:  # noqa: BLE001 - reported per object, the worker goes on
            log(traceback.format_exc())
            try:
                renderer.clear_object()
            except Exception:  # noqa: BLE001
                pass
            if isinstance(e, ObjectInputError):
                conn.send(("input_error", str(e)))
            else:
                conn.send(("error", f"{type(e).__name__}: {e}"))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
