"""Procedural, seamlessly tiling textures and the materials that use them.

Textures are linear RGB float32 ``[S, S, 3]`` in 0..1 with S a power of two; every one tiles
seamlessly (FFT noise is periodic; patterns use whole periods per tile; strokes are drawn
wrapped around the tile; photos are mirror-tiled). A material's richness (contrast) scales the
texture around its mean colour: 1 keeps it, 0 gives a flat, untextured surface.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

log = logging.getLogger("fastmvs")

PHOTO_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}


@dataclass
class Material:
    """Surface appearance: a tiling albedo texture and an optional specular lobe."""

    albedo: np.ndarray  # [S, S, 3] float32 linear RGB in 0..1
    kind: str  # what made the texture ("noise", "strokes", "flat", "photo", ...)
    specular: float = 0.0  # Blinn-Phong strength (0 = Lambertian)
    shininess: float = 40.0  # Blinn-Phong exponent


def fractal_noise(rng: np.random.Generator, size: int, channels: int = 1, beta: float = 1.2,
                  low: float = 1.0, high: float | None = None) -> np.ndarray:
    """Periodic 1/f^beta noise from an FFT, zero mean and unit std per channel. -> [size, size, channels].

    ``low`` / ``high`` bound the spatial frequencies in cycles per tile (``high`` None: Nyquist).
    """
    fy = np.fft.fftfreq(size).astype(np.float32) * size  # cycles per tile
    fx = np.fft.rfftfreq(size).astype(np.float32) * size
    k = np.sqrt(fy[:, None] ** 2 + fx[None, :] ** 2)
    amp = np.where(k >= low, np.power(np.maximum(k, 1e-6), np.float32(-beta)), np.float32(0.0))
    if high is not None:
        amp = amp * np.exp(-((k / np.float32(high)) ** 4))
    # the spectrum of white noise is complex white noise: draw it directly (one inverse FFT, no forward one)
    re, im = rng.standard_normal(size=(2, channels) + amp.shape, dtype=np.float32)
    out = np.fft.irfft2((re + 1j * im) * amp, s=(size, size)).astype(np.float32)
    out -= out.mean(axis=(1, 2), keepdims=True)
    out /= np.maximum(out.std(axis=(1, 2), keepdims=True), 1e-12)
    return np.ascontiguousarray(np.moveaxis(out, 0, -1))


def wrap_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of a tiling image (wrap-around borders). img: [S, S] or [S, S, C]."""
    p = int(np.ceil(3 * sigma)) + 1
    pad = [(p, p), (p, p)] + [(0, 0)] * (img.ndim - 2)
    out = cv2.GaussianBlur(np.pad(img, pad, mode="wrap"), (0, 0), sigma)
    return np.ascontiguousarray(out[p:-p, p:-p])


def random_colour(rng: np.random.Generator, lightness: tuple[float, float] = (0.15, 0.85)) -> np.ndarray:
    """A random linear RGB colour [3] of moderate saturation."""
    grey = rng.uniform(*lightness)
    tint = rng.normal(scale=0.12, size=3)
    return np.clip(grey + tint - tint.mean(), 0.02, 0.98).astype(np.float32)


def _colourise(rng: np.random.Generator, channels: np.ndarray, contrast: float) -> np.ndarray:
    """Map zero-mean noise channels [S, S, C] to colour around a random base colour."""
    base = random_colour(rng)
    mix = rng.normal(scale=0.25, size=(channels.shape[-1], 3)) + rng.normal(size=(channels.shape[-1], 1))
    mix /= np.maximum(np.abs(mix).sum(0, keepdims=True), 1e-6)
    return base + contrast * (channels @ mix.astype(np.float32))


def noise_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """Multi-scale coloured noise (1/f^beta with a random slope and fine-scale cut-off)."""
    beta = rng.uniform(0.6, 1.6)
    high = size / rng.choice([2.0, 4.0, 8.0, 16.0])
    n = fractal_noise(rng, size, 3, beta=beta, high=high)
    return _colourise(rng, n, rng.uniform(0.12, 0.3))


