"""An in-memory dataset of boxes behind the reader API of CONTRACT.md (``uids``, ``scenes``,
``geometry``, ``view``, ``sdf``), for the tests and the benchmarks where no built dataset is
at hand (a test double: it lives here, beside its users, not in the package; the tests find
it through tests/conftest.py). Exact geometry (analytic SDF, ray-cast depth and normals), no
Blender. :meth:`SyntheticDataset.write` writes it as a dataset folder through the shard
writer and the index writer, for the real reader.

Frames and units are the dataset's: boxes are centred in the normalized object frame with
their longest side 1, views come from :func:`shapegen_data.camera.sample_views`, depth is
planar camera-frame z (0 off the object), normals are camera-frame unit normals.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import trimesh

from shapegen_data.camera import sample_views
from shapegen_data.config import CameraConfig, PoseConfig
from shapegen_data.geometry.surface import sample_surface
from shapegen_data.shards.schema import SCHEMA, shard_name
from shapegen_data.shards.index import write_index
from shapegen_data.shards.writer import ShardWriter


def box_sdf(points: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Signed distance (N,) of (N, 3) points to the box [-half, half], negative inside."""
    q = np.abs(points) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    return outside + inside


def box_mesh(half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (8, 3) float32 and outward-wound faces (12, 3) int32 of the box."""
    m = trimesh.creation.box(extents=2 * np.asarray(half))
    return m.vertices.astype(np.float32), m.faces.astype(np.int32)


def ray_cast_box(half: np.ndarray, K: np.ndarray, world_to_camera: np.ndarray, size: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depth (S, S) float32, camera-frame normals (S, S, 3) float32 and mask (S, S) bool of
    the box seen through K and world_to_camera (pixel centres at (c + .5, r + .5))."""
    r, c = np.mgrid[0:size, 0:size]
    pix = np.stack([c + 0.5, r + 0.5, np.ones_like(c, dtype=float)], -1).reshape(-1, 3)
    d_cam = pix @ np.linalg.inv(K).T                      # z = 1: t along it is the depth
    R, t = world_to_camera[:3, :3], world_to_camera[:3, 3]
    origin = -R.T @ t
    d_obj = d_cam @ R                                     # R^T d for each row
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d_obj
        t1 = (-half - origin) * inv
        t2 = (half - origin) * inv
    t_near = np.minimum(t1, t2)
    t_far = np.maximum(t1, t2)
    t_enter = t_near.max(axis=1)
    hit = (t_enter <= t_far.min(axis=1)) & (t_enter > 0)
    axis = t_near.argmax(axis=1)
    n_obj = np.zeros_like(d_obj)
    n_obj[np.arange(len(axis)), axis] = -np.sign(d_obj[np.arange(len(axis)), axis])
    n_cam = n_obj @ R.T
    depth = np.where(hit, t_enter, 0.0).reshape(size, size).astype(np.float32)
    normal = (n_cam * hit[:, None]).reshape(size, size, 3).astype(np.float32)
    return depth, normal, hit.reshape(size, size)


class SyntheticDataset:
    """``n`` boxes with random proportions, ``views`` views each of ``resolution`` pixels.

    ``splits``: the subset of each object in turn (cycled); ``categories``: likewise.
    Picklable (plain arrays), so it can be handed to DataLoader workers.
    """

    def __init__(self, n: int = 4, *, views: int = 4, resolution: int = 32, dof: int = 3,
                 seed: int = 0, sdf_points: int = 8192, surface_points: int = 4096,
                 splits: tuple[str, ...] = ("train",),
                 categories: tuple[str, ...] = ("03001627",), scene: str = "basic"):
        self.scenes = [scene]
        self.uids = [f"box{i:03d}" for i in range(n)]
        self.config = {"poses": {"views": views, "dof": dof}}
        self.objects = {}
        self._geometry, self._views = {}, {}
        cam = CameraConfig(resolution=resolution)
        poses = PoseConfig(dof=dof, views=views)
        for i, uid in enumerate(self.uids):
            rng = np.random.default_rng((seed, i))
            half = rng.uniform(0.15, 0.5, size=3)
            half = 0.5 * half / half.max()
            vertices, faces = box_mesh(half)
            surf, normals = sample_surface(vertices, faces, surface_points, rng)
            near = surf[rng.integers(len(surf), size=sdf_points)]
            k = sdf_points // 2
            pts = np.concatenate([
                near[:k] + rng.normal(scale=0.01, size=(k, 3)),
                near[k:k + 3 * sdf_points // 10] + rng.normal(scale=0.05,
                                                              size=(3 * sdf_points // 10, 3)),
                rng.uniform(-0.55, 0.55, size=(sdf_points - k - 3 * sdf_points // 10, 3))])
            iou = rng.uniform(-0.55, 0.55, size=(4096, 3))
            self._geometry[uid] = {
                "sdf_points": pts.astype(np.float32),
                "sdf_values": box_sdf(pts, half).astype(np.float32),
                "surface_points": surf.astype(np.float32),
                "surface_normals": normals.astype(np.float32),
                "iou_points": iou.astype(np.float32),
                "iou_occupancy": box_sdf(iou, half) <= 0,
                "mesh_vertices": vertices, "mesh_faces": faces,
                "attrs": {"dataset": "synthetic", "category": categories[i % len(categories)],
                          "half_extents": half},
            }
            v = sample_views(seed, uid, poses, cam)
            colour = np.array([int(hashlib.sha256(uid.encode()).hexdigest()[j:j + 2], 16)
                               for j in (0, 2, 4)]) / 255.0 * 0.6 + 0.2
            rgb, depth, normal, mask = [], [], [], []
            for w2c in v.world_to_camera:
                d, nrm, m = ray_cast_box(half, v.K, w2c, resolution)
                shade = 0.3 + 0.7 * np.clip(-nrm[..., 2], 0, 1)
                img = np.where(m[..., None], shade[..., None] * colour, 1.0)
                rgb.append((img * 255).round().astype(np.uint8))
                depth.append(d), normal.append(nrm), mask.append(m)
            self._views[uid] = {"rgb": np.stack(rgb), "depth": np.stack(depth),
                                "normal": np.stack(normal), "mask": np.stack(mask),
                                "K": v.K.astype(np.float32),
                                "world_to_camera": v.world_to_camera.astype(np.float32),
                                "azimuth": v.azimuth.astype(np.float32),
                                "elevation": v.elevation.astype(np.float32),
                                "object_rotation": v.object_rotation.astype(np.float32)}
            self.objects[uid] = {"dataset": "synthetic",
                                 "category": categories[i % len(categories)],
                                 "split": splits[i % len(splits)],
                                 "geometry": "memory", "renders": {scene: "memory"}}

    def write(self, out) -> Path:
        """Write the boxes as a dataset folder (the index, geometry and render shards)
        through the shard writer; ``open_dataset(out)`` then reads them."""

        out = Path(out)
        scene = self.scenes[0]
        geo_rel = f"geometry/{shard_name(0)}"
        ren_rel = f"renders/{scene}/{shard_name(0)}"
        shards = []
        with ShardWriter(out / geo_rel, kind="geometry", key="synthetic") as w:
            for uid in self.uids:
                g = dict(self._geometry[uid])
                attrs = g.pop("attrs")
                w.add(uid, g, {"dataset": "synthetic", "category": attrs["category"],
                               "source_path": "", "source_sha256": "",
                               "norm_center": [0.0, 0.0, 0.0], "norm_scale": 1.0,
                               "half_extents": [float(x) for x in attrs["half_extents"]]})
            shards.append({"path": geo_rel, **w.close()})
        with ShardWriter(out / ren_rel, kind="render", key="synthetic", scene=scene,
                         per_view=True) as w:
            for uid in self.uids:
                w.add(uid, self._views[uid], {})
            shards.append({"path": ren_rel, **w.close()})
        objects = {uid: {**o, "geometry": geo_rel, "renders": {scene: ren_rel}}
                   for uid, o in self.objects.items()}
        index = {"schema": SCHEMA, "config": self.config, "config_hash": "synthetic",
                 "objects": objects, "shards": shards,
                 "renders": {scene: {"scene": {"name": scene}, "scene_hash": "synthetic"}}}
        write_index(out, index)
        return out

    def num_views(self, uid: str, scene: str) -> int:
        return int(self._views[uid]["rgb"].shape[0])

    def geometry(self, uid: str) -> dict:
        return dict(self._geometry[uid])

    def view(self, uid: str, scene: str, i: int) -> dict:
        if scene not in self.scenes:
            raise KeyError(f"no render set {scene!r}")
        v = self._views[uid]
        return {"rgb": v["rgb"][i], "depth": v["depth"][i], "normal": v["normal"][i],
                "mask": v["mask"][i], "K": v["K"], "world_to_camera": v["world_to_camera"][i]}

    def sdf(self, uid: str, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        g = self._geometry[uid]
        idx = rng.integers(len(g["sdf_values"]), size=n)
        return g["sdf_points"][idx], g["sdf_values"][idx]


__all__ = ["SyntheticDataset", "box_sdf", "box_mesh", "ray_cast_box"]
