"""A stage of a build (geometry, or the render set of one scene): the bottom floor of
`pipeline/`, plain data that every other file of the package's pipeline may import."""

from __future__ import annotations

from dataclasses import dataclass

from ..config import SceneConfig, stable_hash
from ..shards.schema import GEOMETRY_DIR, RENDERS_DIR


@dataclass(frozen=True)
class Stage:
    """One stage of a build: geometry, or the render set of one scene.

    key: the stage's configuration hash (what its shards and its unit list in the index are
    stamped with); scene and backgrounds (the photo files a photo scene draws from) only for
    render stages.
    """

    kind: str                   # "geometry" | "render"
    name: str                   # "geometry" or the render set's name
    directory: str              # "geometry" or "renders/<name>"
    key: str
    scene: SceneConfig | None = None
    backgrounds: tuple[str, ...] = ()

    @property
    def index_name(self) -> str:
        """The stage's name in the index (its unit list and its failures):
        geometry | render:<name>."""
        return "geometry" if self.kind == "geometry" else f"render:{self.name}"

    @classmethod
    def from_index_name(cls, index_name: str, key: str) -> "Stage":
        """The stage an index name stands for (no scene: enough to merge a saved result)."""
        kind, _, name = index_name.partition(":")
        if kind == "geometry":
            return cls("geometry", "geometry", GEOMETRY_DIR, key)
        if kind != "render" or not name:
            raise ValueError(f"not a stage's index name: {index_name!r}")
        return cls("render", name, f"{RENDERS_DIR}/{name}", key)

    @property
    def scene_name(self) -> str | None:
        return self.name if self.kind == "render" else None

    def object_key(self, source_sha256: str) -> str:
        """An object's key in this stage: its output is current while this is unchanged
        (the index stores it as ``geometry_key`` / ``render_keys[<name>]``)."""
        return stable_hash(self.key, source_sha256)

    def is_done(self, entry: dict, object_key: str) -> bool:
        """Whether the index entry holds this stage's output made with ``object_key``."""
        if self.kind == "geometry":
            return bool(entry.get("geometry")) and entry.get("geometry_key") == object_key
        return bool(entry.get("renders", {}).get(self.name)) and \
            entry.get("render_keys", {}).get(self.name) == object_key


__all__ = ["Stage"]
