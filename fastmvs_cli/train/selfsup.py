"""Self-supervised fine-tuning on a user's own COLMAP project (no ground-truth depth).

Data: the project's registered images (undistorted by :func:`fastmvs_cli.scene.load_scene` when
the camera is distorted), sources and depth hypotheses from the project's view plans (the MVSNet
score and the sparse points' depth range, :mod:`fastmvs_cli.views`), as a
:class:`~fastmvs_cli.train.dataset.ViewSet` with ``self_supervised=True``.

Loss (photometric consistency, as in unsupervised MVS, e.g. Khot et al. 2019 / M3VSNet): each
source image is warped into the reference through the predicted depth (pixel centres at +0.5,
:func:`fastmvs_cli.geometry.sample`); the per-pixel error (:mod:`fastmvs_cli.photometric`) is ``a (1 - SSIM) / 2
+ (1 - a) |I_ref - I_warp|`` (images in 0..1, 3x3 SSIM, ``a = TrainConfig.self_ssim``), the minimum over the sources
(a pixel occluded in one source is usually seen in another), averaged over pixels that land inside
at least one source; plus ``TrainConfig.self_smooth`` times an edge-aware smoothness of the
mean-normalised depth. Like the supervised loss: the propagated depth (1/4) + lambda x the
refined depth (1/2), each at its own resolution; stage 1 propagated only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from fastmvs_cli.config import SceneConfig, ViewConfig
from fastmvs_cli.train.config import TrainConfig
from fastmvs_cli.photometric import photometric_parts


def load_colmap_project(project: Path, workspace: Path, config: TrainConfig = TrainConfig(),
                        max_size: int = SceneConfig().max_size):
    """A COLMAP project as a self-supervised :class:`ViewSet` (images at their size on disk).

    workspace: where distorted images are undistorted to (pycolmap). Depth range per view: the
    sparse points' range (views.depth_range) spread over ``config.num_depth`` hypotheses.
    """
    from dataclasses import replace

    from fastmvs_cli.scene import load_scene
    from fastmvs_cli.train.dataset import TrainDataError
    from fastmvs_cli.views import plan_views

    scene = load_scene(Path(project), workspace=Path(workspace), config=replace(SceneConfig(), max_size=max_size))
    plans = plan_views(scene, replace(ViewConfig(), num_depth=config.num_depth,
                                      num_src=max(config.source_pool, config.num_views - 1)), allow_no_sources=True)
    by_id = {p.ref.image_id: p for p in plans}
    for v in scene.views:
        p = by_id.get(v.image_id)
        n = len(p.sources) if p is not None else 0
        if n < config.num_views - 1:
            raise TrainDataError(f"{project}: view {v.name} has {n} source views, a sample needs "
                                 f"{config.num_views - 1}; use fewer --views or a project whose views overlap more")
    return plans_view_set(scene, plans, config.num_depth, Path(project).name)


def plans_view_set(scene, plans: list, num_depth: int, name: str, references: list | None = None,
                   turned: bool = False):
    """A scene's views as a self-supervised :class:`ViewSet` (images at their size on disk), with
    each planned view's own sources (best first) and depth range (``plan.depth``'s near and far
    depths spread over ``num_depth`` linear hypotheses).

    plans: views.ViewPlan of some of ``scene.views``; references: the plans whose views are
    samples' references (default: all); turned: each reference's samples turned as the depth stage
    turns it (``plan.quarters``) instead of at random.
    """
    from fastmvs_cli.train.dataset import TrainDataError, ViewSet

    cams = [v.image_camera for v in scene.views]
    if any(c is None for c in cams):
        raise TrainDataError(f"{scene.model_path}: no camera of the image files on disk; re-run COLMAP's "
                             "image_undistorter")
    sizes = sorted({c.size for c in cams})
    if len(sizes) != 1:
        raise TrainDataError(f"{scene.model_path}: images of different sizes {sizes}; self-supervised training "
                             "needs one size per project (undistort with a fixed output size)")
    index = {v.image_id: k for k, v in enumerate(scene.views)}
    by_view = {index[p.ref.image_id]: p for p in plans}
    ranked = [[index[s.image_id] for s, _ in by_view[k].sources] if k in by_view else [] for k in range(len(cams))]
    ranges = []
    for k in range(len(cams)):
        r = by_view[k].depth if k in by_view else None
        ranges.append(None if r is None else
                      (float(r.depth_min), float((r.depth_max - r.depth_min) / (num_depth - 1))))
    refs = [index[p.ref.image_id] for p in (plans if references is None else references)]
    quarters = [int(by_view[k].quarters) if k in by_view else 0 for k in range(len(cams))] if turned else None
    return ViewSet(name=name, image_paths=[str(v.path) for v in scene.views], image_size=sizes[0],
                   K=np.stack([c.K for c in cams]), cam_from_world=np.stack([v.cam_from_world for v in scene.views]),
                   depth_paths=[], ranked_sources=ranked, fixed_range=ranges, mask_paths=[None] * len(scene.views),
                   self_supervised=True, references=sorted(refs), quarters=quarters)


def smoothness(depth: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Edge-aware first-order smoothness of the mean-normalised depth. depth [B, 1, h, w], image [B, 3, h, w] (0..1)."""
    d = depth / depth.mean((2, 3), keepdim=True).clamp(min=1e-6)
    dx, dy = (d[..., :, 1:] - d[..., :, :-1]).abs(), (d[..., 1:, :] - d[..., :-1, :]).abs()
    ix = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(1, keepdim=True)
    iy = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-10 * ix)).mean() + (dy * torch.exp(-10 * iy)).mean()


