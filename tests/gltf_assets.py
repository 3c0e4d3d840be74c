"""glTF test assets made here, at test time: small scenes written as GLB files by a numpy glTF
writer (JSON + one binary buffer, embedded PNG textures encoded with zlib), laid out as an
Objaverse download: ``glbs/<shard>/<uid>.glb``, ``object-paths.json`` ({uid: path}) and an
LVIS-style ``lvis-annotations.json`` ({category: [uid, ...]}). No downloaded file is used.
Generation takes well under a second and is deterministic (same bytes every run); the uids
are the md5 of ``shapegen-test/<name>``.

The assets (``UID`` keys) and what each covers:

- ``box``: a unit cube (12 faces, 24 vertices with normals and UVs) under a root node whose
  ``matrix`` turns it about x (a node matrix on a parent). Its base-colour texture is an
  embedded 64x64 PNG checker of sky blue and green cells on white (``BOX_BLUE``,
  ``BOX_GREEN``): rendered with the asset's materials the RGB shows blue and green, a
  replaced surface shows neither. The image lives in a bufferView, so a test can take it out
  as a .png beside a .gltf.
- ``emissive``: the same cube and texture, the texture also its ``emissiveTexture`` with
  ``emissiveFactor`` [1, 1, 1] (the same geometry: rendered under the box's uid, the same
  mask and a brighter RGB).
- ``truck``: a toy truck of several nodes with transforms (a root with translation and a
  uniform scale; a body node with a translation; two wheel nodes with translation and a
  quaternion rotation) and one wheel mesh used by both wheel nodes (an instanced mesh). The
  body mesh has three primitives with three materials: the chassis (768 faces), the cabin
  (432) and the windows (96, two slabs on the cabin's sides); each wheel is a 64-sided
  cylinder (252 faces), along z after its node's rotation, one per axle at x = -/+0.6
  (``TRUCK_FACES`` = 1,800 in all). An animation moves the rear wheel far away from its
  node's translation at its first key, so a renderer that kept animations would pose the
  scene differently from the geometry stage.
- ``alpha``: three textured test planes side by side in front of a panel. The planes share
  an RGBA texture, an orange checker whose alpha is 1 and 0 in alternate cells (nearest
  filtering: sharp cut-outs), with alphaMode OPAQUE (``TestOpaque``), BLEND (``TestBlend``)
  and MASK with the default cutoff (``TestMask``), double-sided. The panel behind them (node
  ``Panel``, a thin slab: seen edge-on it still shows) has a base-colour texture, a
  metallic-roughness texture (roughness stripes, a metallic band) and a normal map of strong
  sine bumps (tilted by up to about 38 degrees, more than 3 almost everywhere), so removing
  ``normalTexture`` changes the normal pass on the panel. The metallic-roughness texture is
  imported and rendered with the rest, but no test checks its effect on the RGB.
- ``rigged``: a skinned cylinder (284 faces) with a skin of two joints (``Bone``,
  ``Bone.001``) under a ``Rig`` node with a rotation and translation, the mesh node a sibling
  of the skeleton. The inverse bind matrices say the cylinder is straight; the second
  joint's node transform bends it by 45 degrees. glTF places the skinned mesh by its joints,
  not its own node, and the pipeline renders the rest (bind) pose, so the straight cylinder
  at the ``Rig`` node is what the geometry stage and the renders must both show.

What these do not have that real Objaverse files may: KTX2/webp textures, Draco or meshopt
compression, morph targets, cameras and lights (tests add some to a copy where needed).
"""

from __future__ import annotations

import hashlib
import json
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

NAMES = ("box", "emissive", "truck", "alpha", "rigged")
UID = {n: hashlib.md5(f"shapegen-test/{n}".encode()).hexdigest() for n in NAMES}
SHARD = {"box": "000-000", "emissive": "000-001", "truck": "000-000", "alpha": "000-001",
         "rigged": "000-001"}
PATHS = {UID[n]: f"glbs/{SHARD[n]}/{UID[n]}.glb" for n in NAMES}
CATEGORIES = {"box": ["box", "emissive"], "truck": ["truck"], "signboard": ["alpha"],
              "cylinder": ["rigged"]}