def blotch_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """Sharp-edged patches (thresholded noise) of two to four colours, plus faint fine noise."""
    n = fractal_noise(rng, size, 1, beta=rng.uniform(1.0, 2.0), high=size / rng.choice([8.0, 16.0, 32.0]))[..., 0]
    k = int(rng.integers(2, 5))
    edges = np.quantile(n, np.linspace(0, 1, k + 1)[1:-1])
    labels = np.digitize(n, edges)
    colours = np.stack([random_colour(rng) for _ in range(k)])
    out = colours[labels]
    return out + 0.04 * fractal_noise(rng, size, 1, beta=0.8)


def pattern_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """Checkers, stripes, dots or a grid with whole periods per tile (so it tiles)."""
    y, x = (np.mgrid[0:size, 0:size] + 0.5) / size  # [S, S] in 0..1
    kind = rng.choice(["checker", "stripes", "dots", "grid"])
    a, b = random_colour(rng), random_colour(rng)
    if np.abs(a - b).mean() < 0.15:
        b = np.clip(1.0 - a, 0.02, 0.98)
    kx, ky = (int(v) for v in rng.integers(3, 24, 2))
    if kind == "checker":
        m = (np.floor(x * kx) + np.floor(y * ky)) % 2
    elif kind == "stripes":
        j = int(rng.integers(-4, 5))
        m = (np.sin(2 * np.pi * (kx * x + j * y)) > rng.uniform(-0.5, 0.5)).astype(np.float32)
    elif kind == "dots":
        fx, fy = (x * kx) % 1 - 0.5, (y * kx) % 1 - 0.5
        m = (fx ** 2 + fy ** 2 < rng.uniform(0.05, 0.2)).astype(np.float32)
    else:
        w = rng.uniform(0.05, 0.25)
        m = (((x * kx) % 1 < w) | ((y * ky) % 1 < w)).astype(np.float32)
    m = wrap_blur(m.astype(np.float32), 0.7)
    out = a + m[..., None] * (b - a)
    return out + 0.05 * fractal_noise(rng, size, 1, beta=1.0)


