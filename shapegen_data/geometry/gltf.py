"""glTF 2.0 containers (``.glb`` and ``.gltf``) read without decoding their meshes (no bpy).

Both stages need the file's JSON before anything loads it: the geometry stage to refuse a scene
too large to load and to report a truncated or malformed file by name; the render stage to hand
Blender's importer a static copy (animations removed, so every node sits at its own transform
as the geometry stage's loader places it, not at an animation's first frame).
"""

from __future__ import annotations

import base64
import json
import os
import struct
from pathlib import Path
from urllib.parse import quote, unquote

import numpy as np

from ..errors import MeshError

GLTF_SUFFIXES = (".glb", ".gltf")
_MAGIC = b"glTF"
_JSON, _BIN = 0x4E4F534A, 0x004E4942

#: glTF primitive modes -> faces for n indices (4 triangles, 5 strip, 6 fan; points and lines
#: have none).
_FACES = {4: lambda n: n // 3, 5: lambda n: max(n - 2, 0), 6: lambda n: max(n - 2, 0)}


def is_gltf(path: str | os.PathLike) -> bool:
    """Whether the file is a glTF container by its name (.glb or .gltf)."""
    return Path(path).suffix.lower() in GLTF_SUFFIXES


def read_gltf(path: str | os.PathLike) -> tuple[dict, bytes | None]:
    """(the glTF JSON, the GLB's binary chunk or None) of a .glb or .gltf file.

    Raises MeshError naming the file and the cause: not a GLB (magic), a length that disagrees
    with the file (truncated), a malformed chunk, unreadable JSON, or not glTF 2.x.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise MeshError(f"{path}: unreadable ({type(e).__name__}: {e})") from e
    blob = None
    if path.suffix.lower() == ".glb" or data[:4] == _MAGIC:
        if len(data) < 20 or data[:4] != _MAGIC:
            raise MeshError(f"{path}: not a GLB file (no 'glTF' header)")
        _, length = struct.unpack_from("<II", data, 4)
        if length != len(data):
            raise MeshError(f"{path}: truncated or padded GLB (its header says {length} bytes, "
                            f"the file has {len(data)})")
        chunks, at = [], 12
        while at < length:
            if at + 8 > length:
                raise MeshError(f"{path}: malformed GLB (a chunk header runs past the end)")
            size, kind = struct.unpack_from("<II", data, at)
            if at + 8 + size > length:
                raise MeshError(f"{path}: truncated GLB (a {size}-byte chunk runs past the end)")
            chunks.append((kind, data[at + 8:at + 8 + size]))
            at += 8 + size
        if not chunks or chunks[0][0] != _JSON:
            raise MeshError(f"{path}: malformed GLB (the first chunk is not JSON)")
        text = chunks[0][1]
        blob = next((c for k, c in chunks[1:] if k == _BIN), None)
    else:
        text = data
    try:
        gltf = json.loads(text)
    except (ValueError, UnicodeDecodeError) as e:
        raise MeshError(f"{path}: unreadable glTF JSON ({type(e).__name__}: {e})") from e
    if not isinstance(gltf, dict) or not str(gltf.get("asset", {}).get("version", "")
                                             ).startswith("2"):
        raise MeshError(f"{path}: not a glTF 2.0 file (asset.version missing or not 2.x)")
    return gltf, blob


def _scene_nodes(gltf: dict) -> list[int]:
    """Every node reachable from the default scene (or from every scene when none is set),
    with repeats: a node reached twice is drawn twice."""
    nodes = gltf.get("nodes", [])
    scenes = gltf.get("scenes", [])
    if not scenes:  # no scene: glTF says nothing is drawn; loaders take every root node
        children = {c for n in nodes for c in n.get("children", [])}
        roots = [i for i in range(len(nodes)) if i not in children]
    else:
        pick = gltf.get("scene")
        chosen = [scenes[pick]] if isinstance(pick, int) and 0 <= pick < len(scenes) else scenes
        roots = [i for s in chosen for i in s.get("nodes", [])]
    out, stack, depth = [], list(roots), 0
    while stack:
        i = stack.pop()
        if not isinstance(i, int) or not 0 <= i < len(nodes):
            continue
        out.append(i)
        stack.extend(nodes[i].get("children", []))
        depth += 1
        if depth > 10_000_000:  # a cycle in the node graph (invalid glTF)
            raise ValueError("the node hierarchy has a cycle")
    return out


def scene_faces(gltf: dict) -> int:
    """Triangles the scene draws: every primitive of every mesh node, once per instance (a
    mesh used by several nodes counts once per node, and once per EXT_mesh_gpu_instancing
    instance). From accessor counts alone."""
    meshes = gltf.get("meshes", [])
    accessors = gltf.get("accessors", [])
    nodes = gltf.get("nodes", [])
    per_mesh = []
    for m in meshes:
        total = 0
        for p in m.get("primitives", []):
            idx = p.get("indices")
            acc = idx if idx is not None else p.get("attributes", {}).get("POSITION")
            if not isinstance(acc, int) or not 0 <= acc < len(accessors):
                continue
            count = int(accessors[acc].get("count", 0))
            total += _FACES.get(int(p.get("mode", 4)), lambda n: 0)(count)
        per_mesh.append(total)
    faces = 0
    for i in _scene_nodes(gltf):
        m = nodes[i].get("mesh")
        if isinstance(m, int) and 0 <= m < len(per_mesh):
            inst = ((nodes[i].get("extensions") or {}).get("EXT_mesh_gpu_instancing") or {}
                    ).get("attributes", {})
            copies = max([int(accessors[a].get("count", 0)) for a in inst.values()
                          if isinstance(a, int) and 0 <= a < len(accessors)] or [1])
            faces += per_mesh[m] * copies
    return faces


def check_gltf(path: str | os.PathLike, max_faces: int) -> int:
    """The scene's face count (see scene_faces); MeshError naming the file for a malformed
    container or a scene of more than ``max_faces`` triangles (refused before anything is
    decoded, so a huge file costs no memory)."""
    gltf, _ = read_gltf(path)
    try:
        faces = scene_faces(gltf)
    except (ValueError, TypeError, AttributeError) as e:
        raise MeshError(f"{path}: malformed glTF ({type(e).__name__}: {e})") from e
    if faces == 0:
        raise MeshError(f"{path}: no faces (the scene draws no triangles)")
    if faces > max_faces:
        raise MeshError(f"{path}: {faces} faces in the scene, above the limit of {max_faces} "
                        f"(geometry.gltf_max_faces)")
    return faces


def _keep_default_scene(gltf: dict) -> None:
    """Leave only what the default scene draws: Blender's importer also imports the nodes no
    scene names (as roots) and every other scene, where the geometry stage reads the default
    scene alone. Nodes outside it keep their place in the list (indices stay valid) but lose
    their mesh and children."""
    scenes = gltf.get("scenes", [])
    if not scenes:
        return  # no scene: both read every root node
    pick = gltf.get("scene")
    chosen = scenes[pick] if isinstance(pick, int) and 0 <= pick < len(scenes) else None
    if chosen is None:  # no default: the geometry stage reads every scene
        return
    reached = set(_scene_nodes({"nodes": gltf.get("nodes", []), "scenes": [chosen],
                                "scene": 0}))
    for i, node in enumerate(gltf.get("nodes", [])):
        if i not in reached:
            for key in ("mesh", "children", "skin", "camera"):
                node.pop(key, None)
    gltf["scenes"] = [chosen]
    gltf["scene"] = 0


# --------------------------------------------------------------------------- the scene
_DTYPES = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32,
           5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
#: what a normalized integer component divides by (glTF 2.0, "Animations": max(c / m, -1))
_NORM = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0, 5125: 4294967295.0}


class _Reader:
    """Accessors of one glTF file as numpy arrays (buffers: the GLB's binary chunk, data:
    URIs, files beside a .gltf)."""

    def __init__(self, path: Path, gltf: dict, blob: bytes | None):
        self.path, self.gltf, self.blob = path, gltf, blob
        self._buffers: dict[int, bytes] = {}

    def buffer(self, i: int) -> bytes:
        if i not in self._buffers:
            b = self.gltf["buffers"][i]
            uri = b.get("uri")
            if uri is None:
                if self.blob is None or i != 0:
                    raise MeshError(f"{self.path}: buffer {i} has no data")
                data = self.blob
            elif uri.startswith("data:"):
                data = base64.b64decode(uri.split(",", 1)[1])
            else:
                f = self.path.parent / unquote(uri)
                try:
                    data = f.read_bytes()
                except OSError as e:
                    raise MeshError(f"{self.path}: buffer '{uri}' unreadable "
                                    f"({type(e).__name__})") from e
            if len(data) < int(b.get("byteLength", 0)):
                raise MeshError(f"{self.path}: buffer {i} is shorter than its byteLength "
                                f"(truncated)")
            self._buffers[i] = data
        return self._buffers[i]

    def _view(self, view_index: int, offset: int, count: int, dtype, width: int) -> np.ndarray:
        view = self.gltf["bufferViews"][view_index]
        data = self.buffer(int(view["buffer"]))
        item = np.dtype(dtype).itemsize
        start = int(view.get("byteOffset", 0)) + offset
        stride = int(view.get("byteStride") or item * width)
        if count and start + stride * (count - 1) + item * width > len(data):
            raise MeshError(f"{self.path}: an accessor runs past its buffer (truncated)")
        return np.ndarray((count, width), dtype, buffer=data, offset=start,
                          strides=(stride, item)).copy()

    def accessor(self, i: int) -> np.ndarray:
        """(count, width) array; normalized integers as float64 in [-1, 1] or [0, 1]."""
        a = self.gltf["accessors"][i]
        ctype, width, count = int(a["componentType"]), _WIDTH[a["type"]], int(a["count"])
        dtype = _DTYPES[ctype]
        if "bufferView" in a:
            out = self._view(int(a["bufferView"]), int(a.get("byteOffset", 0)), count, dtype,
                             width)
        else:
            out = np.zeros((count, width), dtype)
        sp = a.get("sparse")
        if sp:
            n = int(sp["count"])
            ix = sp["indices"]
            idx = self._view(int(ix["bufferView"]), int(ix.get("byteOffset", 0)), n,
                             _DTYPES[int(ix["componentType"])], 1)[:, 0].astype(np.int64)
            vals = sp["values"]
            out[idx] = self._view(int(vals["bufferView"]), int(vals.get("byteOffset", 0)), n,
                                  dtype, width)
        if a.get("normalized") and ctype in _NORM:
            return np.maximum(out.astype(np.float64) / _NORM[ctype], -1.0)
        return out


def _node_matrix(node: dict) -> np.ndarray:
    """(4, 4) local transform of a glTF node (matrix, column-major, or T @ R @ S)."""
    if "matrix" in node:
        return np.asarray(node["matrix"], dtype=np.float64).reshape(4, 4).T
    x, y, z, w = node.get("rotation", (0.0, 0.0, 0.0, 1.0))
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = np.eye(4)
    m[:3, :3] = r * np.asarray(node.get("scale", (1.0, 1.0, 1.0)), dtype=np.float64)
    m[:3, 3] = node.get("translation", (0.0, 0.0, 0.0))
    return m


def _parents(gltf: dict) -> dict[int, int]:
    return {c: i for i, n in enumerate(gltf.get("nodes", [])) for c in n.get("children", [])}


def _skin_anchor(gltf: dict, skin: dict, parents: dict[int, int]) -> int | None:
    """The node whose world transform places a skinned mesh, as Blender's importer decides
    (io_scene_gltf2 ``mark_bones_and_armas``): the deepest common ancestor of the joints and
    the skeleton, or its parent where that is a joint; None: the scene root (identity)."""
    def path(i):
        out = [i]
        while out[-1] in parents:
            out.append(parents[out[-1]])
        return out[::-1]
    nodes = list(skin.get("joints", [])) + ([skin["skeleton"]] if "skeleton" in skin else [])
    if not nodes:
        return None
    common = path(nodes[0])
    for i in nodes[1:]:
        p = path(i)
        k = 0
        while k < min(len(p), len(common)) and p[k] == common[k]:
            k += 1
        common = common[:k]
    if not common:
        return None
    anchor = common[-1]
    if anchor in skin.get("joints", []):
        anchor = parents.get(anchor)
    return anchor


def load_gltf_scene(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Every triangle the default scene draws -> (vertices (V, 3) float64, faces (F, 3)
    int64) in the file's frame and units (+y up).

    Each mesh node's primitives (triangles, strips, fans) at the node's world transform, once
    per node (instances; EXT_mesh_gpu_instancing's too), morph targets at the node's (else the
    mesh's) default weights, animations ignored. A skinned mesh is in its bind pose as
    Blender's importer places it: its vertices as stored, at the world transform of the node
    that holds its skeleton (see _skin_anchor), not its own node's. Raises MeshError naming
    the file for a malformed or truncated file or an unsupported compression.
    """
    path = Path(path)
    gltf, blob = read_gltf(path)
    for ext in ("KHR_draco_mesh_compression", "EXT_meshopt_compression"):
        if ext in gltf.get("extensionsRequired", []):
            raise MeshError(f"{path}: {ext} is not supported (decompress the file first)")
    try:
        return _flatten(path, gltf, blob)
    except MeshError:
        raise
    except (KeyError, IndexError, TypeError, ValueError) as e:
        raise MeshError(f"{path}: malformed glTF ({type(e).__name__}: {e})") from e


def _flatten(path: Path, gltf: dict, blob: bytes | None) -> tuple[np.ndarray, np.ndarray]:
    reader = _Reader(path, gltf, blob)
    nodes = gltf.get("nodes", [])
    parents = _parents(gltf)
    world: dict[int, np.ndarray] = {}

    def world_of(i: int | None) -> np.ndarray:
        if i is None:
            return np.eye(4)
        if i not in world:
            world[i] = world_of(parents.get(i)) @ _node_matrix(nodes[i])
        return world[i]

    verts, faces, base = [], [], 0
    for i in _scene_nodes(gltf):
        node = nodes[i]
        if "mesh" not in node:
            continue
        mesh = gltf["meshes"][node["mesh"]]
        if "skin" in node:
            m = world_of(_skin_anchor(gltf, gltf["skins"][node["skin"]], parents))
        else:
            m = world_of(i)
        inst = (node.get("extensions") or {}).get("EXT_mesh_gpu_instancing")
        mats = [m] if not inst else [m @ t for t in _instances(reader, inst["attributes"])]
        weights = node.get("weights", mesh.get("weights", []))
        for prim in mesh.get("primitives", []):
            mode = int(prim.get("mode", 4))
            if mode not in (4, 5, 6):
                continue  # points and lines have no faces
            pos = reader.accessor(prim["attributes"]["POSITION"]).astype(np.float64)
            for w, target in zip(weights, prim.get("targets", [])):
                if w and "POSITION" in target:
                    pos = pos + w * reader.accessor(target["POSITION"])
            idx = (reader.accessor(prim["indices"])[:, 0].astype(np.int64)
                   if "indices" in prim else np.arange(len(pos), dtype=np.int64))
            tri = _triangles(idx, mode)
            if len(tri) == 0:
                continue
            if tri.min() < 0 or tri.max() >= len(pos):
                raise MeshError(f"{path}: face indices out of range")
            for t in mats:
                verts.append(pos @ t[:3, :3].T + t[:3, 3])
                faces.append(tri + base)
                base += len(pos)
    if not faces:
        raise MeshError(f"{path}: no faces (the scene draws no triangles)")
    return np.concatenate(verts), np.concatenate(faces)


def _triangles(idx: np.ndarray, mode: int) -> np.ndarray:
    """(F, 3) faces of a primitive's index list (4 triangles, 5 strip, 6 fan)."""
    if mode == 4:
        return idx[:len(idx) // 3 * 3].reshape(-1, 3)
    if len(idx) < 3:
        return np.zeros((0, 3), np.int64)
    k = np.arange(len(idx) - 2)
    if mode == 6:
        return np.column_stack([np.full_like(k, idx[0]), idx[k + 1], idx[k + 2]])
    even = (k % 2) == 0  # strips alternate winding
    return np.column_stack([idx[k], np.where(even, idx[k + 1], idx[k + 2]),
                            np.where(even, idx[k + 2], idx[k + 1])])


def _instances(reader: _Reader, attrs: dict) -> list[np.ndarray]:
    """EXT_mesh_gpu_instancing: one (4, 4) local transform per instance."""
    cols = {k: reader.accessor(v).astype(np.float64) for k, v in attrs.items()
            if k in ("TRANSLATION", "ROTATION", "SCALE")}
    n = max(len(c) for c in cols.values()) if cols else 0
    out = []
    for j in range(n):
        node = {}
        if "TRANSLATION" in cols:
            node["translation"] = cols["TRANSLATION"][j].tolist()
        if "ROTATION" in cols:
            node["rotation"] = cols["ROTATION"][j].tolist()
        if "SCALE" in cols:
            node["scale"] = cols["SCALE"][j].tolist()
        out.append(_node_matrix(node))
    return out


def _inside(path: str, root: str) -> bool:
    p, r = os.path.realpath(path), os.path.realpath(root)
    try:
        return os.path.commonpath([p, r]) == r
    except ValueError:
        return False


def write_static_copy(path: str | os.PathLike, root: str | os.PathLike, out_dir: Path
                      ) -> tuple[Path, list[str]]:
    """A copy of the glTF for Blender's importer -> (path of the copy, warnings).

    Removed from the copy: animations (Blender would pose the nodes at an animation's first
    frame, while the scene's own transforms are what the geometry stage normalizes), cameras
    and punctual lights (the scene preset's camera and lamps are the only ones). A .gltf's
    external files are pointed at by absolute paths; one that leads outside ``root`` or is
    missing is dropped with a warning (an image: the material keeps its factors). Raises
    MeshError as read_gltf does.
    """
    path = Path(path)
    gltf, blob = read_gltf(path)
    warnings: list[str] = []
    gltf.pop("animations", None)
    gltf.pop("cameras", None)
    _keep_default_scene(gltf)
    for n in gltf.get("nodes", []):
        n.pop("camera", None)
        (n.get("extensions") or {}).pop("KHR_lights_punctual", None)
    (gltf.get("extensions") or {}).pop("KHR_lights_punctual", None)
    for kind in ("buffers", "images"):
        for item in gltf.get(kind, []):
            uri = item.get("uri")
            if not isinstance(uri, str) or uri.startswith("data:"):
                continue
            name = unquote(uri)
            target = Path(name) if os.path.isabs(name) else path.parent / name
            if not _inside(str(target), str(root)):
                warnings.append(f"{path}: {kind[:-1]} '{uri}' leads outside the dataset root: "
                                f"refused")
                item.pop("uri")
            elif not target.is_file():
                warnings.append(f"{path}: missing {kind[:-1]} '{uri}'")
                item.pop("uri")
            else:
                # the importer unquotes a uri and joins it to the file's folder: an absolute
                # path survives the join
                item["uri"] = quote(os.path.realpath(target))
    if any("uri" not in b and not (i == 0 and blob is not None)
           for i, b in enumerate(gltf.get("buffers", []))):
        raise MeshError(f"{path}: a buffer is missing or refused ({'; '.join(warnings)})")
    out_dir.mkdir(parents=True, exist_ok=True)
    text = json.dumps(gltf, separators=(",", ":")).encode()
    if blob is None:
        out = out_dir / "model.gltf"
        out.write_bytes(text)
        return out, warnings
    text += b" " * (-len(text) % 4)
    blob += b"\0" * (-len(blob) % 4)
    body = (struct.pack("<II", len(text), _JSON) + text
            + struct.pack("<II", len(blob), _BIN) + blob)
    out = out_dir / "model.glb"
    out.write_bytes(_MAGIC + struct.pack("<II", 2, 12 + len(body)) + body)
    return out, warnings


__all__ = ["GLTF_SUFFIXES", "is_gltf", "read_gltf", "scene_faces", "check_gltf",
           "load_gltf_scene", "write_static_copy"]
