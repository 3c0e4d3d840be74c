"""Background photos: listing, sizes and crops (numpy and Pillow; no bpy here)."""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import numpy as np
from PIL import Image

from ..errors import InputError
from .post import srgb_decode

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}


def bundled_backgrounds() -> Path:
    """The photos shipped with the package."""
    return Path(__file__).resolve().parents[1] / "samples" / "backgrounds"


def list_photos(folder: str | Path) -> list[Path]:
    """Every image under ``folder`` (a SUN397-style tree), sorted so draws are reproducible."""
    folder = Path(folder)
    return sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES
                  and p.is_file())


def resolve_backgrounds(directory: str | Path | None) -> tuple[str, ...]:
    """The photo files a photo scene draws from: every image under ``directory`` (sorted),
    the bundled photos when None. The one place a background folder is resolved; InputError
    names the folder when it is missing or holds none."""
    d = Path(directory) if directory else bundled_backgrounds()
    if not d.is_dir():
        raise InputError(f"{d}: background folder not found")
    files = tuple(str(p) for p in list_photos(d))
    if not files:
        raise InputError(f"{d}: no background photos (.jpg, .png, ...) found")
    return files


def photo_sizes(paths: list[Path]) -> list[tuple[int, int]]:
    """(width, height) of each photo; reads headers only."""
    sizes = []
    for p in paths:
        with Image.open(p) as im:
            sizes.append(im.size)
    return sizes


class PhotoCache:
    """Decoded photos, the most recent ``capacity`` kept."""

    def __init__(self, paths: list[str], capacity: int = 16):
        self.paths = [str(p) for p in paths]
        self.capacity = capacity
        self._cache: OrderedDict[int, Image.Image] = OrderedDict()

    def get(self, i: int) -> Image.Image:
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        with Image.open(self.paths[i]) as im:
            img = im.convert("RGB")  # greyscale, palette and RGBA photos all become RGB
        self._cache[i] = img
        if len(self._cache) > self.capacity:
            self._cache.popitem(last=False)
        return img

    def crop(self, i: int, box: tuple[int, int, int, int], size: int) -> np.ndarray:
        """(size, size, 3) float32 linear RGB of the crop ``box`` of photo ``i``."""
        img = self.get(i).resize((size, size), Image.BILINEAR, box=box)
        return srgb_decode(np.asarray(img, dtype=np.float32) / 255.0).astype(np.float32)


__all__ = ["bundled_backgrounds", "list_photos", "resolve_backgrounds", "photo_sizes", "PhotoCache", "IMAGE_SUFFIXES"]
