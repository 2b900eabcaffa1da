"""Which way is up: turning views upright before the network.

The network (ours, trained on synthetic scenes lit from above and set on tables, and to a lesser
degree the official checkpoint) is markedly better on upright images. Photos taken with the camera
on its side (templeSparseRing) or upside down are turned a quarter at a time before inference and
the depth maps turned back (exact: :func:`fastmvs_cli.geometry.quarter_turn` rolls the camera
with the image), so nothing after the network sees the turn.

Up is only estimated where the cameras say it clearly: a ring of cameras around an object (the
centres lie in a plane and spread in two directions in it) gives the ring's axis; its sign is the
one the cameras look down along (people photograph objects from above). Anything else (a walk
along a facade: centres on a line; a room or a hemisphere: no thin plane; cameras looking along
the axis) gives no estimate and the views stay as they are.
"""

from __future__ import annotations

import numpy as np

from fastmvs_cli.config import ViewConfig
from fastmvs_cli.geometry import camera_centre


def scene_up(cam_from_world: np.ndarray, config: ViewConfig = ViewConfig()) -> np.ndarray | None:
    """World 'up' from a ring of cameras, or None when the layout does not tell.

    cam_from_world: [N, 4, 4] world->camera of all views -> unit vector [3] or None.
    """
    T = np.asarray(cam_from_world, np.float64)
    if len(T) < 4:
        return None
    C = camera_centre(T)
    _, s, vt = np.linalg.svd(C - C.mean(0), full_matrices=False)  # s: [3] spreads, descending
    if s[0] <= 0 or s[1] < config.ring_spread * s[0] or s[2] > config.ring_flatness * s[1]:
        return None
    axis = vt[2]
    look = np.swapaxes(T[:, :3, :3], -1, -2)[:, :, 2]  # [N, 3] optical axes in world
    along = float(np.mean(look @ axis))
    if abs(along) > config.ring_max_look or abs(along) < config.ring_min_look:
        return None  # looking along the axis (a plane of cameras facing one way), or no sign
    return -axis if along > 0 else axis


def upright_quarters(cam_from_world: np.ndarray, up: np.ndarray | None, min_in_plane: float = 0.3) -> int:
    """Quarter turns clockwise (0-3) that bring ``up`` closest to the image's top.

    cam_from_world: [4, 4] of the view; up: unit vector (world). Image x right, y down; a clockwise
    quarter maps a direction (dx, dy) to (-dy, dx) (geometry.quarter_turn). min_in_plane
    (ViewConfig.ring_min_in_plane): no turn when up's component in the image plane is shorter.
    """
    if up is None:
        return 0
    d = (np.asarray(cam_from_world, np.float64)[:3, :3] @ up)[:2]  # up in the image plane
    if np.hypot(*d) < min_in_plane:  # up nearly along the optical axis: no reliable roll
        return 0
    best, score = 0, -np.inf
    for q in range(4):
        if -d[1] > score:
            best, score = q, -d[1]
        d = np.array([-d[1], d[0]])
    return best
