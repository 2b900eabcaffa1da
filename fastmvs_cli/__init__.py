"""fastmvs: Fast-MVSNet multi-view stereo for COLMAP projects.

The public API (fastmvs_cli.api, imported on first use so that ``import fastmvs_cli`` stays quick):
load_scene, load_model, estimate_depth, compute_depth_maps, adapt_model, fuse, reconstruct.

Conventions (stated once, used everywhere; see docs/conventions.md):
- poses are world-to-camera (``cam_from_world``, 4x4): x_cam = R @ x_world + t;
- camera axes x right, y down, z forward; depth is z along the optical axis (not ray length);
- the centre of pixel (row i, col j) is at (u, v) = (j + 0.5, i + 0.5), as in COLMAP;
- units are those of the COLMAP model (millimetres for DTU, metres for most SfM scenes).
"""

import zlib  # noqa: F401  (before pycolmap can load it: fastmvs_cli.zlib_order)

from fastmvs_cli import zlib_order as _zlib_order

_zlib_order.check()

__version__ = "0.1.0"

_API = ("load_scene", "load_model", "estimate_depth", "compute_depth_maps", "adapt_model", "fuse", "reconstruct",
        "DepthEstimate", "FusedPoints")
__all__ = [*_API, "__version__"]


def __getattr__(name: str):
    if name in _API:
        from fastmvs_cli import api

        return getattr(api, name)
    raise AttributeError(f"module 'fastmvs_cli' has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *_API])


class _Package(type(__import__("sys"))):
    """``fastmvs_cli.reconstruct`` is the API function although a submodule has that name: when the
    submodule is imported, the import system's setattr on the package is set aside here, and
    ``from fastmvs_cli.reconstruct import ...`` still finds the module in sys.modules."""

    @property
    def reconstruct(self):
        from fastmvs_cli.api import reconstruct

        return reconstruct

    @reconstruct.setter
    def reconstruct(self, module) -> None:
        pass


__import__("sys").modules[__name__].__class__ = _Package
