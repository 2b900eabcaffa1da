"""From rendered radiance to an 8-bit photo: exposure, tone curve, blur, sensor noise, JPEG.

Each view draws its own settings (:class:`Exposure`) so that views differ like real photos do.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from fastmvs_cli.synthetic.config import SyntheticConfig


_GAMMA_LUT = (np.linspace(0.0, 1.0, 4096) ** (1 / 2.2) * 255.0).astype(np.float32)


@dataclass
class Exposure:
    """Per-view camera settings (saved in gt/scene.json)."""

    gain: float = 1.0  # multiplies linear radiance
    blur_sigma: float = 0.0  # Gaussian blur in pixels
    noise_sigma: float = 0.0  # read noise std in 8-bit levels
    jpeg_quality: int | None = None  # None: lossless PNG

    def to_dict(self) -> dict:
        return asdict(self)


def draw_exposure(rng: np.random.Generator, cfg: SyntheticConfig) -> Exposure:
    """Random per-view settings within the limits of ``cfg``."""
    g, b, j = rng.normal(), rng.uniform(), int(rng.integers(-5, 6))  # always drawn: options change only themselves
    gain = float(np.exp(g * cfg.exposure_sigma))
    blur = float(b * cfg.blur_sigma)
    q = None if cfg.jpeg_quality is None else int(np.clip(cfg.jpeg_quality + j, 30, 100))
    return Exposure(gain, blur, float(cfg.noise_sigma), q)


def to_photo(colour: np.ndarray, exposure: Exposure, rng: np.random.Generator) -> np.ndarray:
    """Linear RGB [H, W, 3] float -> BGR uint8 [H, W, 3] (gamma 1/2.2, blur, noise; JPEG is applied when writing)."""
    # tone curve (gamma 1/2.2) through a 4096-entry table: much faster than a power per pixel
    idx = (np.clip(colour * np.float32(exposure.gain * 4095.0), 0.0, 4095.0) + 0.5).astype(np.uint16)
    img = _GAMMA_LUT[idx]
    if exposure.blur_sigma > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), exposure.blur_sigma)
    if exposure.noise_sigma > 0:
        # read noise plus shot noise whose variance grows with the signal
        std = exposure.noise_sigma * np.sqrt(0.5 + img / 128.0)
        img = img + rng.normal(size=img.shape).astype(np.float32) * std
    return np.ascontiguousarray(np.clip(np.round(img), 0, 255).astype(np.uint8)[..., ::-1])


def encode(img_bgr: np.ndarray, exposure: Exposure) -> tuple[bytes, str]:
    """Encode a photo -> (file bytes, extension): JPEG at the view's quality, else PNG (fast compression)."""
    if exposure.jpeg_quality is not None:
        ok, buf = cv2.imencode(".jpg", img_bgr, [cv2.IMWRITE_JPEG_QUALITY, exposure.jpeg_quality])
        ext = ".jpg"
    else:
        ok, buf = cv2.imencode(".png", img_bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        ext = ".png"
    if not ok:
        raise RuntimeError("OpenCV could not encode a synthetic image")
    return buf.tobytes(), ext
