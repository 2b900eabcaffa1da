"""Spatial propagation after the network (PatchMatch's step, on the network's depth): each pixel of
a view's depth map tries the depths of the pixels ``s`` to its left, right, above and below, for
each shift ``s`` of a sweep, and keeps one whose photometric error against the view's sources
(:mod:`fastmvs_cli.photometric`, at the depth map's resolution, averaged over ``window`` x
``window`` pixels) is lower than its own by at least the share ``margin``; its confidence goes
with it. Sweeps run one after another, so a right depth travels several shifts through a wrong
patch.

Why: the network's gross errors come in compact patches (low texture, near occluding edges) whose
surroundings are right, and a neighbour's depth is often right there too; the sources tell which.
Our weights at 640 px, sparse points within 1 %: templeSparseRing 95.7 -> 98.2 %, dtu_scan65
98.4 -> 99.3 % (beyond 10 mm 1.18 -> 0.36 %), lund_door 93.1 -> 96.0 %; rendered scenes' exact-GT
pixels +3.8 to +17.5 points (docs/measurements.md, "Spatial propagation after the network"). The
cost: five grey photometric error maps per sweep, about 0.6 s per 1280x960 view on 2 CPU cores.

Conventions: depth maps [h, w] along the optical axis (0: none), as the depth stage writes them.
A shift beyond the border repeats the border (so it proposes the border pixel's own depth).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from fastmvs_cli.config import SpatialPropagationConfig
from fastmvs_cli.depth_choice import ViewPhotometry


def check_config(config: SpatialPropagationConfig) -> None:
    """Refuse settings that cannot work (one-line ConfigError naming the field)."""
    from fastmvs_cli.errors import ConfigError

    def whole(x) -> bool:
        return isinstance(x, int) and not isinstance(x, bool)

    if not all(isinstance(s, (tuple, list)) and s and all(whole(k) and k >= 1 for k in s) for s in config.sweeps):
        raise ConfigError(f"spatial propagation sweeps {config.sweeps!r}: give sweeps of whole shifts of at least "
                          f"1 pixel, e.g. {SpatialPropagationConfig.sweeps} (or () for none)")
    if not (whole(config.window) and config.window >= 1 and config.window % 2):
        raise ConfigError(f"spatial propagation window {config.window!r}: give an odd whole number of pixels (1, 3, 5, ...)")
    if not 0 <= config.margin < 1:
        raise ConfigError(f"spatial propagation margin {config.margin!r}: give a share in [0, 1)")


def shifted(a: torch.Tensor, dy: int, dx: int) -> torch.Tensor:
    """a [N, C, h, w] moved by (dy, dx) pixels (out[y, x] = a[y - dy, x - dx]), borders repeated."""
    h, w = a.shape[-2:]
    p = F.pad(a, (max(dx, 0), max(-dx, 0), max(dy, 0), max(-dy, 0)), mode="replicate")
    y0, x0 = max(-dy, 0), max(-dx, 0)
    return p[..., y0:y0 + h, x0:x0 + w]


@torch.inference_mode()
def propagate(inputs, maps: dict[str, np.ndarray], config: SpatialPropagationConfig,
              device: torch.device | str = "cpu") -> tuple[dict[str, np.ndarray], float]:
    """``maps`` (infer_view's, [h, w]) with refined_depth and confidence propagated as the module
    says, computed on ``device`` (the network's); inputs: depth_choice.view_inputs at the maps' size.
    -> (maps, share of pixels changed)."""
    check_config(config)
    photo = ViewPhotometry(tuple(t.to(device) for t in inputs), grey=True)
    depth = torch.from_numpy(np.ascontiguousarray(maps["refined_depth"], np.float32))[None, None].to(device)  # [1, 1, h, w]
    conf = torch.from_numpy(np.ascontiguousarray(maps["confidence"], np.float32))[None, None].to(device)
    start = depth.clone()
    for shifts in config.sweeps:
        # every proposal of the sweep is scored against the depth the sweep started from
        cost, seen = photo.cost(depth, config.window)  # [h, w]
        threshold = (1.0 - config.margin) * cost
        new_depth, new_conf, best = depth, conf, threshold
        for s in shifts:
            for dy, dx in ((s, 0), (-s, 0), (0, s), (0, -s)):
                d = shifted(depth, dy, dx)
                c, seen_d = photo.cost(d, config.window)
                take = (c < best) & seen & seen_d  # no source, no evidence: such a pixel keeps its depth
                best = torch.where(take, c, best)
                new_depth = torch.where(take, d, new_depth)
                new_conf = torch.where(take, shifted(conf, dy, dx), new_conf)
        depth, conf = new_depth, new_conf
    out = dict(maps)
    out["refined_depth"] = depth[0, 0].cpu().numpy().astype(np.float32)
    out["confidence"] = conf[0, 0].cpu().numpy().astype(np.float32)
    return out, float((depth != start).float().mean())