#: faces of each part of the truck (scene_parts of the test module), and of the whole scene
TRUCK_PARTS = {"chassis": 768, "cabin": 432, "windows": 96, "wheel": 252}
TRUCK_FACES = 768 + 432 + 96 + 2 * 252
RIGGED_FACES = 284
BOX_BLUE, BOX_GREEN = (40, 130, 235), (40, 190, 60)

_FLOAT, _UBYTE, _USHORT = 5126, 5121, 5123
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_NEAREST, _LINEAR, _REPEAT = 9728, 9729, 10497


# ----------------------------------------------------------------------------- writers
def png(image: np.ndarray) -> bytes:
    """PNG bytes of an (H, W, 3 or 4) uint8 image (8-bit RGB or RGBA, no filtering)."""
    image = np.ascontiguousarray(image, dtype=np.uint8)
    h, w, c = image.shape
    raw = b"".join(b"\0" + image[r].tobytes() for r in range(h))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    ihdr = struct.pack(">IIBBBBB", w, h, 8, {3: 2, 4: 6}[c], 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw, 9))
            + chunk(b"IEND", b""))


def write_glb(path: Path, gltf: dict, blob: bytes) -> Path:
    """A GLB of this JSON and binary chunk (JSON padded with spaces, binary with zeros)."""
    text = json.dumps(gltf, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    blob = bytes(blob) + b"\0" * (-len(blob) % 4)
    body = (struct.pack("<II", len(text), 0x4E4F534A) + text
            + struct.pack("<II", len(blob), 0x004E4942) + blob)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body)
    return path


class Builder:
    """A glTF 2.0 document and its one binary buffer, built up item by item."""

    def __init__(self):
        self.g = {"asset": {"version": "2.0", "generator": "shapegen tests/gltf_assets.py"},
                  "scene": 0, "scenes": [{"nodes": []}], "nodes": [], "meshes": [],
                  "materials": [], "accessors": [], "bufferViews": [], "images": [],
                  "samplers": [], "textures": []}
        self.blob = bytearray()

    def view(self, data: bytes, target: int | None = None) -> int:
        self.blob += b"\0" * (-len(self.blob) % 4)
        v = {"buffer": 0, "byteOffset": len(self.blob), "byteLength": len(data)}
        if target is not None:
            v["target"] = target
        self.blob += data
        self.g["bufferViews"].append(v)
        return len(self.g["bufferViews"]) - 1

    def accessor(self, arr, ctype: int = _FLOAT, kind: str | None = None,
                 target: int | None = _ARRAY_BUFFER, bounds: bool = False) -> int:
        dtype = {_FLOAT: np.float32, _UBYTE: np.uint8, _USHORT: np.uint16}[ctype]
        arr = np.asarray(arr, dtype=dtype)
        if kind is None:
            kind = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4", 16: "MAT4"}[
                1 if arr.ndim == 1 else arr.shape[1]]
        flat = arr.reshape(len(arr), -1)
        a = {"bufferView": self.view(flat.tobytes(), target), "componentType": ctype,
             "count": len(arr), "type": kind}
        if bounds:
            a["min"] = flat.min(0).astype(float).tolist()
            a["max"] = flat.max(0).astype(float).tolist()
        self.g["accessors"].append(a)
        return len(self.g["accessors"]) - 1

    def texture(self, image: np.ndarray, name: str, filt: int = _LINEAR) -> int:
        self.g["images"].append({"name": name, "mimeType": "image/png",
                                 "bufferView": self.view(png(image))})
        self.g["samplers"].append({"magFilter": filt, "minFilter": filt, "wrapS": _REPEAT,
                                   "wrapT": _REPEAT})
        n = len(self.g["images"]) - 1
        self.g["textures"].append({"sampler": n, "source": n})
        return n

    def material(self, **m) -> int:
        self.g["materials"].append(m)
        return len(self.g["materials"]) - 1

    def primitive(self, part: dict, material: int | None = None) -> dict:
        attrs = {"POSITION": self.accessor(part["pos"], bounds=True),
                 "NORMAL": self.accessor(part["nrm"])}
        if "uv" in part:
            attrs["TEXCOORD_0"] = self.accessor(part["uv"])
        if "joints" in part:
            attrs["JOINTS_0"] = self.accessor(part["joints"], _UBYTE)
            attrs["WEIGHTS_0"] = self.accessor(part["weights"])
        p = {"attributes": attrs, "mode": 4,
             "indices": self.accessor(part["idx"].reshape(-1), _USHORT, "SCALAR",
                                      _ELEMENT_ARRAY_BUFFER)}
        if material is not None:
            p["material"] = material
        return p

    def mesh(self, name: str, prims: list[dict]) -> int:
        self.g["meshes"].append({"name": name, "primitives": prims})
        return len(self.g["meshes"]) - 1

    def node(self, root: bool = False, **n) -> int:
        self.g["nodes"].append(n)
        i = len(self.g["nodes"]) - 1
        if root:
            self.g["scenes"][0]["nodes"].append(i)
        return i

    def finish(self) -> tuple[dict, bytes]:
        self.blob += b"\0" * (-len(self.blob) % 4)
        g = {k: v for k, v in self.g.items() if v != []}
        g["buffers"] = [{"byteLength": len(self.blob)}]
        return g, bytes(self.blob)


