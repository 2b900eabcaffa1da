"""The colour of fused points: a view's image sampled at its depth-map pixels."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from fastmvs_cli.errors import FusionError
from fastmvs_cli.fusion.inputs import ImageSource
from fastmvs_cli.images import imread


class ViewColour:
    """Colour of a scene view sampled straight at the depth-map pixels: a callable ``(h, w) ->
    BGR [h, w, 3]`` for :attr:`FuseInput.image`.

    The image file is decoded at a reduced size when it is a JPEG and the depth map is at least 2x
    smaller than the file (libjpeg's DCT scaling: DTU's 1600x1200 -> 400x300 for 640x480 depth
    maps, about 4x less decoding), then bilinearly sampled where each depth pixel centre falls:
    depth (u_d) -> network (u_d * W / w) -> file ((u + x0) / sx) -> decoded (/ its reduction).
    """

    sized = True
    _REDUCED = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}

    def __init__(self, view):
        self.view = view

    def __call__(self, h: int, w: int) -> np.ndarray:
        v = self.view
        sx, sy = v.scale
        x0, y0 = v.crop
        fx, fy = w / v.camera.width, h / v.camera.height  # network -> depth map
        r = 1
        if Path(v.path).suffix.lower() in (".jpg", ".jpeg"):
            r = next((k for k in (8, 4, 2) if sx * fx * k <= 1.0 and sy * fy * k <= 1.0), 1)
        img = imread(v.path, self._REDUCED.get(r, cv2.IMREAD_COLOR))
        if img is None:
            raise FusionError(f"{v.path}: cannot read the image of view {v.name}; replace it or remove it from the model")
        W0 = v.image_camera.width if v.image_camera is not None else img.shape[1] * r
        H0 = v.image_camera.height if v.image_camera is not None else img.shape[0] * r
        rx, ry = img.shape[1] / W0, img.shape[0] / H0  # file -> decoded
        u = ((np.arange(w, dtype=np.float32) + 0.5) / fx + x0) / sx * rx - 0.5  # cv2: centres at integers
        vv = ((np.arange(h, dtype=np.float32) + 0.5) / fy + y0) / sy * ry - 0.5
        map_x = np.broadcast_to(u[None, :], (h, w)).astype(np.float32)
        map_y = np.broadcast_to(vv[:, None], (h, w)).astype(np.float32)
        return cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def load_colour(src: ImageSource, h: int, w: int, stem: str) -> np.ndarray:
    """RGB uint8 [h, w, 3] from a BGR image of any size (grey when there is none)."""
    if src is None:
        return np.full((h, w, 3), 128, np.uint8)
    if callable(src):
        img = src(h, w) if getattr(src, "sized", False) else src()
    elif isinstance(src, (str, Path)):
        img = imread(src, cv2.IMREAD_COLOR)
        if img is None:
            raise FusionError(f"{src}: cannot read the image of view {stem}; check the file")
    else:
        img = src
    img = np.asarray(img)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    if img.shape[:2] != (h, w):
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(img[..., ::-1])
