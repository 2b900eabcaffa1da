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

from fastmvs_cli.geometry import pixel_grid, relative_pose, sample, scale_intrinsics
from fastmvs_cli.photometric import OUT_OF_FRAME_ERROR, box_mean, error_from_parts, in_frame, ssim_from_moments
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


#: BGR -> grey weights (OpenCV's, ITU-R BT.601).
GREY = (0.114, 0.587, 0.299)


class ViewPhotometry:
    """The photometric error of depth maps of one view (photometric.photometric_error's: SSIM and
    L1 averaged over the channels, min over the sources), with everything that does not depend on
    the depth computed once: the images in 0..1, the reference's 3x3 statistics, the rays; the 3x3
    means as photometric.box_mean (avg_pool2d's up to rounding, 2-3x faster). ``grey``: on grey
    images, three times less work for the same result in the spatial propagation (at 640 px, ours,
    sparse points within 1 %: dtu_scan65 99.35 vs 99.39 %, templeSparseRing 98.21 vs 98.13 %); the
    choice keeps colour. Why not photometric_error: it recomputes all of that for every depth map,
    and its avg_pool2d took more than half of the choice's time (0.26 s a 640x480 map).

    inputs: :func:`view_inputs` (images [1, V, 3, h, w] BGR 0-255, K [1, V, 3, 3] at h x w,
    cam_from_world [1, V, 4, 4])."""

    def __init__(self, inputs, grey: bool = False):
        images, K, T = inputs
        if grey:
            w = torch.tensor(GREY, dtype=images.dtype, device=images.device)[:, None, None]
            images = (images[0] * w).sum(1, keepdim=True) / 255.0  # [V, 1, h, w]
        else:
            images = images[0] / 255.0  # [V, 3, h, w]
        self.h, self.w = images.shape[-2:]
        self.ref = images[:1]  # [1, C, h, w]
        self.src = images[1:]  # [S, C, h, w]
        self.ref_padded = F.pad(self.ref, (1, 1, 1, 1), mode="reflect")
        self.mx = box_mean(self.ref_padded, 3)
        self.sx = box_mean(self.ref_padded * self.ref_padded, 3) - self.mx * self.mx
        S = self.src.shape[0]
        self.rays = torch.linalg.inv(K[0, 0]) @ pixel_grid(self.h, self.w, images.device)  # [3, hw] (z = 1)
        rel = torch.stack([relative_pose(T[:, s + 1], T[:, 0])[0] for s in range(S)])  # [S, 4, 4] src_from_ref
        self.KR = K[0, 1:] @ rel[:, :3, :3]  # [S, 3, 3]
        self.Kt = K[0, 1:] @ rel[:, :3, 3:4]  # [S, 3, 1]

    def error(self, depth: torch.Tensor) -> torch.Tensor:
        """depth [1, 1, h, w] -> [h, w] per-pixel error (UNSEEN_ERROR where no source sees a pixel
        or it has no depth)."""
        h, w = self.h, self.w
        p = self.KR @ (self.rays * depth.reshape(1, -1)) + self.Kt  # [S, 3, hw]
        z = p[:, 2:3]
        uv = (p[:, :2] / z.clamp(min=1e-8)).view(-1, 2, h, w)
        y = sample(self.src, uv)  # [S, C, h, w]
        inside = in_frame(uv, z.view(-1, 1, h, w), h, w)  # [S, 1, h, w]
        yp = F.pad(y, (1, 1, 1, 1), mode="reflect")
        my = box_mean(yp, 3)
        sy = box_mean(yp * yp, 3) - my * my
        sxy = box_mean(self.ref_padded * yp, 3) - self.mx * my
        ssim = ssim_from_moments(self.mx, my, self.sx, sy, sxy).mean(1, keepdim=True)  # [S, 1, h, w]
        err = error_from_parts(ssim, (self.ref - y).abs().mean(1, keepdim=True), SSIM_WEIGHT)
        err = torch.where(inside, err, torch.full_like(err, OUT_OF_FRAME_ERROR)).min(0).values[0]  # [h, w]
        seen = inside.any(0)[0] & (depth[0, 0] > 0)
        return torch.where(seen, err, torch.full_like(err, UNSEEN_ERROR))

    def cost(self, depth: torch.Tensor, window: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(error() box-averaged over ``window`` x ``window`` pixels (edges replicated) [h, w],
        where some source sees the pixel through ``depth`` (bool [h, w]))."""
        err = self.error(depth)
        seen = err < UNSEEN_ERROR
        if window > 1:
            err = box_mean(F.pad(err[None, None], (window // 2,) * 4, mode="replicate"), window)[0, 0]
        return err, seen


def photometric_cost(photo: ViewPhotometry, depth: np.ndarray, window: int) -> np.ndarray:
    """[h, w] photometric error of ``depth`` [h, w] (min over the sources), box-averaged over
    ``window`` x ``window`` pixels (edges replicated); photo: a :class:`ViewPhotometry` of the
    view's :func:`view_inputs`."""
    d = torch.from_numpy(np.ascontiguousarray(depth, np.float32))[None, None].to(photo.ref.device)
    return photo.cost(d, window)[0].cpu().numpy()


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
    photo = ViewPhotometry(inputs)
    # [1 + n, h, w]: with one other, pick = cost(other) < (1 - margin) * cost(maps), as argmin
    cost = np.stack([(1.0 - margin) * photometric_cost(photo, depth, window)]
                    + [photometric_cost(photo, o["refined_depth"], window) for o in others])
    k = cost.argmin(0)[None]  # [1, h, w]: 0 keeps maps
    out = dict(maps)
    for key in ("refined_depth", "confidence"):
        stack = np.stack([maps[key]] + [o[key] for o in others])
        out[key] = np.take_along_axis(stack, k, 0)[0].astype(np.float32)
    shares = [float((k == j).mean()) for j in range(1, len(others) + 1)]
    return out, shares if isinstance(other, list) else shares[0]
