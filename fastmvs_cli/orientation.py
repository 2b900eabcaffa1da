"""Which way is up: turning views upright before the network.

The network (ours, trained on synthetic scenes lit from above and set on tables, and to a lesser
degree the official checkpoint) is markedly better on upright images. Photos taken with the camera
on its side (templeSparseRing) or upside down are turned a quarter at a time before inference and
the depth maps turned back (exact: :func:`fastmvs_cli.geometry.quarter_turn` rolls the camera
with the image), so nothing after the network sees the turn.

Up is only estimated where the cameras say it clearly: a ring of cameras around an object (the
centres lie in a plane and spread in two directions in it) gives the ring's axis. Its sign comes
from two cues: the side most images' tops point to (``ViewConfig.ring_min_top``: photos taken
upright) and the side the cameras look down from (people photograph objects from above). Where
only one speaks (photos taken with the camera on its side: the look), it decides; where they
disagree, upright photos of cameras looking level or slightly up (a courtyard or facade walk) are
left upright, and only cameras that clearly look down (``ring_clear_look``) say the whole capture
was taken upside down. Anything else (a walk
along a facade: centres on a line; a room or a hemisphere: no thin plane; cameras looking along
the axis) gives no estimate and the views stay as they are.

Sources follow their reference: a source whose image is rolled more than 90 degrees from the
reference's (templeSparseRing's views 12-16 were taken upside down relative to 1-11) gets a half
turn more, so that the network matches patches seen the same way up (its features are not
rotation-invariant: on the temple, views with such a source had 41-78 % of points within 1 %,
the others 91-100 %). Only half turns: they keep the image size the cost volume needs.
"""

from __future__ import annotations

import numpy as np

from fastmvs_cli.config import ViewConfig
from fastmvs_cli.geometry import camera_centre, turn_cameras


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
    R = T[:, :3, :3]
    tilt = float(np.mean(-R[:, 1, :] @ axis))  # mean cosine of the images' tops (camera -y) with the axis
    along = float(np.mean(R[:, 2, :] @ axis))  # ... and of the optical axes
    by_tops = (axis if tilt > 0 else -axis) if abs(tilt) >= config.ring_min_top else None
    by_look = None
    if config.ring_min_look <= abs(along) <= config.ring_max_look:
        by_look = -axis if along > 0 else axis  # the side the cameras look down from
    if by_tops is None or by_look is None or by_tops @ by_look > 0:
        return by_tops if by_tops is not None else by_look
    # the two disagree: upright photos looking up (a courtyard), or a capture upside down looking
    # down; only cameras that clearly look down say the latter
    return by_look if abs(along) >= config.ring_clear_look else by_tops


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


def source_quarters(ref_from_world: np.ndarray, ref_quarters: int, src_from_world: np.ndarray,
                    min_in_plane: float = 0.3) -> int:
    """Quarter turns (0-3) of a source view: the reference's, plus a half turn when the
    reference's image top (after its turn) points into the lower half of the source's image.

    ref_from_world, src_from_world: [4, 4] world->camera. min_in_plane: no extra turn when the
    reference's up is nearly along the source's optical axis (cameras about 90 degrees apart).
    """
    _, T = turn_cameras(np.eye(3), np.asarray(ref_from_world, np.float64), (1, 1), ref_quarters)
    top = -T[1, :3]  # world direction of the turned reference image's top (camera -y)
    _, S = turn_cameras(np.eye(3), np.asarray(src_from_world, np.float64), (1, 1), ref_quarters)
    d = (S[:3, :3] @ top)[:2]  # that direction in the source's image turned like the reference
    if np.hypot(*d) < min_in_plane or -d[1] >= 0:
        return ref_quarters % 4
    return (ref_quarters + 2) % 4
