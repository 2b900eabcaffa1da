"""The depth stage's per-pixel choice among networks' depth maps of one view (``--adapt``: the
scene-adapted weights, the same weights run mirrored, the base weights): at each pixel the depth
whose photometric error against the view's sources (:mod:`fastmvs_cli.photometric`, at the depth
map's resolution), averaged over a ``window`` x ``window`` neighbourhood, is lowest (another map's
lower than the first's by at least the share ``margin``); its confidence goes with it.

Why: adaptation fixes many pixels and breaks a few others, and the candidates' errors are in
different places. At 640 px with our weights, sparse points within 1 %, base / adapted alone /
chosen with the base weights: templeSparseRing 95.7 / 96.9 / 97.4 %, dtu_scan65 98.4 / 98.9 / 99.0
% (beyond 10 mm 1.18 / 0.75 / 0.64 %), the fused clouds no worse than the base weights'
(docs/measurements.md, "Adapted and base depth, chosen per pixel"; three candidates: "Three
candidates"). The cost: a network pass per view and candidate.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from fastmvs_cli.geometry import scale_intrinsics
from fastmvs_cli.photometric import photometric_error
from fastmvs_cli.train.config import TrainConfig

#: SSIM's share of the photometric error: the self-supervised loss's.
SSIM_WEIGHT = TrainConfig.self_ssim
#: Error of a pixel that no source sees (the error itself is at most 1).
UNSEEN_ERROR = 1.0


def small_view(scene, view, size: tuple[int, int], shape: tuple[int, int]) -> tuple[torch.Tensor, np.ndarray]:
    """A view's network image at ``size`` (W, H), not turned, resized (INTER_AREA) to ``shape``
    (h, w): ([3, h, w] BGR 0-255 floats, K [3, 3] at h x w)."""
    from fastmvs_cli.depth import image_tensor

    h, w = shape
    img, K = image_tensor(scene, view, size)  # [3, H, W] BGR, K at H x W
    small = cv2.resize(img.numpy().transpose(1, 2, 0), (w, h), interpolation=cv2.INTER_AREA)
    # K as depth.depth_camera scales the reference's
    return torch.from_numpy(np.ascontiguousarray(small.transpose(2, 0, 1))), scale_intrinsics(K, w / size[0], h / size[1])


def view_inputs(scene, plan, shape: tuple[int, int], cache=None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The plan's views (reference first) at the depth map's size ``shape`` (h, w), not turned (as
    the maps are written); from ``cache`` (a depth.FeatureCache) when given, which keeps them for
    the coming views (each image is a source of several). -> images [1, V, 3, h, w] (0-255), K
    [1, V, 3, 3] at h x w, cam_from_world [1, V, 4, 4]."""
    size = tuple(plan.ref.camera.size)  # (W, H): every view at the reference's network size, as infer_view
    get = cache.small_view if cache is not None else (lambda v, sz, sh: small_view(scene, v, sz, sh))
    images, Ks = zip(*(get(v, size, tuple(shape)) for v in plan.views))
    T = np.stack([v.cam_from_world for v in plan.views])
    return (torch.stack(images).float()[None], torch.from_numpy(np.stack(Ks)).float()[None],
            torch.from_numpy(T).float()[None])


def photometric_cost(inputs, depth: np.ndarray, window: int) -> np.ndarray:
    """[h, w] photometric error of ``depth`` [h, w] (min over the sources), box-averaged over
    ``window`` x ``window`` pixels (edges replicated); inputs: :func:`view_inputs`."""
    images, K, T = inputs
    d = torch.from_numpy(np.ascontiguousarray(depth, np.float32))[None, None]
    err, seen = photometric_error(images, K, T, d, SSIM_WEIGHT)  # [1, 1, h, w]
    err = torch.where(seen & (d > 0), err, torch.full_like(err, UNSEEN_ERROR))
    if window > 1:
        err = F.avg_pool2d(F.pad(err, (window // 2,) * 4, mode="replicate"), window, 1)
    return err[0, 0].numpy()


@torch.inference_mode()
def choose_depth(scene, plan, maps: dict[str, np.ndarray], other, window: int, margin: float = 0.0,
                 inputs=None) -> tuple[dict[str, np.ndarray], float | list[float]]:
    """``maps`` with refined_depth and confidence taken from ``other`` where its depth's photometric
    cost is lower by at least the share ``margin`` (both: infer_view's maps of ``plan``, [h, w]).
    -> (maps, share of pixels from ``other``). ``other`` may be a list of such maps, more
    candidates: each pixel from the one of lowest cost, ``maps``' cost lowered by ``margin`` first
    (ties: the earlier), -> (maps, each one's share). The other stages' maps (coarse, propagated)
    stay ``maps``'; inputs: :func:`view_inputs` of the plan at the maps' size, when already read."""
    others = other if isinstance(other, list) else [other]
    depth = maps["refined_depth"]
    if inputs is None:
        inputs = view_inputs(scene, plan, depth.shape)
    # [1 + n, h, w]: with one other, pick = cost(other) < (1 - margin) * cost(maps), as argmin
    cost = np.stack([(1.0 - margin) * photometric_cost(inputs, depth, window)]
                    + [photometric_cost(inputs, o["refined_depth"], window) for o in others])
    k = cost.argmin(0)[None]  # [1, h, w]: 0 keeps maps
    out = dict(maps)
    for key in ("refined_depth", "confidence"):
        stack = np.stack([maps[key]] + [o[key] for o in others])
        out[key] = np.take_along_axis(stack, k, 0)[0].astype(np.float32)
    shares = [float((k == j).mean()) for j in range(1, len(others) + 1)]
    return out, shares if isinstance(other, list) else shares[0]
