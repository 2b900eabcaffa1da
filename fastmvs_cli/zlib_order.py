"""The order in which zlib and pycolmap are loaded into the process (checked on ``import fastmvs_cli``).

pycolmap 4.2's Linux wheel links its own zlib (1.3.2) into ``pycolmap/_core`` and exports its
symbols. When ``_core`` is the first object to load the system's ``libz.so.1`` (as its dependency),
every later zlib user in the process corrupts the heap (measured: Python's ``zlib.compress`` and
OpenCV's PNG encoder, so also what uses them: gzip, zipfile, depth previews, synthetic images):
Python aborts with "free(): invalid pointer" and no traceback. Likely cause: that libz then binds
its internal calls to pycolmap's copies, the first in its lookup scope. Loaded in any other order
(numpy, torch, cv2, zlib or fastmvs_cli imported before pycolmap) it works. So ``import
fastmvs_cli`` loads zlib itself, and refuses to go on, with the fix, when pycolmap got there first
(:func:`check`; ctypes is imported only then).
"""

from __future__ import annotations

import os
import sys


def loaded_objects() -> list[str]:
    """Paths of the shared objects in this process, in the order they were loaded ([] where
    ``dl_iterate_phdr`` is not available: not Linux)."""
    import ctypes

    class Info(ctypes.Structure):
        _fields_ = [("addr", ctypes.c_void_p), ("name", ctypes.c_char_p), ("phdr", ctypes.c_void_p),
                    ("phnum", ctypes.c_uint16)]

    names: list[str] = []

    def collect(info, size, data) -> int:
        names.append((info.contents.name or b"").decode(errors="replace"))
        return 0

    try:
        iterate = ctypes.CDLL(None).dl_iterate_phdr
    except (AttributeError, OSError):
        return []
    callback = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(Info), ctypes.c_size_t, ctypes.c_void_p)(collect)
    iterate(callback, None)
    return names


def pycolmap_loaded_zlib(objects: list[str] | None = None) -> bool:
    """True when pycolmap's extension was loaded before the system zlib and exports a zlib of its
    own (its ``deflateEnd`` is not libz's): the state in which zlib users crash (module docstring)."""
    if "pycolmap" not in sys.modules:
        return False
    objects = loaded_objects() if objects is None else objects
    core = next((k for k, n in enumerate(objects) if "pycolmap" in n and os.path.basename(n).startswith("_core")), None)
    libz = next((k for k, n in enumerate(objects) if os.path.basename(n).startswith("libz.so")), None)
    if core is None or libz is None or libz < core:
        return False
    import ctypes

    try:
        own = ctypes.cast(ctypes.CDLL(objects[core]).deflateEnd, ctypes.c_void_p).value
        system = ctypes.cast(ctypes.CDLL(objects[libz]).deflateEnd, ctypes.c_void_p).value
    except (AttributeError, OSError):
        return False
    return own != system


def check() -> None:
    """ImportError (one line, with the fix) in the state :func:`pycolmap_loaded_zlib` finds."""
    if pycolmap_loaded_zlib():
        raise ImportError("pycolmap was imported before fastmvs_cli (and before anything that loads zlib): with "
                          "pycolmap's bundled zlib every later zlib user in this process aborts Python (PNG files, "
                          "compression); import fastmvs_cli (or numpy) before pycolmap")
