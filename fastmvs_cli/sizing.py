"""How an image becomes the network's input: its network size, camera and pixels.

Network size (see :class:`~fastmvs_cli.config.SceneConfig`): the image is resized so that its
longest side is ``max_size`` (bilinear, ``cv2.INTER_LINEAR``; never upscaled unless asked), to
``(W1, H1) = (round(W * s), round(H * s))`` with exact per-axis factors ``sx = W1 / W``,
``sy = H1 / H``. Then (``SceneConfig.pad``):

- ``"edge"`` / ``"reflect"`` (default, the whole frame gets depth): the view's network image is
  the resized image, filled up to even sides ``(Wc, Hc) = (W1 + W1 % 2, H1 + H1 % 2)`` by at most
  one replicated/mirrored column on the right and row at the bottom (``crop = (0, 0)``), so that
  the depth map (half the network image) is exactly ``(ceil(W1 / 2), ceil(H1 / 2))`` with K / 2.
  The depth stage pads it further to a multiple of ``multiple`` (:func:`input_padding`, offsets
  multiples of 8, about centred) and crops the network's outputs back (:mod:`fastmvs_cli.depth`).
- ``"crop"`` (the reference's way): centre-cropped to a multiple of ``multiple`` with offsets
  ``((W1 - Wc) // 2, (H1 - Hc) // 2)``; up to ``multiple - 1`` columns and rows get no depth.

K follows exactly (pixel centres at +0.5): ``crop_intrinsics(scale_intrinsics(K, sx, sy), x0, y0)``
(padding at the right and bottom leaves K as it is); 2D observations follow the same map.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fastmvs_cli.config import SceneConfig
from fastmvs_cli.errors import ProjectError
from fastmvs_cli.geometry import crop_intrinsics, scale_intrinsics


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """A pinhole camera: image size and K [3, 3] (pixel centres at +0.5)."""

    width: int
    height: int
    K: np.ndarray  # [3, 3] float64

    @property
    def params(self) -> list[float]:
        """[fx, fy, cx, cy] as COLMAP's PINHOLE model writes them."""
        return [float(self.K[0, 0]), float(self.K[1, 1]), float(self.K[0, 2]), float(self.K[1, 2])]

    @property
    def model(self) -> str:
        return "PINHOLE"

    @property
    def size(self) -> tuple[int, int]:
        """(W, H)."""
        return (self.width, self.height)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W)."""
        return (self.height, self.width)


@dataclass(frozen=True)
class Fit:
    """How an image of size (W, H) becomes the network image: resize to (W1, H1), then crop (or
    fill at the right and bottom) to (Wc, Hc)."""

    resized: tuple[int, int]  # (W1, H1)
    scale: tuple[float, float]  # (sx, sy) = (W1 / W, H1 / H)
    crop: tuple[int, int]  # (x0, y0); (0, 0) in the pad modes
    size: tuple[int, int]  # (Wc, Hc): multiples of config.multiple ('crop'), else (W1, H1) rounded up to even


PAD_MODES = ("edge", "reflect", "crop")


def network_fit(width: int, height: int, config: SceneConfig = SceneConfig()) -> Fit:
    """Network size of a (width x height) image: longest side max_size, then fill to even sides
    (pad modes) or a centre crop to a multiple (``pad='crop'``)."""
    check_config(config)
    s = config.max_size / max(width, height)
    if s > 1.0 and not config.upscale:
        s = 1.0
    if s == 1.0:
        w1, h1 = width, height
    else:
        w1, h1 = max(1, int(np.floor(width * s + 0.5))), max(1, int(np.floor(height * s + 0.5)))
    if config.pad != "crop":
        return Fit((w1, h1), (w1 / width, h1 / height), (0, 0), (w1 + w1 % 2, h1 + h1 % 2))
    m = config.multiple
    wc, hc = (w1 // m) * m, (h1 // m) * m
    if wc == 0 or hc == 0:
        raise ProjectError(
            f"a {width}x{height} image becomes {w1}x{h1} at --max-size {config.max_size}, smaller than "
            f"{m} px on one side; raise --max-size (or pass --upscale, or leave --pad at edge)")
    return Fit((w1, h1), (w1 / width, h1 / height), ((w1 - wc) // 2, (h1 - hc) // 2), (wc, hc))


def network_camera(camera: PinholeCamera, fit: Fit) -> PinholeCamera:
    """The camera after :func:`network_fit`'s resize and crop (exact for +0.5 pixel centres)."""
    K = crop_intrinsics(scale_intrinsics(camera.K, *fit.scale), *fit.crop)
    return PinholeCamera(fit.size[0], fit.size[1], K)


def pad_array(a: np.ndarray, left: int, top: int, right: int, bottom: int, mode: str) -> np.ndarray:
    """Pad the last two axes of ``a`` ([..., H, W]) by replicating ('edge') or mirroring without
    repeating the border ('reflect') its border pixels. -> [..., top + H + bottom, left + W + right]."""
    if not (left or top or right or bottom):
        return a
    width = [(0, 0)] * (a.ndim - 2) + [(top, bottom), (left, right)]
    if mode == "reflect" and min(a.shape[-2:]) < 2:
        mode = "edge"
    return np.ascontiguousarray(np.pad(a, width, mode="reflect" if mode == "reflect" else "edge"))


def input_padding(size: tuple[int, int], multiple: int) -> tuple[int, int, int, int]:
    """(left, top, right, bottom) that pad a network image of size (W, H) to the network input, a
    multiple of ``multiple`` on each side: about half on each side, left and top multiples of 8 so
    that every output stage (1/2, 1/4, 1/8) crops back exactly."""
    out = []
    for n in size:
        extra = -n % multiple
        lead = (extra // 2) // 8 * 8
        out.append((lead, extra - lead))
    (left, right), (top, bottom) = out
    return left, top, right, bottom


def fit_image(img: np.ndarray, view, pad: str = "edge") -> np.ndarray:
    """Resize (bilinear) and crop an image of the file's size to the view's network size, filling
    a missing last column/row (odd resized sides in the pad modes) by ``pad``.

    img: [H0, W0, C] -> [H, W, C] contiguous.
    """
    h0, w0 = img.shape[:2]
    sx, sy = view.scale
    w1, h1 = int(round(w0 * sx)), int(round(h0 * sy))
    if (w1, h1) != (w0, h0):
        img = cv2.resize(img, (w1, h1), interpolation=cv2.INTER_LINEAR)
    x0, y0 = view.crop
    w, h = view.camera.width, view.camera.height
    img = img[y0:y0 + h, x0:x0 + w]
    if img.shape[:2] != (h, w):
        img = np.moveaxis(pad_array(np.moveaxis(img, -1, 0), 0, 0, w - img.shape[1], h - img.shape[0], pad), 0, -1)
    return np.ascontiguousarray(img)


def check_config(config: SceneConfig) -> None:
    """Refuse scene options that cannot work, before any work."""
    if config.pad not in PAD_MODES:
        raise ProjectError(f"--pad {config.pad!r}: use one of {', '.join(PAD_MODES)}")
    if config.multiple < 8 or config.multiple % 8:
        raise ProjectError(f"SceneConfig.multiple {config.multiple}: must be a positive multiple of 8")
    if config.max_size < config.multiple:
        raise ProjectError(f"--max-size {config.max_size} is below {config.multiple}; the network needs at least {config.multiple} px")


__all__ = ["PinholeCamera", "Fit", "PAD_MODES", "network_fit", "network_camera", "pad_array", "input_padding",
           "fit_image", "check_config"]