# ----------------------------------------------------------------------------- shapes
def _oriented(pos: np.ndarray, nrm: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Triangles wound counter-clockwise seen from the side their vertex normals face."""
    a, b, c = pos[tri[:, 0]], pos[tri[:, 1]], pos[tri[:, 2]]
    flip = np.einsum("ij,ij->i", np.cross(b - a, c - a), nrm[tri].sum(1)) < 0
    tri = tri.copy()
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return tri


_FACES = [((1, 0, 0), (0, 1, 0), (0, 0, 1)), ((-1, 0, 0), (0, 0, 1), (0, 1, 0)),
          ((0, 1, 0), (0, 0, 1), (1, 0, 0)), ((0, -1, 0), (1, 0, 0), (0, 0, 1)),
          ((0, 0, 1), (1, 0, 0), (0, 1, 0)), ((0, 0, -1), (0, 1, 0), (1, 0, 0))]


def box(lo, hi, n: int = 1) -> dict:
    """An axis-aligned box, each side an n x n grid of quads (12 n^2 faces), flat normals and
    a 0..1 UV square per side."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    s = np.linspace(0.0, 1.0, n + 1)
    ss, tt = [g.reshape(-1) for g in np.meshgrid(s, s, indexing="ij")]
    pos, nrm, uv, tri = [], [], [], []
    ij = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    quads = np.stack([ij[:-1, :-1], ij[1:, :-1], ij[1:, 1:], ij[:-1, 1:]], -1).reshape(-1, 4)
    for normal, u, v in _FACES:
        normal, u, v = map(np.asarray, (normal, u, v))
        unit = 0.5 * normal + (ss[:, None] - 0.5) * u + (tt[:, None] - 0.5) * v
        base = sum(map(len, pos))
        pos.append(lo + (unit + 0.5) * (hi - lo))
        nrm.append(np.tile(normal.astype(float), (len(ss), 1)))
        uv.append(np.column_stack([ss, 1.0 - tt]))
        tri.append(np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]) + base)
    pos, nrm, uv, tri = map(np.concatenate, (pos, nrm, uv, tri))
    return {"pos": pos, "nrm": nrm, "uv": uv, "idx": _oriented(pos, nrm, tri)}


