"""Pictures for the report: view sheets (RGB | depth | normals | mask per view), thumbnails
and histograms as inline SVG (numpy and Pillow only)."""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np
from PIL import Image

#: viridis at 7 stops, near (t = 0) to far (t = 1): the same ramp as report.css's `.scale`.
_VIRIDIS = np.array([[253, 231, 37], [144, 215, 67], [53, 183, 121], [33, 145, 140],
                     [49, 104, 142], [68, 57, 131], [68, 1, 84]], dtype=np.float32)
JPEG_QUALITY = 85


def _lut() -> np.ndarray:
    x = np.linspace(0, len(_VIRIDIS) - 1, 256)
    i = np.clip(np.floor(x).astype(int), 0, len(_VIRIDIS) - 2)
    f = (x - i)[:, None]
    return np.round(_VIRIDIS[i] * (1 - f) + _VIRIDIS[i + 1] * f).astype(np.uint8)


_LUT = _lut()


def depth_colors(depth: np.ndarray, mask: np.ndarray, lo: float | None = None,
                 hi: float | None = None) -> tuple[np.ndarray, float, float]:
    """(H, W) planar depth -> (H, W, 3) uint8 viridis, near yellow to far purple, over
    [lo, hi] (default: the view's own min and max on ``mask``); white off the object.
    Returns (image, lo, hi)."""
    img = np.full(depth.shape + (3,), 255, np.uint8)
    if not mask.any():
        return img, 0.0, 0.0
    d = depth[mask].astype(np.float32)
    lo = float(d.min()) if lo is None else lo
    hi = float(d.max()) if hi is None else hi
    t = np.clip(np.round((d - lo) * (255.0 / max(hi - lo, 1e-12))), 0, 255).astype(np.uint8)
    img[mask] = _LUT[t]
    return img, lo, hi


def normal_colors(normal: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, W, 3) camera-frame (OpenCV) unit normals -> (H, W, 3) uint8 in the usual normal-map
    colours (x right -> red, y up -> green, toward the camera -> blue); white off the object."""
    n = normal.astype(np.float32) * np.array([127.5, -127.5, -127.5], np.float32) + 127.5
    img = np.clip(n + 0.5, 0, 255).astype(np.uint8)
    img[~mask] = 255
    return img


def mask_colors(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool -> (H, W, 3) uint8: the silhouette black on white."""
    return np.repeat(np.where(mask, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


def view_sheet(rgb: np.ndarray, depth: np.ndarray, normal: np.ndarray, mask: np.ndarray,
               tile: int, path: Path) -> tuple[int, list[tuple[float, float]]]:
    """Write one JPEG with a row per view: RGB | depth | normals | mask, each at most ``tile``
    pixels square. rgb (V,H,W,3) uint8, depth (V,H,W), normal (V,H,W,3), mask (V,H,W) bool.
    Returns (tile side in pixels as written, [(depth min, depth max)] per view)."""
    side = rgb.shape[1]
    # Depth, normals and mask are sampled at the pixel nearest each tile pixel (never blended
    # with the background), the RGB box-filtered; colour maps then run at tile size.
    pick = np.floor((np.arange(tile) + 0.5) * side / tile).astype(int) if side > tile \
        else np.arange(side)
    rows, ranges = [], []
    for v in range(rgb.shape[0]):
        m = mask[v][np.ix_(pick, pick)]
        lo = hi = None
        if mask[v].any():  # the scale is the whole view's, not the samples'
            on = depth[v][mask[v]]
            lo, hi = float(on.min()), float(on.max())
        d, lo, hi = depth_colors(depth[v][np.ix_(pick, pick)], m, lo, hi)
        ranges.append((lo, hi))
        im = rgb[v]
        if side > tile:
            im = np.asarray(Image.fromarray(im).resize((tile, tile), Image.BOX))
        rows.append(np.concatenate([im, d, normal_colors(normal[v][np.ix_(pick, pick)], m),
                                    mask_colors(m)], axis=1))
    Image.fromarray(np.concatenate(rows, axis=0)).save(path, quality=JPEG_QUALITY)
    return len(pick), ranges


def thumbnail(rgb: np.ndarray, tile: int, path: Path) -> None:
    """One (H, W, 3) uint8 view as a JPEG at most ``tile`` pixels square."""
    im = Image.fromarray(rgb)
    if rgb.shape[0] > tile:
        im = im.resize((tile, round(tile * rgb.shape[1] / rgb.shape[0])), Image.BOX)
    im.save(path, quality=JPEG_QUALITY)


def _fmt(x: float) -> str:
    return f"{x:.0f}" if abs(x) >= 1000 else f"{x:.4g}"


def histogram_svg(values, title: str, *, bins: int = 30, log: bool = False,
                  width: int = 300, height: int = 120) -> str:
    """An inline SVG histogram of ``values`` (finite ones) with its count, range and median;
    ``log`` bins log10 of positive values (face counts, seconds)."""
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    v = v[np.isfinite(v)]
    if log:
        v = v[v > 0]
    cap = html.escape(title)
    if v.size == 0:
        return f'<div class="hist"><div class="cap">{cap}: no values</div></div>'
    data = np.log10(v) if log else v
    lo, hi = float(data.min()), float(data.max())
    if hi <= lo:  # one value: a narrow range around it
        pad = max(abs(lo) * 0.01, 1e-9)
        lo, hi = lo - pad, hi + pad
    counts, edges = np.histogram(data, bins=bins, range=(lo, hi))
    top = max(int(counts.max()), 1)
    bw = width / bins
    bars = "".join(
        f'<rect x="{i * bw:.1f}" y="{height - c / top * (height - 4):.1f}" '
        f'width="{max(bw - 1, 1):.1f}" height="{c / top * (height - 4):.1f}">'
        f'<title>{_fmt(10 ** edges[i] if log else edges[i])} to '
        f'{_fmt(10 ** edges[i + 1] if log else edges[i + 1])}: {c}</title></rect>'
        for i, c in enumerate(counts) if c)
    unlog = (lambda x: 10 ** x) if log else (lambda x: x)
    stats = (f"n {v.size}, min {_fmt(float(v.min()))}, median {_fmt(float(np.median(v)))}, "
             f"max {_fmt(float(v.max()))}" + (" (log axis)" if log else ""))
    axis = (f'<text x="0" y="{height + 12}" font-size="10">{_fmt(unlog(lo))}</text>'
            f'<text x="{width}" y="{height + 12}" font-size="10" text-anchor="end">'
            f'{_fmt(unlog(hi))}</text>')
    return (f'<div class="hist"><div class="cap"><b>{cap}</b><br>{stats}</div>'
            f'<svg width="{width}" height="{height + 14}" role="img" aria-label="{cap}">'
            f'{bars}{axis}</svg></div>')


__all__ = ["depth_colors", "normal_colors", "mask_colors", "view_sheet", "thumbnail",
           "histogram_svg"]
