"""JSON files beside the results (settings, reports, markers), written atomically.

Every JSON file of the project is written by :func:`write_json`: values are made JSON-ready
(:func:`json_ready`), the text is written to a temporary sibling and renamed into place
(:func:`fastmvs_cli.depth_io.atomic_file`), so a reader never sees half a file.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from fastmvs_cli.depth_io import atomic_file


def json_ready(x: Any) -> Any:
    """``x`` with only JSON types: float keys as '%g' strings (thresholds), tuples as lists,
    numpy scalars and arrays as numbers and lists, NaN and infinities as None, paths and any
    other object as ``str``."""
    if isinstance(x, dict):
        return {(f"{k:g}" if isinstance(k, float) else str(k)): json_ready(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_ready(v) for v in x]
    if isinstance(x, np.ndarray):
        return json_ready(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (np.integer, int)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if x is None or isinstance(x, str):
        return x
    return str(x)


def write_json(path: Path, data: Any, indent: int = 1) -> Path:
    """Write ``json_ready(data)`` to ``path`` atomically, with a final newline. -> path."""
    path = Path(path)
    text = json.dumps(json_ready(data), indent=indent, allow_nan=False) + "\n"
    with atomic_file(path) as tmp:
        tmp.write_text(text)
    return path


__all__ = ["json_ready", "write_json"]