def cylinder(radius: float, y0: float, y1: float, segs: int, rings: int = 1) -> dict:
    """A closed cylinder along y: smooth sides of ``rings`` bands, flat fan caps
    (2 segs rings + 2 (segs - 2) faces)."""
    th = np.linspace(0.0, 2 * np.pi, segs, endpoint=False)
    ring = np.column_stack([np.cos(th), np.zeros(segs), np.sin(th)])
    ys = np.linspace(y0, y1, rings + 1)
    side = np.concatenate([ring * [radius, 0, radius] + [0, y, 0] for y in ys])
    side_n = np.tile(ring, (rings + 1, 1))
    k = np.arange(segs)
    tri = []
    for r in range(rings):
        a, b = r * segs + k, r * segs + (k + 1) % segs
        c, d = b + segs, a + segs
        tri += [np.column_stack([a, b, c]), np.column_stack([a, c, d])]
    pos, nrm = [side], [side_n]
    base = len(side)
    for y, ny in ((y0, -1.0), (y1, 1.0)):
        pos.append(ring * [radius, 0, radius] + [0, y, 0])
        nrm.append(np.tile([0.0, ny, 0.0], (segs, 1)))
        tri.append(np.column_stack([np.full(segs - 2, base), base + k[1:-1], base + k[2:]]))
        base += segs
    pos, nrm, tri = np.concatenate(pos), np.concatenate(nrm), np.concatenate(tri)
    uv = np.column_stack([np.arctan2(pos[:, 2], pos[:, 0]) / (2 * np.pi) + 0.5,
                          (pos[:, 1] - y0) / (y1 - y0)])
    return {"pos": pos, "nrm": nrm, "uv": uv, "idx": _oriented(pos, nrm, tri)}


def quad(x0: float, x1: float, y0: float, y1: float, z: float) -> dict:
    """A rectangle in the plane z facing +z (two faces), UVs 0..1."""
    pos = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], float)
    return {"pos": pos, "nrm": np.tile([0.0, 0.0, 1.0], (4, 1)),
            "uv": np.array([[0, 1], [1, 1], [1, 0], [0, 0]], float),
            "idx": np.array([[0, 1, 2], [0, 2, 3]])}


def merge(*parts: dict) -> dict:
    out, base = {k: [] for k in parts[0]}, 0
    for p in parts:
        for k in out:
            out[k].append(p[k] + base if k == "idx" else p[k])
        base += len(p["pos"])
    return {k: np.concatenate(v) for k, v in out.items()}


def _quat(axis, degrees: float) -> list[float]:
    h = np.radians(degrees) / 2
    return [*(np.asarray(axis, float) * np.sin(h)).tolist(), float(np.cos(h))]


# ----------------------------------------------------------------------------- images
def checker(size: int, cells: int, colors) -> np.ndarray:
    """(size, size, C) cells of the colours in turn along each row of cells."""
    i = np.arange(size) * cells // size
    pick = (i[:, None] * cells + i[None, :] + i[:, None] % 2) % len(colors)
    return np.asarray(colors, np.uint8)[pick]


def box_texture() -> np.ndarray:
    white = (255, 255, 255)
    return checker(64, 8, [white, BOX_BLUE, white, BOX_GREEN])


def alpha_texture() -> np.ndarray:
    return checker(64, 4, [(240, 120, 30, 255), (240, 120, 30, 0)])


def panel_textures() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = 128
    u = (np.arange(n) + 0.5) / n
    uu, vv = np.meshgrid(u, u)
    grey = 150 + 40 * np.sin(2 * np.pi * (3 * uu + 2 * vv)) * np.cos(2 * np.pi * 5 * vv)
    base = np.stack([grey, grey, grey * 0.95], -1)
    rough = np.where((uu * 8).astype(int) % 2 == 0, 0.3, 0.8)
    metal = np.where(vv > 0.5, 1.0, 0.0)
    mr = np.stack([np.zeros_like(uu), rough, metal], -1) * 255
    nx = 0.55 * np.sin(2 * np.pi * 6 * uu + 0.7)
    ny = 0.55 * np.sin(2 * np.pi * 4 * vv + 1.3)
    nm = np.stack([nx, ny, np.ones_like(nx)], -1)
    nm /= np.linalg.norm(nm, axis=-1, keepdims=True)
    return (np.round(base).astype(np.uint8), np.round(mr).astype(np.uint8),
            np.round((nm + 1) / 2 * 255).astype(np.uint8))


