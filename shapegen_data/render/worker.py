"""The persistent render worker (parent side; imports no bpy).

A ``RenderWorker`` owns one child process (``child.py``) started as a fresh interpreter that
imports bpy once and renders object after object. The child is replaced every
``recycle_every`` objects, when its memory passes ``memory_limit_mb``, and after a crash or a
timeout; a crash or timeout costs that object only (``RenderError``), the next object gets a
fresh child.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import time
from multiprocessing import Pipe
from pathlib import Path

import numpy as np

from ..config import CameraConfig, PoseConfig, SceneConfig
from ..errors import MeshError, RenderError
from .backgrounds import photo_sizes, resolve_backgrounds
from .job import RenderJob
from .plan import light_record, plan_attrs, plan_object

log = logging.getLogger("shapegen.render")


class RenderWorker:
    """Renders objects with one scene (a render condition), camera and pose settings.

    device: 'auto' (OPTIX, CUDA, HIP, else CPU with one log line), 'cpu', 'gpu' (fails when
        no GPU exists) or 'gpu:0,1' (those devices of the first GPU type found). One worker
        per GPU: give each its own 'gpu:i'.
    backgrounds: photos for scenes with photo backgrounds; default: the scene's
        ``background.directory``, else the bundled photos.
    log_path: Blender's own output (appended); None discards it.
    threads: Cycles threads, 0 = all cores.
    """

    def __init__(self, scene: SceneConfig, camera: CameraConfig, poses: PoseConfig, *,
                 device: str = "auto", backgrounds: list[Path] | None = None,
                 log_path: Path | None = None, recycle_every: int = 50,
                 memory_limit_mb: int = 4000, timeout_s: float = 600.0, threads: int = 0):
        if device not in ("auto", "cpu", "gpu") and not device.startswith(("gpu:", "auto:")):
            raise ValueError(f"device must be auto, cpu, gpu, gpu:I,J or auto:I, not {device!r}")
        # a scene may fix the lens and the image size (the ABC presets do)
        self.scene, self.camera, self.poses = scene, scene.render_camera(camera), poses
        self.device = device
        self.log_path = Path(log_path) if log_path else None
        self.recycle_every = max(1, int(recycle_every))
        self.memory_limit_mb = memory_limit_mb
        self.timeout_s = timeout_s
        self.threads = threads
        self.photos: list[Path] = []
        self.photo_sizes: list[tuple[int, int]] = []
        if scene.background.mode == "photos":
            if backgrounds is None:
                backgrounds = resolve_backgrounds(scene.background.directory)
            self.photos = sorted(Path(p) for p in backgrounds)
            if not self.photos:
                raise RenderError(f"scene {scene.name}: no background photos found")
            self.photo_sizes = photo_sizes(self.photos)
        self._proc: subprocess.Popen | None = None
        self._conn = None
        self._rendered = 0          # objects rendered by the current child
        self.info: dict = {}        # what the child said when it started (device, pid)
        self.restarts = 0

    # ------------------------------------------------------------------ child process
    def _start(self) -> None:
        parent, child = Pipe(duplex=True)
        env = dict(os.environ)
        pkg_root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = os.pathsep.join([pkg_root, *filter(None, [env.get("PYTHONPATH")])])
        if self.log_path:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", "shapegen_data.render.child", str(child.fileno()),
               str(self.log_path or ""), self.device, str(self.threads)]
        self._proc = subprocess.Popen(cmd, pass_fds=[child.fileno()], env=env,
                                      stdin=subprocess.DEVNULL)
        child.close()
        self._conn = parent
        self._rendered = 0
        kind, payload = self._receive("worker start", 120.0)
        if kind != "ready":
            self._stop(kill=True)
            raise RenderError(f"render worker did not start: {payload}")
        self.info = payload
        log.info("%s (pid %s, Blender %s)", payload["log"], payload["pid"], payload["blender"])
        if self.photos:
            self._conn.send(("photos", [str(p) for p in self.photos]))

    def _stop(self, kill: bool = False) -> None:
        proc, conn = self._proc, self._conn
        self._proc = self._conn = None
        if proc is None:
            return
        if not kill and proc.poll() is None:
            try:
                conn.send(("quit",))
                proc.wait(10)
            except Exception:  # noqa: BLE001 - fall through to kill
                pass
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if conn is not None:
            conn.close()

    def _receive(self, what: str, timeout: float):
        """The child's next message, or RenderError on death or timeout (child killed)."""
        deadline = time.monotonic() + timeout
        while True:
            if self._conn.poll(0.1):
                try:
                    return self._conn.recv()
                except (EOFError, OSError):  # the child's end closed: it died
                    try:
                        self._proc.wait(5)
                    except subprocess.TimeoutExpired:
                        pass
                    self._died(what)
            if self._proc.poll() is not None:
                self._died(what)
            if time.monotonic() > deadline:
                self._stop(kill=True)
                self.restarts += 1
                raise RenderError(f"{what}: timed out after {timeout:g} s (worker killed)"
                                  f"{self._log_hint()}")

    def _died(self, what: str) -> None:
        code = self._proc.poll()
        self._stop(kill=True)
        self.restarts += 1
        raise RenderError(f"{what}: render worker died (exit code {code}){self._log_hint()}")

    def _log_hint(self) -> str:
        return f"; Blender's log: {self.log_path}" if self.log_path else ""

    # ------------------------------------------------------------------ public
    def render(self, job: RenderJob) -> dict:
        """Render every view of one object.

        Returns rgb (V,H,W,3) uint8, depth (V,H,W) float32 planar z (0 off the object),
        normal (V,H,W,3) float16 unit camera-frame normals facing the camera (0 off the
        object), mask (V,H,W) bool (== depth > 0), K (3,3) float32, world_to_camera (V,4,4)
        float32, azimuth and elevation (V,) float32 degrees, object_rotation (3,3) float32,
        albedo (V,H,W,3) uint8 sRGB when the scene asks for it, the per-view light record
        (``plan.light_record``: light_on, light_position, light_power, light_temperature,
        light_size; slot 0 the area lamp, 1 the point lamp), and attrs (JSON-able:
        warnings, material and light draws, background crops, timing, device).
        Raises MeshError naming the file when Blender cannot load the object (an input
        failure), RenderError naming the object on any other failure, crash or timeout.
        """
        t0 = time.perf_counter()
        plan = plan_object(job, self.scene, self.camera, self.poses, self.photo_sizes)
        if self._proc is not None and self._proc.poll() is not None:
            self._stop(kill=True)  # it died while idle (say, the OOM killer): start afresh
            self.restarts += 1
        if self._proc is None:
            self._start()
        try:
            self._conn.send(("render", plan))
        except OSError:  # the pipe broke: the child is gone
            self._died(f"{job.uid}")
        kind, payload = self._receive(f"{job.uid}", self.timeout_s)
        if kind == "input_error":  # the object itself: the same input fails again
            raise MeshError(f"{job.mesh_path}: {payload}")
        if kind != "ok":
            raise RenderError(f"{job.uid}: {job.mesh_path}: {payload}")
        self._rendered += 1
        if self._rendered >= self.recycle_every or payload["rss_mb"] > self.memory_limit_mb:
            log.info("recycling render worker after %d objects (%.0f MB)", self._rendered,
                     payload["rss_mb"])
            self._stop()
        attrs = plan_attrs(plan)
        timing = payload["timing"]
        timing["total_s"] = time.perf_counter() - t0
        attrs.update(warnings=payload["warnings"], timing=timing, rss_mb=payload["rss_mb"],
                     device=self.info.get("device"), devices=self.info.get("devices"))
        if self.photos:  # the photo each view used (the list itself can be 100K names)
            attrs["background_photos"] = [self.photos[c["photo"]].name
                                          for c in attrs.get("backgrounds", [])]
        out = {k: payload[k] for k in ("rgb", "depth", "normal", "mask")}
        if "albedo" in payload:
            out["albedo"] = payload["albedo"]
        out.update(K=np.asarray(plan.K, np.float32),
                   world_to_camera=np.stack([v.world_to_camera for v in plan.views]
                                            ).astype(np.float32),
                   azimuth=np.asarray(plan.azimuth, np.float32),
                   elevation=np.asarray(plan.elevation, np.float32),
                   object_rotation=np.asarray(plan.object_rotation, np.float32),
                   **light_record(plan), attrs=attrs)
        return out

    def close(self) -> None:
        """Stop the child process (idempotent)."""
        self._stop()

    def __enter__(self) -> "RenderWorker":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self._stop(kill=True)
        except Exception:  # noqa: BLE001
            pass


__all__ = ["RenderWorker", "RenderJob"]
