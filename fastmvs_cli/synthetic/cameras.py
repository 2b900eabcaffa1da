"""Pinhole intrinsics and look-at poses for synthetic camera paths (world z up, camera y down)."""

from __future__ import annotations

import numpy as np

WORLD_UP = np.array([0.0, 0.0, 1.0])


def intrinsics(size: tuple[int, int], fov_deg: float, principal_offset: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """K [3, 3] of a W x H image (size = (W, H)) with horizontal field of view ``fov_deg`` and square pixels.

    The principal point is the image centre (W/2, H/2) in the +0.5 pixel-centre convention, plus an offset.
    """
    w, h = size
    f = 0.5 * w / np.tan(np.radians(fov_deg) / 2)
    return np.array([[f, 0.0, w / 2 + principal_offset[0]], [0.0, f, h / 2 + principal_offset[1]], [0.0, 0.0, 1.0]])


def look_at(centre: np.ndarray, target: np.ndarray, roll_deg: float = 0.0, up: np.ndarray = WORLD_UP) -> np.ndarray:
    """cam_from_world [4, 4] of a camera at ``centre`` whose optical axis (+z) points at ``target``.

    Camera x is right and y is down in the image; ``roll_deg`` rotates about the optical axis.
    """
    centre, target = np.asarray(centre, np.float64), np.asarray(target, np.float64)
    fwd = target - centre
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    if np.linalg.norm(right) < 1e-8:  # looking straight up or down
        right = np.cross(fwd, np.array([0.0, 1.0, 0.0]))
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd])  # rows: camera axes in world coordinates
    if roll_deg:
        c, s = np.cos(np.radians(roll_deg)), np.sin(np.radians(roll_deg))
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ centre
    return T


def centre_of(cam_from_world: np.ndarray) -> np.ndarray:
    """Camera centre in world coordinates [3]."""
    return -cam_from_world[:3, :3].T @ cam_from_world[:3, 3]


def ring_positions(num_views: int, distance: float, step_deg: float, rng: np.random.Generator,
                   elevations_deg: tuple[float, float] = (22.0, 48.0)) -> np.ndarray:
    """DTU-like camera centres around the origin: rows of views ``step_deg`` apart in azimuth, in a snake order.

    -> [V, 3]. One row up to 12 views, two up to 30, else three; rows at elevations spread over the range.
    """
    rows = 1 if num_views <= 12 else 2 if num_views <= 30 else 3
    counts = [num_views // rows + (1 if r < num_views % rows else 0) for r in range(rows)]
    lo, hi = elevations_deg
    elev = [rng.uniform(lo, hi)] if rows == 1 else list(np.linspace(lo, hi, rows) + rng.uniform(-3, 3, rows))
    az0 = rng.uniform(0, 360)
    out = []
    for r, (n, e) in enumerate(zip(counts, elev)):
        az = az0 + (np.arange(n) - (n - 1) / 2) * step_deg + (step_deg / 2 if r % 2 else 0.0)
        if r % 2:
            az = az[::-1]
        for a in az:
            a = np.radians(a + rng.uniform(-1.0, 1.0))
            el = np.radians(e + rng.uniform(-1.5, 1.5))
            d = distance * rng.uniform(0.95, 1.05)
            out.append(d * np.array([np.cos(el) * np.cos(a), np.cos(el) * np.sin(a), np.sin(el)]))
    return np.array(out)


def hemisphere_positions(num_views: int, distance: float, step_deg: float, rng: np.random.Generator,
                         elevations_deg: tuple[float, float] = (15.0, 70.0)) -> np.ndarray:
    """Random camera centres on a spherical band over an azimuth arc of about ``num_views * step_deg`` (max 360),
    sorted by azimuth. -> [V, 3]."""
    arc = min(360.0, num_views * step_deg)
    az0 = rng.uniform(0, 360)
    az = np.sort(rng.uniform(0, arc, num_views)) + az0
    sin_el = rng.uniform(np.sin(np.radians(elevations_deg[0])), np.sin(np.radians(elevations_deg[1])), num_views)
    el = np.arcsin(sin_el)
    d = distance * rng.uniform(0.9, 1.1, num_views)
    a = np.radians(az)
    return d[:, None] * np.stack([np.cos(el) * np.cos(a), np.cos(el) * np.sin(a), np.sin(el)], 1)