# ----------------------------------------------------------------------------- assets
def make_box(emissive: bool = False) -> tuple[dict, bytes]:
    b = Builder()
    tex = b.texture(box_texture(), "checker.png")
    mat = {"name": "Texture", "pbrMetallicRoughness": {"baseColorTexture": {"index": tex},
                                                       "metallicFactor": 0.0}}
    if emissive:
        mat.update(name="TextureEmissive", emissiveTexture={"index": tex},
                   emissiveFactor=[1.0, 1.0, 1.0])
    m = b.material(**mat)
    mesh = b.mesh("Box", [b.primitive(box([-0.5] * 3, [0.5] * 3), m)])
    child = b.node(mesh=mesh, name="Box")
    b.node(root=True, name="Y_UP", children=[child],
           matrix=[1, 0, 0, 0, 0, 0, -1, 0, 0, 1, 0, 0, 0, 0, 0, 1])
    return b.finish()


def make_truck() -> tuple[dict, bytes]:
    b = Builder()
    paint = b.material(name="Paint", pbrMetallicRoughness={
        "baseColorFactor": [0.8, 0.15, 0.1, 1.0], "metallicFactor": 0.3, "roughnessFactor": 0.5})
    cab = b.material(name="Cabin", pbrMetallicRoughness={
        "baseColorFactor": [0.9, 0.9, 0.85, 1.0], "metallicFactor": 0.0})
    glass = b.material(name="Glass", pbrMetallicRoughness={
        "baseColorFactor": [0.2, 0.3, 0.4, 1.0], "metallicFactor": 0.0,
        "roughnessFactor": 0.1})
    rubber = b.material(name="Rubber", pbrMetallicRoughness={
        "baseColorFactor": [0.1, 0.1, 0.1, 1.0], "metallicFactor": 0.0})
    body = b.mesh("Body", [
        b.primitive(box([-1.0, 0.0, -0.4], [1.0, 0.5, 0.4], 8), paint),       # 768 faces
        b.primitive(box([0.4, 0.5, -0.35], [1.0, 1.0, 0.35], 6), cab),        # 432
        b.primitive(merge(box([0.5, 0.6, 0.35], [0.9, 0.9, 0.38], 2),         # 2 x 48
                          box([0.5, 0.6, -0.38], [0.9, 0.9, -0.35], 2)), glass)])
    wheel = b.mesh("Wheel", [b.primitive(cylinder(0.25, -0.45, 0.45, 64), rubber)])  # 252
    body_node = b.node(mesh=body, name="Body", translation=[0.0, 0.3, 0.0])
    turn = _quat((1, 0, 0), 90.0)                    # the cylinder's y axis onto z
    front = b.node(mesh=wheel, name="FrontWheel", translation=[0.6, 0.25, 0.0], rotation=turn)
    rear = b.node(mesh=wheel, name="RearWheel", translation=[-0.6, 0.25, 0.0], rotation=turn)
    b.node(root=True, name="Truck", children=[body_node, front, rear],
           translation=[0.3, -0.1, 0.2], scale=[0.5, 0.5, 0.5])
    # the rear wheel driven away from its node's place (a loader that kept animations would
    # show it at x = -3 at the first key)
    times = b.accessor(np.array([0.0, 1.0]), bounds=True, target=None)
    where = b.accessor(np.array([[-3.0, 0.25, 0.0], [-0.6, 0.25, 0.0]]), target=None)
    b.g["animations"] = [{"name": "Drive", "samplers": [
        {"input": times, "output": where, "interpolation": "LINEAR"}],
        "channels": [{"sampler": 0, "target": {"node": rear, "path": "translation"}}]}]
    return b.finish()


