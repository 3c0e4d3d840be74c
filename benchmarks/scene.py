"""Scene checks on built datasets (issue 12): camera distance and where the light comes from.

    python benchmarks/scene.py OUT [OUT ...] [--scenes basic,lrbg] [--sheet OLD NEW FILE.png]

For every render set of every dataset: the camera distance (from ``world_to_camera``, in
normalized units) and, per view, the light direction fitted from the image and the stored
normals (``light_direction``: the lit pixels' shading, luminance / albedo less the world
light, fitted to b . n; direction b / |b| in the camera frame; negative z = from the camera's
side), with the share of views lit from the camera side, the share within 45 degrees of the
camera axis and, where the render set records its lamps, the median angle between the fitted
direction and the recorded lamp. Textured scenes need the albedo pass (``albedo = true``).
``--sheet OLD NEW FILE`` writes a contact sheet of the same views of two objects from two
datasets built alike (before and after a change).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy import ndimage

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from shapegen_data.render.post import srgb_decode  # noqa: E402
from shapegen_data.shards import open_dataset  # noqa: E402


LUMA = np.array([0.2126, 0.7152, 0.0722])


def light_direction(rgb: np.ndarray, normal: np.ndarray, mask: np.ndarray,
                    albedo: np.ndarray | float, ambient: float) -> np.ndarray | None:
    """(3,) unit direction toward the light in the camera frame, or None (too few pixels).

    Lambertian model: linear luminance = albedo * (ambient + b . n) where the surface is lit.
    The direct shading (luminance / albedo - ambient) is fitted to b . n over the lit,
    unclipped pixels; unlit pixels (b . n < 0 clips to 0) and a free constant would bias the
    fit (boxy objects show only two or three normal directions). albedo: (H, W, 3) uint8 sRGB
    (the albedo pass) or one linear value (a Lambertian scene's colour)."""
    m = ndimage.binary_erosion(mask, iterations=1)
    lum = srgb_decode(rgb[m].astype(np.float64) / 255.0) @ LUMA
    if np.ndim(albedo):
        alb = srgb_decode(albedo[m].astype(np.float64) / 255.0) @ LUMA
    else:
        alb = np.full(len(lum), float(albedo))
    shading = lum / np.maximum(alb, 1e-3) - ambient
    n = normal[m].astype(np.float64)
    ok = (lum < 0.98) & (alb > 0.02) & (shading > 0)
    if ok.sum() < 20:
        return None
    lit = ok & (shading > 0.1 * np.percentile(shading[ok], 95))
    b = np.linalg.lstsq(n[lit], shading[lit], rcond=None)[0]
    return b / max(np.linalg.norm(b), 1e-12)


def check(out: Path, scenes: list[str]) -> None:
    ds = open_dataset(out)
    for scene in scenes:
        if scene not in ds.scenes:
            continue
        sc = ds.render_sets[scene]["scene"]
        ambient = float(sc["lights"]["ambient"])
        flat = None
        if sc["material"]["mode"] == "lambertian":
            flat = float(np.mean(sc["material"]["color"]))   # linear base colour
        dist, dirs, truth = [], [], []
        for uid in ds.uids:
            try:
                g = ds._render_group(uid, scene)
            except Exception:  # noqa: BLE001 - failed objects have no renders
                continue
            w2c = g["world_to_camera"][()].astype(np.float64)
            dist += list(np.linalg.norm(np.linalg.inv(w2c)[:, :3, 3], axis=1))
            rgb, normal, mask = g["rgb"][()], g["normal"][()], g["mask"][()]
            albedo = g["albedo"][()] if "albedo" in g else None
            if albedo is None and flat is None:
                break                  # textured without the albedo pass: cannot tell
            for v in range(len(rgb)):
                d = light_direction(rgb[v], normal[v], mask[v],
                                    flat if albedo is None else albedo[v], ambient)
                if d is not None:
                    dirs.append(d)
                    if "light_on" in g:  # the recorded lamp, seen from the object's centre
                        on = g["light_on"][v]
                        t = g["light_position"][v][on].astype(np.float64) - w2c[v][:3, 3]
                        t /= np.linalg.norm(t, axis=1, keepdims=True)
                        truth.append(np.degrees(np.arccos(np.clip(t @ d, -1, 1))).min())
        if not dirs:
            print(f"{out} {scene}: textured and no albedo pass: build with albedo = true")
            continue
        dirs = np.array(dirs)
        tag = " (albedo pass)" if flat is None else ""
        print(f"{out} {scene}{tag}: {len(dist)} views; camera distance {np.mean(dist):.4f} "
              f"(min {np.min(dist):.4f}, max {np.max(dist):.4f}); light from the camera side "
              f"(z < 0) on {100 * np.mean(dirs[:, 2] < 0):.1f} % of {len(dirs)} fitted views; "
              f"within 45 degrees of the camera axis on {100 * np.mean(dirs[:, 2] < -0.7071):.1f} "
              f"%; mean direction {np.round(dirs.mean(0) / np.linalg.norm(dirs.mean(0)), 2)}"
              + (f"; median angle to the recorded lamp {np.median(truth):.1f} degrees"
                 if truth else ""))


def sheet(old: Path, new: Path, png: Path, scenes=("basic", "lrbg"), objects=2, views=2,
          uids: list[str] | None = None):
    from PIL import Image, ImageDraw
    a, b = open_dataset(old), open_dataset(new)
    uids = uids or [u for u in b.uids if u in a.uids][-objects:]
    tiles = []
    for uid in uids:
        for v in range(views):
            row = []
            for scene in scenes:
                for ds in (a, b):
                    row.append(ds.view(uid, scene, v)["rgb"])
            tiles.append(np.concatenate(row, axis=1))
    img = Image.fromarray(np.concatenate(tiles, axis=0))
    res = tiles[0].shape[0]
    d = ImageDraw.Draw(img)
    for k, scene in enumerate(scenes):
        for j, tag in enumerate(("before", "after")):
            d.text(((2 * k + j) * res + 4, 2), f"{scene} {tag}", fill=(255, 0, 0))
    img.save(png, optimize=True)
    print(f"{png}: {img.size[0]} x {img.size[1]}, objects {uids}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("datasets", nargs="*", type=Path)
    ap.add_argument("--scenes", default="basic,lrbg,abc-basic,abc-lrbg")
    ap.add_argument("--sheet", nargs=3, type=Path, metavar=("OLD", "NEW", "PNG"))
    a = ap.parse_args()
    if not a.datasets and not a.sheet:  # `make bench` runs every script bare
        print("scene.py: give built datasets to check (see --help); nothing to time here")
        print("BENCH scene: a check of built datasets, not a timing (no figure, no baseline)")
        return
    for out in a.datasets:
        check(out, a.scenes.split(","))
    if a.sheet:
        sheet(*a.sheet)


if __name__ == "__main__":
    main()
