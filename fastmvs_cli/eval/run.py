"""``fastmvs eval``: score whatever a workspace holds against whatever ground truth there is.

Inputs found automatically (each section is skipped when its inputs are absent):

- estimates: ``WORKSPACE/depth/<stem>.pfm`` (+ ``.conf.pfm``, ``_cam.txt``) and ``WORKSPACE/fused.ply``;
- ground truth: ``GT/depth/<stem>.pfm`` (z-depth in the original image's frame), ``GT/mesh.ply``,
  ``GT/points.ply`` (GT defaults to ``PROJECT/gt``; ``--gt`` may also name one .ply file), and
  always the project's own sparse points (track length >= ``min_track``);
- masks: ``PROJECT/masks`` or ``--mask-dir`` (original image frame), and the optional list of
  object point ids (``points3D_ids_inside_all_masks.txt``) in the project or beside the masks.
  Depth maps are scored on the pixels inside their own view's mask; sparse points are those of
  the list, or else those inside the masks' visual hull (with the ``mask_vote`` tolerance), and
  both clouds are cut to that hull.

Sections of the report: ``depth_vs_gt``, ``depth_vs_sparse`` (:func:`~.metrics.summarize` dicts
pooled over views, with ``per_view``), ``cloud_vs_gt`` (:func:`~.cloud.cloud_scores`) and
``cloud_vs_sparse`` (distances of the sparse points to the fused cloud: recall only).

Ground truth and masks live in the frame of the user's original images, depth maps in their own
pinhole camera (``_cam.txt``) with the same pose; a depth-map pixel centre is mapped through its
ray into the original camera (pycolmap's projection, so distorted originals are exact too).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from fastmvs_cli.config import EvalConfig, SceneConfig, to_dict
from fastmvs_cli.depth_io import read_cam_txt, read_pfm, stem_of
from fastmvs_cli.errors import FastMVSError
from fastmvs_cli.json_io import write_json
from fastmvs_cli.eval import cloud as cloud_mod
from fastmvs_cli.eval.masks import MaskIndex, read_mask, read_point_ids, visual_hull
from fastmvs_cli.eval.metrics import (
    DepthPairs, auto_thresholds, dense_pairs, depth_map_pixels_in_image, sample_depth, sample_mask,
    sparse_pairs, summarize,
)

log = logging.getLogger("fastmvs")

DEPTH_DIR = "depth"
FUSED_NAME = "fused.ply"
REPORT_NAME = "eval.json"


class EvalError(FastMVSError):
    """Nothing to evaluate, or ground truth that does not fit the project."""


def _colmap_camera(info):
    """pycolmap Camera of a scene.CameraInfo (the user's original camera, distortion included)."""
    import pycolmap

    return pycolmap.Camera(model=info.model, width=info.width, height=info.height, params=list(info.params))


def _img_from_cam(camera):
    def f(xyz_cam: np.ndarray) -> np.ndarray:
        return np.asarray(camera.img_from_cam(np.ascontiguousarray(xyz_cam, dtype=np.float64)), dtype=np.float64)
    return f


def _find_gt(project: Path, gt: Path | None, config: EvalConfig) -> dict[str, Path | None]:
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


def _find_masks(project: Path, mask_dir: Path | None, config: EvalConfig) -> tuple[MaskIndex | None, Path | None]:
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


def run_eval(project: Path = Path("."), workspace: Path | None = None, gt: Path | None = None,
             mask_dir: Path | None = None, config: EvalConfig = EvalConfig(), images: Path | None = None,
             scene_config: SceneConfig = SceneConfig(), use_masks: bool = True, scene=None) -> dict[str, Any]:
    """Evaluate a workspace (default PROJECT/fastmvs) against the ground truth found. -> report dict.

    gt: ground-truth folder (default PROJECT/gt) or one .ply (cloud or mesh); mask_dir: object
    masks (default PROJECT/masks when it exists; ``use_masks=False`` ignores masks). The report is
    JSON-ready (see :func:`write_report`); sections whose inputs are absent are left out.
    ``scene``: an already loaded :class:`fastmvs_cli.scene.Scene` of this project (then ``images``,
    ``workspace`` and ``scene_config`` are not used).
    """
    from fastmvs_cli.scene import load_scene

    project = Path(project)
    if scene is None:
        scene = load_scene(project, images=images, workspace=workspace, config=scene_config)
    ws = scene.workspace
    gt_paths = _find_gt(project, gt, config)
    masks, ids_file = _find_masks(project, mask_dir, config) if use_masks else (None, None)

    orig_cams = {cid: _colmap_camera(info) for cid, info in scene.cameras.items()}
    view_masks: dict[str, np.ndarray] = {}  # original-frame object masks by image name
    masked_views = []  # (cam_from_world, img_from_cam, mask) for the visual hull
    missing_mask = []
    if masks is not None:
        for view in scene.views:
            cam0 = orig_cams[view.camera_id]
            mp = masks.find(view.name)
            if mp is None:
                missing_mask.append(view.name)
                continue
            view_masks[view.name] = read_mask(mp, (cam0.height, cam0.width))
            masked_views.append((view.cam_from_world, _img_from_cam(cam0), view_masks[view.name]))
        if not view_masks:
            raise EvalError(f"{masks.folder}: no mask matches any image name (e.g. {scene.views[0].name}); name masks "
                            "after their images (<stem>.png, <name>.png or the image's number)")
        if missing_mask:
            log.warning("no mask for %d view(s) (e.g. %s); they are not restricted", len(missing_mask), missing_mask[0])

    # sparse points usable as truth: long enough tracks, and on the object when there are masks
    # (the listed ids when the project has the list, else the points inside the masks' visual hull)
    track = scene.track_length if scene.track_length is not None else _track_lengths(scene)
    good = track >= config.min_track
    if ids_file is not None:
        good &= np.isin(scene.point_ids, read_point_ids(ids_file))
    elif masked_views:
        good &= visual_hull(scene.points_xyz, masked_views, config.mask_vote)
    good_ids = scene.point_ids[good]
    xyz_of = dict(zip(scene.point_ids.tolist(), range(len(scene.point_ids))))

    depth_dir = ws / DEPTH_DIR
    dense_parts: dict[str, DepthPairs] = {}
    sparse_parts: dict[str, DepthPairs] = {}
    missing_gt = []

    for view in scene.views:
        cam0 = orig_cams[view.camera_id]
        mask = view_masks.get(view.name)
        stem = stem_of(view.name)
        if not (depth_dir / f"{stem}.pfm").is_file():
            continue
        depth = read_pfm(depth_dir / f"{stem}.pfm").astype(np.float64)
        cam = read_cam_txt(depth_dir / f"{stem}_cam.txt")
        conf_path = depth_dir / f"{stem}.conf.pfm"
        conf = read_pfm(conf_path) if conf_path.is_file() else None
        if config.min_confidence is not None and conf is None:
            raise EvalError(f"{conf_path}: confidence map missing but a minimum confidence was asked; "
                            "rerun `fastmvs depth` or leave out --min-conf")
        if not np.allclose(cam.cam_from_world, view.cam_from_world, atol=1e-6 * max(1.0, np.abs(view.cam_from_world).max())):
            log.warning("%s: its pose differs from the model's; evaluating with the depth map's own pose",
                        depth_dir / f"{stem}_cam.txt")
        uv0 = None
        if gt_paths["depth"] is not None or mask is not None:
            uv0 = depth_map_pixels_in_image(cam.K, depth.shape, _img_from_cam(cam0))  # [h, w, 2] original pixels
        mask_d = sample_mask(mask, uv0) if mask is not None else None

        if gt_paths["depth"] is not None:
            gp = gt_paths["depth"] / f"{stem}.pfm"
            if not gp.is_file():
                missing_gt.append(view.name)
            else:
                gt_full = read_pfm(gp)
                if gt_full.shape != (cam0.height, cam0.width):
                    raise EvalError(f"{gp}: ground-truth depth is {gt_full.shape[1]}x{gt_full.shape[0]} but the image "
                                    f"is {cam0.width}x{cam0.height}; GT depth must be at the original image size")
                gt_d = sample_depth(gt_full, uv0, config.edge_tolerance, nearest_fallback=False)
                dense_parts[view.name] = dense_pairs(depth, gt_d, conf, config.min_confidence, mask_d)

        ids = view.point3D_ids[np.isin(view.point3D_ids, good_ids)]
        if len(ids):
            xyz = scene.points_xyz[[xyz_of[int(i)] for i in ids]]
            sparse_parts[view.name] = sparse_pairs(depth, cam.K, cam.cam_from_world, xyz, conf,
                                                   config.min_confidence, config.edge_tolerance)[0]

    if missing_gt:
        log.warning("no ground-truth depth for %d view(s) (e.g. %s); they are left out", len(missing_gt), missing_gt[0])

    fused = ws / FUSED_NAME
    has_cloud_gt = gt_paths["mesh"] is not None or gt_paths["points"] is not None
    if not dense_parts and not sparse_parts and not fused.is_file():
        raise EvalError(f"{ws}: nothing to evaluate (no depth maps in {depth_dir}, no {FUSED_NAME}); "
                        "run `fastmvs depth` and `fastmvs fuse` first, or pass --output DIR")

    median_depth = _median_sparse_depth(scene, good_ids, xyz_of)
    if config.thresholds is not None:
        thresholds = tuple(float(t) for t in config.thresholds)
    else:
        thresholds = auto_thresholds(median_depth, config.auto_threshold_fractions)
    report: dict[str, Any] = {
        "project": str(project.resolve()), "workspace": str(ws.resolve()),
        "settings": to_dict(config), "thresholds": list(thresholds), "rel_thresholds": list(config.rel_thresholds),
        "median_sparse_depth": median_depth,
        "ground_truth": {k: (str(v) if v is not None else None) for k, v in gt_paths.items()},
        "masks": str(masks.folder) if masks is not None else None,
        "mask_point_ids": str(ids_file) if ids_file is not None else None,
    }

    def pooled(parts: dict[str, DepthPairs]) -> dict:
        out = summarize(DepthPairs.concat(list(parts.values())), config.rel_thresholds, thresholds)
        out["views"] = len(parts)
        out["per_view"] = {n: summarize(p, config.rel_thresholds, thresholds) for n, p in parts.items()}
        return out

    if dense_parts:
        report["depth_vs_gt"] = pooled(dense_parts)
    if sparse_parts:
        report["depth_vs_sparse"] = pooled(sparse_parts)

    if fused.is_file():
        pred = cloud_mod.read_points(fused)
        if masked_views:
            pred = pred[visual_hull(pred, masked_views, config.mask_vote)]
        if has_cloud_gt:
            mesh = cloud_mod.read_mesh(gt_paths["mesh"]) if gt_paths["mesh"] is not None else None
            gt_xyz = (cloud_mod.read_points(gt_paths["points"]) if gt_paths["points"] is not None
                      else cloud_mod.sample_mesh(*mesh, config.mesh_samples))
            if masked_views:
                gt_xyz = gt_xyz[visual_hull(gt_xyz, masked_views, config.mask_vote)]
            report["cloud_vs_gt"] = cloud_mod.evaluate_cloud(pred, gt_xyz, thresholds, mesh)
        sp = scene.points_xyz[good]
        d = cloud_mod.nearest_distances(sp, pred)
        report["cloud_vs_sparse"] = {
            "sparse_points": int(d.size), "pred_points": int(len(pred)),
            "mean": float(d.mean()) if d.size else math.nan, "median": float(np.median(d)) if d.size else math.nan,
            "recall": {float(t): (float(np.mean(d <= t)) if d.size else math.nan) for t in thresholds},
        }
    return report


def _track_lengths(scene) -> np.ndarray:
    """Observations per sparse point, counted over the views. -> [N] int64 aligned with scene.point_ids."""
    ids, counts = np.unique(np.concatenate([v.point3D_ids for v in scene.views]), return_counts=True)
    out = np.zeros(len(scene.point_ids), dtype=np.int64)
    pos = np.searchsorted(scene.point_ids, ids)
    ok = (pos < len(out)) & (scene.point_ids[np.minimum(pos, len(out) - 1)] == ids)
    out[pos[ok]] = counts[ok]
    return out


def _median_sparse_depth(scene, good_ids: np.ndarray, xyz_of: dict) -> float:
    """Median z of the usable sparse points over all their observations (scene units)."""
    zs = []
    for v in scene.views:
        ids = v.point3D_ids[np.isin(v.point3D_ids, good_ids)]
        if len(ids):
            xyz = scene.points_xyz[[xyz_of[int(i)] for i in ids]]
            zs.append(xyz @ v.cam_from_world[2, :3] + v.cam_from_world[2, 3])
    z = np.concatenate(zs) if zs else np.zeros(0)
    z = z[z > 0]
    if not z.size:
        raise EvalError(f"{scene.model_path}: no sparse point is seen in enough images to set the thresholds; "
                        "pass --thresholds")
    return float(np.median(z))


def write_report(report: dict[str, Any], path: Path) -> Path:
    """Write the report as JSON (NaN -> null, threshold keys as '%g' strings), atomically."""
    return write_json(path, report)


def _pct(x: float, digits: int = 1) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{100 * x:.{digits}f} %"


def _num(x: float) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.4g}"