def make_alpha() -> tuple[dict, bytes]:
    b = Builder()
    base, mr, nm = panel_textures()
    t_base, t_mr = b.texture(base, "panel_base.png"), b.texture(mr, "panel_mr.png")
    t_nm = b.texture(nm, "panel_normal.png")
    panel = b.material(name="Panel", pbrMetallicRoughness={
        "baseColorTexture": {"index": t_base}, "metallicRoughnessTexture": {"index": t_mr}},
        normalTexture={"index": t_nm, "scale": 1.0})
    t_alpha = b.texture(alpha_texture(), "alpha_checker.png", _NEAREST)
    slab = box([-1.3, -0.3, -0.25], [1.3, 1.1, -0.2])    # its +z side (z = -0.2) the front
    nodes = [b.node(mesh=b.mesh("Panel", [b.primitive(slab, panel)]), name="Panel")]
    for k, (name, mode) in enumerate((("TestOpaque", "OPAQUE"), ("TestBlend", "BLEND"),
                                      ("TestMask", "MASK"))):
        m = b.material(name=name, alphaMode=mode, doubleSided=True, pbrMetallicRoughness={
            "baseColorTexture": {"index": t_alpha}, "metallicFactor": 0.0})
        x = -0.8 + 0.8 * k
        mesh = b.mesh(name, [b.primitive(quad(x - 0.3, x + 0.3, 0.1, 0.7, 0.0), m)])
        nodes.append(b.node(mesh=mesh, name=name))
    b.node(root=True, name="Scene", children=nodes)
    return b.finish()


def make_rigged() -> tuple[dict, bytes]:
    b = Builder()
    part = cylinder(0.2, 0.0, 2.0, 16, rings=8)                       # 256 + 28 faces
    w1 = np.clip((part["pos"][:, 1] - 0.75) / 0.5, 0.0, 1.0)
    part["joints"] = np.tile([0, 1, 0, 0], (len(w1), 1))
    part["weights"] = np.column_stack([1 - w1, w1, np.zeros_like(w1), np.zeros_like(w1)])
    m = b.material(name="Skin", pbrMetallicRoughness={
        "baseColorFactor": [0.3, 0.6, 0.2, 1.0], "metallicFactor": 0.0})
    mesh = b.mesh("Cylinder", [b.primitive(part, m)])
    # the bind pose (inverse bind matrices): Bone at the Rig's origin, Bone.001 1 up from it,
    # unturned; Bone.001's node turns it 45 degrees, which the rest pose ignores
    ibm = np.stack([np.eye(4), np.eye(4)])
    ibm[1, :3, 3] = [0.0, -1.0, 0.0]
    ibm_acc = b.accessor(ibm.transpose(0, 2, 1).reshape(2, 16), kind="MAT4", target=None)
    tip = b.node(name="Bone.001", translation=[0.0, 1.0, 0.0], rotation=_quat((0, 0, 1), 45.0))
    bone = b.node(name="Bone", children=[tip])
    skinned = b.node(name="Cylinder", mesh=mesh, skin=0)
    b.node(root=True, name="Rig", children=[bone, skinned], translation=[0.4, -0.3, 0.1],
           rotation=_quat((0, 0, 1), 30.0))
    b.g["skins"] = [{"name": "Rig", "joints": [bone, tip], "skeleton": bone,
                     "inverseBindMatrices": ibm_acc}]
    return b.finish()


MAKERS = {"box": make_box, "emissive": lambda: make_box(emissive=True), "truck": make_truck,
          "alpha": make_alpha, "rigged": make_rigged}


def write_tree(root: Path) -> Path:
    """Every asset under ``root`` in Objaverse's layout, with object-paths.json and
    lvis-annotations.json; returns ``root``."""
    root = Path(root)
    for name, make in MAKERS.items():
        write_glb(root / PATHS[UID[name]], *make())
    (root / "object-paths.json").write_text(json.dumps(PATHS, indent=1, sort_keys=True))
    (root / "lvis-annotations.json").write_text(json.dumps(
        {c: sorted(UID[n] for n in names) for c, names in CATEGORIES.items()}, indent=1,
        sort_keys=True))
    return root


@pytest.fixture(scope="session")
def objaverse_tree(tmp_path_factory) -> Path:
    """The generated assets in Objaverse's layout, written once per session (read-only:
    copy a file before changing it)."""
    return write_tree(tmp_path_factory.mktemp("objaverse"))