def stroke_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """Random lines, arcs and scribbles over a noisy base, drawn wrapped around the tile."""
    out = np.ascontiguousarray(noise_texture(rng, size) * rng.uniform(0.3, 1.0) + random_colour(rng) * 0.3)
    n = int(rng.integers(30, 200))
    for _ in range(n):
        col = tuple(float(c) for c in random_colour(rng, (0.0, 1.0)))
        th = int(rng.integers(1, max(2, size // 48)))
        shape = rng.integers(0, 3)
        p0 = rng.uniform(0, size, 2)
        if shape == 0:  # straight line
            p1 = p0 + rng.normal(scale=size / 6, size=2)
            pts = [p0, p1]
        elif shape == 1:  # scribble
            steps = rng.normal(scale=size / 40, size=(int(rng.integers(4, 12)), 2)).cumsum(0)
            pts = list(p0 + steps)
        else:  # circle
            pts = None
            r = float(rng.uniform(size / 60, size / 8))
        for dx in (-size, 0, size):
            for dy in (-size, 0, size):
                off = np.array([dx, dy])
                if pts is None:
                    c = tuple(int(v) for v in p0 + off)
                    cv2.circle(out, c, int(r), col, th, cv2.LINE_AA)
                else:
                    poly = np.round(np.array(pts) + off).astype(np.int32)
                    cv2.polylines(out, [poly], False, col, th, cv2.LINE_AA)
    return out


def photo_texture(path: Path, size: int, rng: np.random.Generator | None = None) -> np.ndarray | None:
    """A photo as a texture: a square crop, sRGB -> linear, mirror-tiled to tile seamlessly.

    rng None: the centre square; else a random square of 1/4 to all of the short side at a random
    place, so a few photos give many different textures (fine detail or a whole wall).
    """
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        log.warning("%s: not a readable image; skipped as a texture", path)
        return None
    h, w = img.shape[:2]
    s = min(h, w)
    if rng is None:
        y0, x0 = (h - s) // 2, (w - s) // 2
    else:
        s = min(s, max(8, int(round(s * rng.uniform(0.25, 1.0)))))  # tiny photos: all of it
        y0, x0 = int(rng.integers(0, h - s + 1)), int(rng.integers(0, w - s + 1))
    img = img[y0:y0 + s, x0:x0 + s]
    half = cv2.resize(img, (size // 2, size // 2), interpolation=cv2.INTER_AREA)
    rgb = (half[..., ::-1].astype(np.float32) / 255.0) ** 2.2
    top = np.concatenate([rgb, rgb[:, ::-1]], axis=1)
    return np.ascontiguousarray(np.concatenate([top, top[::-1]], axis=0))


def list_photos(folder: str | Path | None) -> list[Path]:
    """Image files in a folder (sorted), for photo textures."""
    if folder is None:
        return []
    folder = Path(folder)
    if not folder.is_dir():
        from fastmvs_cli.errors import FastMVSError

        raise FastMVSError(f"{folder}: photo texture folder not found; pass an existing folder of images")
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in PHOTO_SUFFIXES)


def grain_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """Fine speckle down to the texel scale (flat spectrum), over a faint large-scale variation."""
    fine = fractal_noise(rng, size, 1, beta=rng.uniform(0.2, 0.8), low=size / 16)
    coarse = fractal_noise(rng, size, 3, beta=1.5)
    base = random_colour(rng)
    return base + rng.uniform(0.08, 0.25) * fine + 0.05 * coarse


def mixed_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """Blotches, then strokes, then grain: structure at every scale."""
    out = blotch_texture(rng, size)
    strokes = stroke_texture(rng, size)
    mask = (fractal_noise(rng, size, 1, beta=1.5)[..., 0] > rng.uniform(-0.5, 0.8))[..., None]
    out = np.where(mask, strokes, out)
    return out + rng.uniform(0.03, 0.12) * fractal_noise(rng, size, 1, beta=0.5, low=size / 16)


GENERATORS = {
    "noise": noise_texture,
    "blotch": blotch_texture,
    "pattern": pattern_texture,
    "strokes": stroke_texture,
    "grain": grain_texture,
    "mixed": mixed_texture,
}


def random_material(rng: np.random.Generator, size: int, richness: float | None, untextured_fraction: float,
                    glossy_fraction: float, specular: tuple[float, float], photos: list[Path],
                    kind: str | None = None, photo_fraction: float = 0.5) -> Material:
    """One random material; ``kind`` forces a texture kind ("flat", "photo" or a GENERATORS key).

    The same random numbers are drawn whatever the options, and the texture itself comes from a
    child generator, so changing an option (say glossy_fraction) changes only what it is about:
    the other materials of a scene stay the same.
    """
    u_flat, u_photo, u_gloss, u_white, u_rich, ks, shininess, grey = rng.uniform(size=8)
    which = int(rng.integers(1 << 30))
    tex_rng = np.random.default_rng(rng.integers(1 << 62))
    if kind is None:
        if u_flat < untextured_fraction:
            kind = "flat"
        elif photos and u_photo < photo_fraction:
            kind = "photo"
        else:
            kind = list(GENERATORS)[which % len(GENERATORS)]
    tex = None
    if kind == "photo" and photos:
        tex = photo_texture(photos[which % len(photos)], size, tex_rng)
    if tex is None and kind == "photo":
        kind = "noise"
    if kind == "flat":
        colour = np.full(3, 0.75 + 0.2 * grey, np.float32) if u_white < 0.6 else random_colour(tex_rng)
        tex = np.broadcast_to(colour, (size, size, 3))
    elif tex is None:
        tex = GENERATORS[kind](tex_rng, size)
    r = 0.3 + 0.7 * float(u_rich) if richness is None else float(richness)
    if kind != "flat" and r < 1.0:
        mean = tex.reshape(-1, 3).mean(0)
        tex = mean + r * (tex - mean)
    tex = np.clip(tex, 0.0, 1.0).astype(np.float32)
    spec = float(specular[0] + ks * (specular[1] - specular[0])) if u_gloss < glossy_fraction else 0.0
    return Material(np.ascontiguousarray(tex), kind, spec, float(20.0 + 100.0 * shininess))


def mipmaps(materials: list[Material]) -> list[np.ndarray]:
    """Box-filtered mip levels of all albedos stacked: level l is [T, S/2^l, S/2^l, 3], down to 4x4."""
    level = np.stack([m.albedo for m in materials]).astype(np.float32)  # [T, S, S, 3]
    levels = [level]
    while level.shape[1] > 4:
        t, s = level.shape[:2]
        level = level.reshape(t, s // 2, 2, s // 2, 2, 3).mean(axis=(2, 4))
        levels.append(level)
    return levels