def report_rows(report: dict[str, Any]) -> list[tuple[str, str, str]]:
    """(section, metric, value) rows for a terminal table."""
    rows: list[tuple[str, str, str]] = []
    for key, title in (("depth_vs_gt", "depth vs GT depth"), ("depth_vs_sparse", "depth vs sparse points")):
        s = report.get(key)
        if not s:
            continue
        unit = "pixels" if key == "depth_vs_gt" else "points"
        rows.append((title, f"views / {unit} compared", f"{s['views']} / {s['count']}"))
        rows.append((title, "completeness" if key == "depth_vs_gt" else "points with an estimate", _pct(s["completeness"])))
        rows.append((title, "mean / median abs error", f"{_num(s['mean_abs'])} / {_num(s['median_abs'])}"))
        rows.append((title, "median relative error", _pct(s["median_rel"], 3)))
        for t, v in s["within_rel"].items():
            rows.append((title, f"within {100 * t:g} %", _pct(v)))
        for t, v in s["within_abs"].items():
            rows.append((title, f"within {t:g} units", _pct(v)))
        if s["within_abs"]:
            rows.append((title, f"off by > {max(s['within_abs']):g} units", _pct(s["beyond_abs"])))
    c = report.get("cloud_vs_gt")
    if c:
        t = "cloud vs GT"
        rows.append((t, "points (pred / GT)", f"{c['pred_points']} / {c['gt_points']}"))
        rows.append((t, "accuracy mean / median", f"{_num(c['accuracy_mean'])} / {_num(c['accuracy_median'])}"))
        rows.append((t, "completeness mean / median", f"{_num(c['completeness_mean'])} / {_num(c['completeness_median'])}"))
        for th in c["fscore"]:
            rows.append((t, f"P / R / F @ {th:g}",
                         f"{_pct(c['precision'][th])} / {_pct(c['recall'][th])} / {_pct(c['fscore'][th])}"))
    c = report.get("cloud_vs_sparse")
    if c:
        t = "cloud vs sparse points"
        rows.append((t, "sparse points / cloud points", f"{c['sparse_points']} / {c['pred_points']}"))
        rows.append((t, "distance mean / median", f"{_num(c['mean'])} / {_num(c['median'])}"))
        for th, v in c["recall"].items():
            rows.append((t, f"recall @ {th:g}", _pct(v)))
    return rows


__all__ = ["run_eval", "write_report", "report_rows", "EvalError", "REPORT_NAME"]
