"""Image files as COLMAP reads them, and a cheap check of every image before any work.

Orientation: COLMAP uses the pixels as stored and ignores the EXIF Orientation tag; OpenCV turns a
JPEG by its tag unless ``cv2.IMREAD_IGNORE_ORIENTATION`` is given (Orientation=3: turned by 180
degrees against the poses; 6: width and height swapped). :func:`imread` always passes it.

Damage: libjpeg decodes a truncated JPEG with a grey lower part and only a warning on stderr, so
decoding is no check. :func:`image_size` reads the header instead and refuses incomplete files:
a JPEG must reach its end-of-image marker (FFD9, after the last scan), a PNG must consist of
whole chunks with correct CRCs up to IEND; any other format is decoded by OpenCV (grey, at 1/8
where it can). No pixel is decoded for JPEG or PNG, so checking a whole project costs about a
file read per image.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np

from fastmvs_cli.errors import ProjectError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: JPEG start-of-frame markers (they hold the image size): C0..CF except DHT (C4), JPG (C8), DAC (CC).
_SOF = {m for m in range(0xC0, 0xD0)} - {0xC4, 0xC8, 0xCC}


class ImageFileError(ProjectError):
    """An image file is truncated, damaged or not an image."""


def imread(path: Path | str, flags: int = cv2.IMREAD_COLOR) -> np.ndarray | None:
    """``cv2.imread`` with the EXIF Orientation ignored, as COLMAP reads images (None if undecodable)."""
    if flags != cv2.IMREAD_UNCHANGED:  # UNCHANGED never turns, and -1 | flag would stay -1
        flags |= cv2.IMREAD_IGNORE_ORIENTATION
    return cv2.imread(str(path), flags)


def _fix(path: Path) -> str:
    return f"{path}: {{}}; copy the image again from its source (or remove it from the model)"


def _jpeg_size(path: Path, data: bytes) -> tuple[int, int]:
    """(W, H) of a complete JPEG; ImageFileError when it ends before its EOI marker."""
    bad = _fix(path)
    n, i, size, scans = len(data), 2, None, 0
    while True:
        if i + 2 > n:
            break
        if data[i] != 0xFF:
            raise ImageFileError(bad.format(f"damaged JPEG (no marker at byte {i})"))
        m = data[i + 1]
        if m == 0xFF:                                   # fill byte before a marker
            i += 1
            continue
        if m == 0xD9:                                   # EOI
            if size is None or not scans:
                raise ImageFileError(bad.format("damaged JPEG (no frame or no scan before its end marker)"))
            return size
        if 0xD0 <= m <= 0xD7 or m == 0x01:              # markers without a length
            i += 2
            continue
        if i + 4 > n:
            break
        length = int.from_bytes(data[i + 2:i + 4], "big")
        if m in _SOF and i + 9 <= n:
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            size = (w, h)
        i += 2 + length
        if m == 0xDA:                                   # a scan: entropy-coded data up to the next marker
            scans += 1
            if scans == 1 and size is not None and data.rstrip(b"\x00")[-2:] == b"\xff\xd9":
                return size                             # the usual file: ends right after its EOI marker
            while True:
                j = data.find(b"\xff", i)
                if j < 0 or j + 1 >= n:
                    i = n
                    break
                nxt = data[j + 1]
                if nxt == 0x00 or 0xD0 <= nxt <= 0xD7:  # stuffed byte or restart marker
                    i = j + 2
                elif nxt == 0xFF:
                    i = j + 1
                else:
                    i = j
                    break
    raise ImageFileError(bad.format("truncated JPEG (the file ends before its end-of-image marker FFD9)"))


def _png_size(path: Path, data: bytes) -> tuple[int, int]:
    """(W, H) of a complete PNG: every chunk whole with a correct CRC, up to IEND."""
    bad = _fix(path)
    i, n, size = 8, len(data), None
    while i + 12 <= n:
        length = int.from_bytes(data[i:i + 4], "big")
        kind = data[i + 4:i + 8]
        end = i + 12 + length
        if end > n:
            break
        if zlib.crc32(data[i + 4:i + 8 + length]) != int.from_bytes(data[i + 8 + length:end], "big"):
            raise ImageFileError(bad.format(f"damaged PNG (bad CRC in chunk {kind.decode('latin-1')!r})"))
        if kind == b"IHDR":
            size = struct.unpack(">II", data[i + 8:i + 16])
        if kind == b"IEND":
            if size is None:
                raise ImageFileError(bad.format("damaged PNG (no IHDR chunk)"))
            return size
        i = end
    raise ImageFileError(bad.format("truncated PNG (the file ends before its IEND chunk)"))


def image_size(path: Path | str) -> tuple[int, int]:
    """(W, H) of an image file as stored (EXIF Orientation ignored, like COLMAP), without decoding
    JPEG or PNG pixels. ImageFileError (one line, naming the file) when it is missing, truncated,
    damaged or not an image."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ImageFileError(f"{path}: cannot read the image ({exc.strerror}); check the file and --images") from None
    if not data:
        raise ImageFileError(_fix(path).format("empty file (0 bytes)"))
    if data[:3] == b"\xff\xd8\xff":
        return _jpeg_size(path, data)
    if data[:8] == PNG_SIGNATURE:
        return _png_size(path, data)
    img = imread(path, cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ImageFileError(_fix(path).format("not an image OpenCV can read (empty, damaged or another format)"))
    return int(img.shape[1]), int(img.shape[0])


def check_image_files(files: Iterable[tuple[Path, tuple[int, int] | None]]) -> None:
    """Check (path, expected (W, H) or None) pairs: every file complete and of its camera's size.
    Raises one ImageFileError naming the first bad file (and how many more there are)."""
    problems: list[str] = []
    for path, expected in files:
        try:
            w, h = image_size(path)
        except ImageFileError as exc:
            problems.append(str(exc))
            continue
        if expected is not None and (w, h) != tuple(expected):
            turned = " (turned by 90 degrees? COLMAP uses the pixels as stored, ignoring EXIF orientation)" \
                if (h, w) == tuple(expected) else ""
            problems.append(f"{path}: image is {w}x{h} but its camera in the model is {expected[0]}x{expected[1]}"
                            f"{turned}; use the images the model was made from")
    if problems:
        more = f" (and {len(problems) - 1} more bad images)" if len(problems) > 1 else ""
        raise ImageFileError(problems[0] + more)
