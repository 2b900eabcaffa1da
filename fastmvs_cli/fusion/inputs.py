"""What fusion reads: a view's depth, confidence and camera (files or arrays) as
:class:`FuseInput`, loaded and filtered into :class:`Maps`, held in a bounded :class:`MapCache`."""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from fastmvs_cli.depth_io import DepthCamera, read_cam_txt, read_pfm
from fastmvs_cli.errors import DepthFileError, FusionError

ImageSource = np.ndarray | Path | str | Callable[[], np.ndarray] | None


@dataclass
class FuseInput:
    """One view to fuse: its depth-map files (or arrays), colour image and neighbour stems.

    depth: ``Path`` to ``<stem>.pfm`` or float32 [h, w] (0 / non-finite = no depth);
    conf: ``Path`` to ``<stem>.conf.pfm``, float32 [h, w], or None (all pixels confidence 1);
    camera: ``Path`` to ``<stem>_cam.txt`` or a :class:`DepthCamera` (K at the depth resolution);
    image: BGR uint8 [H, W, 3] at any size (resized to [h, w]), a path, a callable returning one,
    or None (grey); neighbours: stems of the views its pixels are checked against.
    """

    stem: str
    depth: Path | np.ndarray
    conf: Path | np.ndarray | None
    camera: Path | DepthCamera
    image: ImageSource = None
    neighbours: list[str] = field(default_factory=list)

    @classmethod
    def from_depth_dir(cls, depth_dir: Path, stem: str, image: ImageSource = None,
                       neighbours: Sequence[str] = ()) -> "FuseInput":
        """The files ``depth_dir/<stem>.pfm``, ``<stem>.conf.pfm`` and ``<stem>_cam.txt``."""
        d = Path(depth_dir)
        return cls(stem, d / f"{stem}.pfm", d / f"{stem}.conf.pfm", d / f"{stem}_cam.txt",
                   image, list(neighbours))


@dataclass
class Maps:
    depth: torch.Tensor  # [1, 1, h, w] depth, 0 where filtered out (no depth or conf < prob)
    samplable: torch.Tensor  # [1, 2, h, w] (inverse depth * valid, valid) for bilinear sampling
    K: torch.Tensor  # [1, 3, 3]
    cam_from_world: torch.Tensor  # [1, 4, 4] float64 (relative poses are composed in double precision)
    with_depth: int


def _load_array(src: Path | np.ndarray, what: str) -> np.ndarray:
    if isinstance(src, (str, Path)):
        return read_pfm(Path(src))
    arr = np.asarray(src, dtype=np.float32)
    if arr.ndim != 2:
        raise DepthFileError(f"{what}: expected a [h, w] map, got shape {arr.shape}; pass one map per view")
    return arr


def _load_camera(src: Path | DepthCamera) -> DepthCamera:
    return read_cam_txt(Path(src)) if isinstance(src, (str, Path)) else src


def _name(src, stem: str, what: str) -> str:
    return str(src) if isinstance(src, (str, Path)) else f"{what} of view {stem}"


def load_maps(item: FuseInput, prob: float, device: torch.device) -> Maps:
    depth = _load_array(item.depth, _name(item.depth, item.stem, "depth"))
    cam = _load_camera(item.camera)
    h, w = depth.shape
    if item.conf is None:
        conf = np.ones_like(depth)
    else:
        conf = _load_array(item.conf, _name(item.conf, item.stem, "confidence"))
        if conf.shape != depth.shape:
            raise DepthFileError(
                f"{_name(item.conf, item.stem, 'confidence')}: confidence map is {conf.shape[1]}x{conf.shape[0]} "
                f"but the depth map is {w}x{h}; delete both and rerun `fastmvs depth` for this view")
    K = np.asarray(cam.K, dtype=np.float64)
    if not (np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0 and np.isfinite(cam.cam_from_world).all()):
        raise DepthFileError(f"{_name(item.camera, item.stem, 'camera')}: invalid camera (intrinsics or pose); "
                             "delete it and rerun `fastmvs depth` for this view")
    d = torch.from_numpy(np.ascontiguousarray(depth)).to(device)
    c = torch.from_numpy(np.ascontiguousarray(conf)).to(device)
    has_depth = torch.isfinite(d) & (d > 0)
    valid = has_depth & (c >= prob)
    d = torch.where(valid, d, torch.zeros_like(d))
    inv = torch.where(valid, 1.0 / d.clamp(min=1e-12), torch.zeros_like(d))
    samplable = torch.stack([inv, valid.to(d.dtype)])[None]  # [1, 2, h, w]
    return Maps(
        depth=d[None, None],
        samplable=samplable,
        K=torch.as_tensor(K, dtype=torch.float32, device=device)[None],
        cam_from_world=torch.as_tensor(cam.cam_from_world, dtype=torch.float64, device=device)[None],
        with_depth=int(has_depth.sum()),
    )


class MapCache:
    """LRU cache of loaded maps, keyed by stem (bounded: never all views at once)."""

    def __init__(self, items: dict[str, FuseInput], prob: float, device: torch.device, size: int):
        self.items, self.prob, self.device, self.size = items, prob, device, max(1, size)
        self._maps: OrderedDict[str, Maps] = OrderedDict()
        self.loads = 0
        self.peak = 0  # most maps held at once

    def get(self, stem: str) -> Maps:
        if stem in self._maps:
            self._maps.move_to_end(stem)
            return self._maps[stem]
        if stem not in self.items:
            raise FusionError(f"view {stem!r} is a neighbour but has no depth map input; "
                              "compute its depth map or leave it out of the neighbour lists")
        maps = load_maps(self.items[stem], self.prob, self.device)
        self.loads += 1
        self._maps[stem] = maps
        while len(self._maps) > self.size:
            self._maps.popitem(last=False)
        self.peak = max(self.peak, len(self._maps))
        return maps
