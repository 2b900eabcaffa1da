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
``cloud_vs_sparse`` (distances of the sparse points to the fused cloud: recall only); both cloud
sections also score every distance relative to that point's distance to the nearest camera
(``relative`` / ``recall_rel``, at ``rel_thresholds``), fair to far background.

Ground truth and masks live in the frame of the user's original images, depth maps in their own
pinhole camera (``_cam.txt``) with the same pose; a depth-map pixel centre is mapped through its
ray into the original camera (pycolmap's projection, so distorted originals are exact too).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fastmvs_cli.config import EvalConfig, SceneConfig, to_dict
from fastmvs_cli.depth_io import read_cam_txt, read_pfm, stem_of
from fastmvs_cli.eval import cloud as cloud_mod
from fastmvs_cli.eval.inputs import EvalError, colmap_camera, find_gt, find_masks, img_from_cam
from fastmvs_cli.eval.masks import MaskIndex, read_mask, read_point_ids, visual_hull
from fastmvs_cli.eval.metrics import (
    DepthPairs, auto_thresholds, dense_pairs, depth_map_pixels_in_image, sample_depth, sample_mask,
    sparse_pairs, summarize,
)
from fastmvs_cli.eval.report import REPORT_NAME, report_rows, write_report

log = logging.getLogger("fastmvs")

DEPTH_DIR = "depth"
FUSED_NAME = "fused.ply"


@dataclass
class ObjectMasks:
    """The object masks of the views that have one (original image frame)."""

    by_name: dict[str, np.ndarray] = field(default_factory=dict)  # image name -> [H0, W0] bool
    hull_views: list = field(default_factory=list)  # (cam_from_world [4, 4], img_from_cam, mask) for visual_hull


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
    gt_paths = find_gt(project, gt, config)
    masks, ids_file = find_masks(project, mask_dir, config) if use_masks else (None, None)
    orig_cams = {cid: colmap_camera(info) for cid, info in scene.cameras.items()}
    objects = object_masks(scene, masks, orig_cams) if masks is not None else ObjectMasks()
    good = truth_points(scene, config, ids_file, objects)
    dense_parts, sparse_parts = score_depth_maps(scene, ws / DEPTH_DIR, gt_paths["depth"], orig_cams, objects,
                                                 scene.point_ids[good], config)
    fused = ws / FUSED_NAME
    if not dense_parts and not sparse_parts and not fused.is_file():
        raise EvalError(f"{ws}: nothing to evaluate (no depth maps in {ws / DEPTH_DIR}, no {FUSED_NAME}); "
                        "run `fastmvs depth` and `fastmvs fuse` first, or pass --output DIR")

    median_depth = median_sparse_depth(scene, scene.point_ids[good])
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
    if dense_parts:
        report["depth_vs_gt"] = pooled(dense_parts, config.rel_thresholds, thresholds)
    if sparse_parts:
        report["depth_vs_sparse"] = pooled(sparse_parts, config.rel_thresholds, thresholds)
    if fused.is_file():
        centres = np.stack([v.centre for v in scene.views])  # [V, 3]
        report.update(cloud_sections(fused, gt_paths, scene.points_xyz[good], objects, thresholds, config, centres))
    return report


def object_masks(scene, masks: MaskIndex, orig_cams: dict) -> ObjectMasks:
    """Each view's mask read at its original image size; EvalError when no mask fits any view."""
    out, missing = ObjectMasks(), []
    for view in scene.views:
        cam0 = orig_cams[view.camera_id]
        mp = masks.find(view.name)
        if mp is None:
            missing.append(view.name)
            continue
        out.by_name[view.name] = read_mask(mp, (cam0.height, cam0.width))
        out.hull_views.append((view.cam_from_world, img_from_cam(cam0), out.by_name[view.name]))
    if not out.by_name:
        raise EvalError(f"{masks.folder}: no mask matches any image name (e.g. {scene.views[0].name}); name masks "
                        "after their images (<stem>.png, <name>.png or the image's number)")
    if missing:
        log.warning("no mask for %d view(s) (e.g. %s); they are not restricted", len(missing), missing[0])
    return out


def truth_points(scene, config: EvalConfig, ids_file: Path | None, objects: ObjectMasks) -> np.ndarray:
    """Sparse points usable as truth: long enough tracks, and on the object when there are masks
    (the listed ids when the project has the list, else the points inside the masks' visual hull).
    -> [N] bool aligned with scene.point_ids."""
    track = scene.track_length if scene.track_length is not None else track_lengths(scene)
    good = track >= config.min_track
    if ids_file is not None:
        good &= np.isin(scene.point_ids, read_point_ids(ids_file))
    elif objects.hull_views:
        good &= visual_hull(scene.points_xyz, objects.hull_views, config.mask_vote)
    return good


def score_depth_maps(scene, depth_dir: Path, gt_depth_dir: Path | None, orig_cams: dict, objects: ObjectMasks,
                     good_ids: np.ndarray, config: EvalConfig) -> tuple[dict[str, DepthPairs], dict[str, DepthPairs]]:
    """(dense, sparse): each view's depth map against its ground-truth depth map and against the
    truth points it observes, by image name (views without a depth map are left out)."""
    xyz_of = dict(zip(scene.point_ids.tolist(), range(len(scene.point_ids))))
    dense: dict[str, DepthPairs] = {}
    sparse: dict[str, DepthPairs] = {}
    missing_gt = []
    for view in scene.views:
        cam0 = orig_cams[view.camera_id]
        mask = objects.by_name.get(view.name)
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
        if gt_depth_dir is not None or mask is not None:
            uv0 = depth_map_pixels_in_image(cam.K, depth.shape, img_from_cam(cam0))  # [h, w, 2] original pixels
        mask_d = sample_mask(mask, uv0) if mask is not None else None

        if gt_depth_dir is not None:
            gp = gt_depth_dir / f"{stem}.pfm"
            if not gp.is_file():
                missing_gt.append(view.name)
            else:
                gt_full = read_pfm(gp)
                if gt_full.shape != (cam0.height, cam0.width):
                    raise EvalError(f"{gp}: ground-truth depth is {gt_full.shape[1]}x{gt_full.shape[0]} but the image "
                                    f"is {cam0.width}x{cam0.height}; GT depth must be at the original image size")
                gt_d = sample_depth(gt_full, uv0, config.edge_tolerance, nearest_fallback=False)
                dense[view.name] = dense_pairs(depth, gt_d, conf, config.min_confidence, mask_d)

        ids = view.point3D_ids[np.isin(view.point3D_ids, good_ids)]
        if len(ids):
            xyz = scene.points_xyz[[xyz_of[int(i)] for i in ids]]
            sparse[view.name] = sparse_pairs(depth, cam.K, cam.cam_from_world, xyz, conf,
                                             config.min_confidence, config.edge_tolerance)[0]
    if missing_gt:
        log.warning("no ground-truth depth for %d view(s) (e.g. %s); they are left out", len(missing_gt), missing_gt[0])
    return dense, sparse


def pooled(parts: dict[str, DepthPairs], rel_thresholds, thresholds) -> dict:
    """summarize() over all views' pairs, with the view count and each view's own summary."""
    out = summarize(DepthPairs.concat(list(parts.values())), rel_thresholds, thresholds)
    out["views"] = len(parts)
    out["per_view"] = {n: summarize(p, rel_thresholds, thresholds) for n, p in parts.items()}
    return out


def cloud_sections(fused: Path, gt_paths: dict, truth_xyz: np.ndarray, objects: ObjectMasks, thresholds,
                   config: EvalConfig, centres: np.ndarray | None = None) -> dict:
    """``cloud_vs_gt`` (when there is a GT cloud or mesh) and ``cloud_vs_sparse`` of the fused cloud,
    both clouds cut to the masks' visual hull when there are masks. truth_xyz: [N, 3] truth points;
    centres: [V, 3] camera centres for the scores relative to the distance from the cameras
    (``relative``, ``recall_rel``, at config.rel_thresholds)."""
    out = {}
    pred = cloud_mod.read_points(fused)
    if objects.hull_views:
        pred = pred[visual_hull(pred, objects.hull_views, config.mask_vote)]
    if gt_paths["mesh"] is not None or gt_paths["points"] is not None:
        mesh = cloud_mod.read_mesh(gt_paths["mesh"]) if gt_paths["mesh"] is not None else None
        gt_xyz = (cloud_mod.read_points(gt_paths["points"]) if gt_paths["points"] is not None
                  else cloud_mod.sample_mesh(*mesh, config.mesh_samples))
        if objects.hull_views:
            gt_xyz = gt_xyz[visual_hull(gt_xyz, objects.hull_views, config.mask_vote)]
        out["cloud_vs_gt"] = cloud_mod.evaluate_cloud(pred, gt_xyz, thresholds, mesh, centres, config.rel_thresholds)
    d = cloud_mod.nearest_distances(truth_xyz, pred)
    out["cloud_vs_sparse"] = {
        "sparse_points": int(d.size), "pred_points": int(len(pred)),
        "mean": float(d.mean()) if d.size else math.nan, "median": float(np.median(d)) if d.size else math.nan,
        "recall": {float(t): (float(np.mean(d <= t)) if d.size else math.nan) for t in thresholds},
    }
    if centres is not None:
        rel = d / cloud_mod.camera_distances(truth_xyz, centres)
        out["cloud_vs_sparse"]["recall_rel"] = {float(t): (float(np.mean(rel <= t)) if d.size else math.nan)
                                                for t in config.rel_thresholds}
    return out


def track_lengths(scene) -> np.ndarray:
    """Observations per sparse point, counted over the views. -> [N] int64 aligned with scene.point_ids."""
    ids, counts = np.unique(np.concatenate([v.point3D_ids for v in scene.views]), return_counts=True)
    out = np.zeros(len(scene.point_ids), dtype=np.int64)
    pos = np.searchsorted(scene.point_ids, ids)
    ok = (pos < len(out)) & (scene.point_ids[np.minimum(pos, len(out) - 1)] == ids)
    out[pos[ok]] = counts[ok]
    return out


def median_sparse_depth(scene, good_ids: np.ndarray) -> float:
    """Median z of the usable sparse points over all their observations (scene units)."""
    xyz_of = dict(zip(scene.point_ids.tolist(), range(len(scene.point_ids))))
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


__all__ = ["run_eval", "write_report", "report_rows", "EvalError", "REPORT_NAME"]
