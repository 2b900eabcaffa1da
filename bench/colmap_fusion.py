"""COLMAP's own fusion of an exported workspace, for comparing clouds with ours (bench_cloud, bench_fuse).

    from colmap_fusion import colmap_fuse   # in a bench script (bench/ is the script's folder)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fastmvs_cli.export import INPUT_TYPE
from fastmvs_cli.undistort import native_output_to


def colmap_fuse(workspace: Path, output: Path, options: dict | None = None, log_path: Path | None = None):
    """Run ``pycolmap.stereo_fusion`` on a workspace written by ``fastmvs export`` (its log into
    ``log_path``, default WORKSPACE/stereo_fusion.log). -> the fused points (xyz [N, 3], rgb [N, 3] uint8)."""
    import pycolmap

    opts = pycolmap.StereoFusionOptions(**(options or {}))
    log_path = Path(log_path) if log_path else Path(workspace) / "stereo_fusion.log"
    with native_output_to(log_path):
        rec = pycolmap.stereo_fusion(str(output), str(workspace), workspace_format="COLMAP",
                                     input_type=INPUT_TYPE, options=opts, output_type="PLY")
    pts = rec.points3D
    xyz = np.array([p.xyz for p in pts.values()], np.float64).reshape(-1, 3)
    rgb = np.array([p.color for p in pts.values()], np.uint8).reshape(-1, 3)
    return xyz, rgb
