"""The paper's training loss: L1 depth error in units of the depth interval, valid GT only.

loss = L(propagated) + lambda * L(refined), each the mean of |d - d_gt| / interval over the pixels
whose ground truth is valid, i.e. in (d_min + interval, d_min + (D - 2) * interval], with the GT
resized (nearest) to each output's size. The first training stage uses the propagated term only.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def resize_nearest(depth: torch.Tensor, shape: tuple[int, int]) -> torch.Tensor:
    """Nearest-neighbour resize that picks the pixel under each output pixel centre.

    depth: [B, 1, H, W] -> [B, 1, h, w]. ('nearest-exact': source index floor((i + 0.5) * H / h).)
    """
    if tuple(depth.shape[-2:]) == tuple(shape):
        return depth
    return F.interpolate(depth, size=tuple(shape), mode="nearest-exact")


def valid_mask(depth_gt: torch.Tensor, depth_values: torch.Tensor) -> torch.Tensor:
    """Pixels whose GT lies in (d_min + interval, d_min + (D - 2) * interval].

    depth_gt: [B, 1, h, w], depth_values: [B, D] -> bool [B, 1, h, w].
    """
    d_min = depth_values[:, :1, None, None]
    interval = (depth_values[:, 1:2] - depth_values[:, :1])[:, :, None, None]
    D = depth_values.shape[1]
    return (depth_gt > d_min + interval) & (depth_gt <= d_min + (D - 2) * interval)


def interval_l1(pred: torch.Tensor, depth_gt: torch.Tensor, depth_values: torch.Tensor) -> tuple[torch.Tensor, int]:
    """Mean |pred - gt| / interval over valid GT (GT resized to pred's size).

    pred: [B, 1, h, w], depth_gt: [B, 1, H, W], depth_values: [B, D] -> (scalar loss, valid count).
    With no valid pixel the loss is 0 (still attached to the graph).
    """
    gt = resize_nearest(depth_gt, pred.shape[-2:])
    mask = valid_mask(gt, depth_values)
    interval = (depth_values[:, 1] - depth_values[:, 0]).reshape(-1, 1, 1, 1)
    err = (pred - gt).abs() / interval
    n = int(mask.sum())
    if n == 0:
        return pred.sum() * 0.0, 0
    return err[mask].sum() / n, n


def fastmvs_loss(outputs: dict[str, torch.Tensor], depth_gt: torch.Tensor, depth_values: torch.Tensor,
                 stage: int = 2, loss_lambda: float = 1.0) -> tuple[torch.Tensor, dict[str, float]]:
    """The training loss of one batch.

    outputs: the network's dict (``propagated_depth`` [B, 1, H/4, W/4], ``refined_depth``
    [B, 1, H/2, W/2], ``coarse_depth`` [B, 1, H/8, W/8]); depth_gt: [B, 1, H, W]; depth_values: [B, D].
    stage 1: propagated term only; stage 2: propagated + lambda * refined.
    Returns (loss, parts) where parts holds floats: ``loss``, ``prop``, ``refined`` (when computed),
    ``coarse`` and ``gn_input`` (the propagated depth nearest-upsampled to the refined size: what
    the Gauss-Newton step starts from) as monitors, never in the loss, and ``valid`` (share of valid 1/4-grid pixels).
    """
    prop, n_prop = interval_l1(outputs["propagated_depth"], depth_gt, depth_values)
    loss = prop
    parts = {"prop": float(prop.detach())}
    if stage >= 2 and "refined_depth" in outputs:
        ref, _ = interval_l1(outputs["refined_depth"], depth_gt, depth_values)
        loss = loss + loss_lambda * ref
        parts["refined"] = float(ref.detach())
    with torch.no_grad():
        if "coarse_depth" in outputs:
            c, _ = interval_l1(outputs["coarse_depth"].detach(), depth_gt, depth_values)
            parts["coarse"] = float(c)
        if "refined_depth" in outputs:  # the Gauss-Newton input (propagated, nearest x2): does GN help?
            up = F.interpolate(outputs["propagated_depth"].detach(), size=outputs["refined_depth"].shape[-2:],
                               mode="nearest")
            g, _ = interval_l1(up, depth_gt, depth_values)
            parts["gn_input"] = float(g)
    p = outputs["propagated_depth"]
    parts["valid"] = n_prop / float(p.shape[0] * p.shape[-1] * p.shape[-2])
    parts["loss"] = float(loss.detach())
    return loss, parts
