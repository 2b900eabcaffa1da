"""The fused cloud in memory: per-view counts and the points, already in the PLY's vertex layout."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class ViewStats:
    """How many pixels of one reference view each filter kept."""

    stem: str
    pixels: int
    """Pixels of the depth map (h * w)."""
    with_depth: int
    """Pixels with a positive, finite depth."""
    photometric: int
    """... of which have confidence >= prob."""
    geometric: int
    """... of which are consistent in >= views neighbours (= points fused from this view)."""
    neighbours: int
    """Neighbours checked."""


def totals_of(stats: list[ViewStats]) -> dict[str, int]:
    """Per-view counts summed over the views: pixels, with_depth, photometric, geometric."""
    keys = ("pixels", "with_depth", "photometric", "geometric")
    return {k: int(sum(getattr(s, k) for s in stats)) for k in keys}


PLY_PROPERTIES = ("x", "y", "z", "nx", "ny", "nz", "red", "green", "blue")

#: One fused point as the PLY stores it (binary little endian, 27 bytes): position and normal
#: (float32, world), colour (uint8 RGB). Points are kept in this layout from fusion to the file.
VERTEX = np.dtype([("xyz", "<f4", (3,)), ("normal", "<f4", (3,)), ("rgb", "u1", (3,))])


def vertex_array(xyz: np.ndarray, normals: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """[N, 3] positions, normals, colours -> [N] :data:`VERTEX` records."""
    out = np.empty(len(xyz), VERTEX)
    out["xyz"], out["normal"], out["rgb"] = xyz, normals, rgb
    return out


@dataclass
class FusedCloud:
    """The fused point cloud. vertices: [N] :data:`VERTEX` records (xyz, normals: [N, 3] float32
    world; rgb: [N, 3] uint8 are views of it); view_index: [N] int32 position of the point's
    reference view in ``stats``; pixel_index: [N] int64 its flat pixel (row * w + col) in that
    view's depth map."""

    vertices: np.ndarray
    stats: list[ViewStats]
    seconds: float = 0.0
    view_index: np.ndarray | None = None
    pixel_index: np.ndarray | None = None
    map_loads: int = 0
    """Depth maps read (each view once when the cache holds all neighbours of consecutive views)."""
    peak_maps: int = 0
    """Most depth maps held in memory at once (bounded by the cache size, whatever the view count)."""

    @property
    def xyz(self) -> np.ndarray:
        return self.vertices["xyz"]

    @property
    def normals(self) -> np.ndarray:
        return self.vertices["normal"]

    @property
    def rgb(self) -> np.ndarray:
        return self.vertices["rgb"]

    @property
    def num_points(self) -> int:
        return int(self.vertices.shape[0])

    def totals(self) -> dict[str, int]:
        """Summed per-view counts (pixels, with_depth, photometric, geometric)."""
        return totals_of(self.stats)
