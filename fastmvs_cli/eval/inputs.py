"""What ``fastmvs eval`` scores against, found in the project: ground truth, masks, cameras.

Ground truth and masks live in the frame of the user's original images; :func:`colmap_camera`
gives that camera (distortion included) and :func:`img_from_cam` its projection, through which
a depth-map pixel's ray is mapped into the original image.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fastmvs_cli.config import EvalConfig
from fastmvs_cli.errors import FastMVSError
from fastmvs_cli.eval.masks import MaskIndex


class EvalError(FastMVSError):
    """Nothing to evaluate, or ground truth that does not fit the project."""


def colmap_camera(info):
    """pycolmap Camera of a scene.CameraInfo (the user's original camera, distortion included)."""
    import pycolmap

    return pycolmap.Camera(model=info.model, width=info.width, height=info.height, params=list(info.params))


def img_from_cam(camera):
    """``xyz_cam [N, 3] -> uv [N, 2]``: pycolmap's projection of ``camera`` (distortion included, +0.5 pixel centres)."""
    def f(xyz_cam: np.ndarray) -> np.ndarray:
        return np.asarray(camera.img_from_cam(np.ascontiguousarray(xyz_cam, dtype=np.float64)), dtype=np.float64)
    return f


def find_gt(project: Path, gt: Path | None, config: EvalConfig) -> dict[str, Path | None]:
    """Paths of the ground truth: depth folder, mesh, points (None where absent)."""
    out: dict[str, Path | None] = {"depth": None, "mesh": None, "points": None}
    if gt is not None and Path(gt).is_file():
        import open3d as o3d

        mesh = o3d.io.read_triangle_mesh(str(gt))
        out["mesh" if len(mesh.triangles) else "points"] = Path(gt)
        return out
    folder = Path(gt) if gt is not None else project / config.gt_folder
    if gt is not None and not folder.is_dir():
        raise EvalError(f"--gt {gt}: not found; give a folder with depth/, mesh.ply or points.ply, or one .ply file")
    if not folder.is_dir():
        return out
    if (folder / "depth").is_dir():
        out["depth"] = folder / "depth"
    for key, name in (("mesh", "mesh.ply"), ("points", "points.ply")):
        if (folder / name).is_file():
            out[key] = folder / name
    if gt is not None and not any(out.values()):
        raise EvalError(f"--gt {gt}: holds none of depth/, mesh.ply, points.ply; check the folder")
    return out


def find_masks(project: Path, mask_dir: Path | None, config: EvalConfig) -> tuple[MaskIndex | None, Path | None]:
    """The mask folder (``--mask-dir`` or PROJECT/masks; None when absent) and the optional list of
    object point ids beside it (None when absent)."""
    folder = Path(mask_dir) if mask_dir is not None else project / config.mask_folder
    if mask_dir is None and not folder.is_dir():
        return None, None
    index = MaskIndex(folder)
    ids = None
    for cand in (project / config.mask_point_ids_file, folder.parent / config.mask_point_ids_file,
                 folder / config.mask_point_ids_file):
        if cand.is_file():
            ids = cand
            break
    return index, ids


__all__ = ["EvalError", "colmap_camera", "img_from_cam", "find_gt", "find_masks"]
