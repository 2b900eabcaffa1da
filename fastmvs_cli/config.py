"""All defaults live here: frozen dataclasses, one documented field each.

The CLI takes its defaults from these classes and never repeats a number. Resolved settings
are saved as JSON beside the outputs (``asdict``), so a result always says how it was made.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

#: Name of the default workspace folder, created inside the project folder (never in images/).
DEFAULT_WORKSPACE_NAME = "fastmvs"


@dataclass(frozen=True)
class SceneConfig:
    """How a COLMAP project becomes network-ready pinhole views."""

    max_size: int = 1280
    """Longest image side after resizing (1600x1200 DTU -> 1280x960, as in the paper)."""
    multiple: int = 64
    """Network images are centre-cropped to a multiple of this (three stride-2 3D stages on 1/8)."""
    upscale: bool = False
    """Allow images smaller than ``max_size`` to be upscaled (never done unless asked)."""


@dataclass(frozen=True)
class ViewConfig:
    """Source-view selection and depth hypotheses per reference view."""

    num_src: int = 4
    """Number of source views per reference view (MVSNet score, best first)."""
    num_depth: int = 96
    """Number D of depth hypotheses; must be a multiple of 8."""
    depth_min: float | None = None
    """Fixed near depth (scene units); None: from the view's sparse points."""
    depth_max: float | None = None
    """Fixed far depth (scene units); None: from the view's sparse points."""
    depth_interval: float | None = None
    """Fixed spacing of the hypotheses; then depth_max = depth_min + (D - 1) * interval."""
    percentile_low: float = 1.0
    """Low percentile of the view's sparse point depths (COLMAP uses 1)."""
    percentile_high: float = 99.0
    """High percentile of the view's sparse point depths (COLMAP uses 99)."""
    margin_low: float = 0.9
    """The near depth is percentile_low * margin_low."""
    margin_high: float = 1.1
    """The far depth is percentile_high * margin_high."""
    min_points: int = 10
    """Views observing fewer sparse points get their range from their neighbours (with a warning)."""
    theta0: float = 5.0
    """MVSNet view-selection score: preferred triangulation angle in degrees."""
    sigma_low: float = 1.0
    """Score width (degrees) below theta0."""
    sigma_high: float = 10.0
    """Score width (degrees) above theta0."""


@dataclass(frozen=True)
class NetworkConfig:
    """Inference settings of Fast-MVSNet."""

    device: str = "auto"
    """'auto' (CUDA when present), 'cpu' or 'cuda[:k]'."""
    half: bool = False
    """Half precision on CUDA where it keeps accuracy."""
    weights: str | None = None
    """Weights file; None: the project's own default weights in weights/."""


@dataclass(frozen=True)
class FuseConfig:
    """Depth-map fusion (photometric and geometric filters of the paper)."""

    prob: float = 0.2
    """Photometric filter: drop pixels whose confidence is below this."""
    eta: float = 0.12
    """Geometric filter: max reprojected inverse-depth discrepancy in pixels."""
    views: int = 3
    """Geometric filter: keep a pixel when at least this many neighbours are consistent."""
    check_views: int | None = None
    """Neighbours checked per view; None: the view's selected sources."""


def to_dict(cfg: Any) -> dict[str, Any]:
    """JSON-ready dict of a config dataclass (paths as strings)."""
    out = asdict(cfg)
    for k, v in out.items():
        if isinstance(v, Path):
            out[k] = str(v)
    return out


def replace_some(cfg: Any, **overrides: Any) -> Any:
    """Copy of ``cfg`` with the overrides that are not None applied (CLI options left unset)."""
    names = {f.name for f in fields(cfg)}
    kw = {k: v for k, v in overrides.items() if v is not None and k in names}
    return type(cfg)(**{**asdict(cfg), **kw})


__all__ = [
    "DEFAULT_WORKSPACE_NAME",
    "SceneConfig",
    "ViewConfig",
    "NetworkConfig",
    "FuseConfig",
    "to_dict",
    "replace_some",
    "field",
]