def texture_weight(image: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """[B, 1, h, w] in (0, 1]: 1 where the reference image (``image`` [B, 3, H, W], 0..255) is flat
    at the depth's size (h, w), falling with its local gradient as smoothness's edge weight does."""
    small = torch.nn.functional.interpolate(image / 255.0, size=size, mode="bilinear", align_corners=False)
    grey = small.mean(1, keepdim=True)
    gx = torch.nn.functional.pad((grey[..., :, 1:] - grey[..., :, :-1]).abs(), (0, 1, 0, 0))
    gy = torch.nn.functional.pad((grey[..., 1:, :] - grey[..., :-1, :]).abs(), (0, 0, 0, 1))
    return torch.exp(-10 * torch.maximum(gx, gy))


def prior_loss(depth: torch.Tensor, base_depth: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Mean relative change of ``depth`` [B, 1, h, w] from the base weights' ``base_depth`` (same
    shape, no gradient), weighted by :func:`texture_weight` of the reference ``image`` [B, 3, H, W]:
    where the photometric loss sees no texture, the adapted depth stays near the base depth."""
    w = texture_weight(image, depth.shape[-2:])
    rel = (depth.float() - base_depth.float()).abs() / base_depth.float().clamp(min=1e-6)
    return (w * rel).sum() / w.sum().clamp(min=1e-6)


def _term(images, K, T, depth, config: TrainConfig) -> tuple[torch.Tensor, float]:
    err, ok, ref_small = photometric_parts(images, K, T, depth.float(), config.self_ssim)
    n = int(ok.sum())
    photo = err[ok].sum() / n if n else depth.sum() * 0.0
    return photo + config.self_smooth * smoothness(depth.float(), ref_small), n / float(ok.numel())


def self_supervised_loss(outputs: dict[str, torch.Tensor], images: torch.Tensor, K: torch.Tensor,
                         cam_from_world: torch.Tensor, config: TrainConfig,
                         stage: int = 2) -> tuple[torch.Tensor, dict[str, float]]:
    """The photometric loss of one batch (see the module docstring); parts as fastmvs_loss's:
    ``loss``, ``photo_prop``, ``photo_refined`` and ``valid`` (share of 1/4 pixels seen by a source)."""
    prop, valid = _term(images, K, cam_from_world, outputs["propagated_depth"], config)
    loss = prop
    parts = {"photo_prop": float(prop.detach()), "valid": valid}
    if stage >= 2 and "refined_depth" in outputs:
        ref, _ = _term(images, K, cam_from_world, outputs["refined_depth"], config)
        loss = loss + config.loss_lambda * ref
        parts["photo_refined"] = float(ref.detach())
    parts["loss"] = float(loss.detach())
    return loss, parts
