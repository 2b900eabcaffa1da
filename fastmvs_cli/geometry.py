"""Pure, batched camera geometry shared by the network, fusion and eval.

Conventions (the only place they are written as formulas):

- ``cam_from_world`` is a 4x4 world-to-camera matrix: ``x_cam = R @ x_world + t``.
- Camera axes: x right, y down, z forward. Depth is ``z_cam`` (along the optical axis).
- Pixel (row i, col j) has its centre at ``(u, v) = (j + 0.5, i + 0.5)`` (COLMAP's convention).
  A point projects to ``u = fx * x / z + cx``, ``v = fy * y / z + cy``.
- Scaling an image by (sx, sy) (``cv2.resize``, whose samples are pixel centres) scales
  ``fx, cx`` by sx and ``fy, cy`` by sy exactly; cropping ``x0`` columns / ``y0`` rows from the
  left / top subtracts them from ``cx`` / ``cy``.
- Turning an H x W image a quarter clockwise (``np.rot90(img, -1)``) maps (u, v) to (H - v, u):
  the same camera rolled about its optical axis (:func:`quarter_turn`).
- ``shape = (H, W)`` (rows, columns); ``size = (W, H)``.
- ``grid_sample`` is always called with ``align_corners=False``; continuous pixel coordinate u
  maps to the normalised ``u / W * 2 - 1`` (see :func:`uv_to_grid`).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

ArrayLike = np.ndarray | torch.Tensor


def scale_intrinsics(K: ArrayLike, sx: float, sy: float | None = None) -> ArrayLike:
    """K of an image resized by (sx, sy). K: [..., 3, 3] -> [..., 3, 3]."""
    sy = sx if sy is None else sy
    out = K.clone() if isinstance(K, torch.Tensor) else np.array(K, dtype=np.float64, copy=True)
    out[..., 0, :] = out[..., 0, :] * sx
    out[..., 1, :] = out[..., 1, :] * sy
    return out


def quarter_turn(K: np.ndarray, cam_from_world: np.ndarray, height: int) -> tuple[np.ndarray, np.ndarray]:
    """The camera of an image turned a quarter clockwise: (u, v) -> (H - v, u), depth unchanged.

    K: [..., 3, 3], cam_from_world: [..., 4, 4], height: H of the image before the turn.
    -> (K' [..., 3, 3], cam_from_world' [..., 4, 4]) with K' R = A K (A the pixel map above, R the
    roll x' = -y, y' = x): K' = [[fy, 0, H - cy], [0, fx, cx], [0, 0, 1]] without skew.
    """
    A = np.array([[0.0, -1.0, height], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    K2 = A @ np.asarray(K, np.float64) @ R.T
    R4 = np.eye(4)
    R4[:3, :3] = R
    return K2, R4 @ np.asarray(cam_from_world, np.float64)


def turn_cameras(K: np.ndarray, cam_from_world: np.ndarray, size: tuple[int, int], quarters: int):
    """Cameras of (W, H) images turned ``quarters`` times a quarter clockwise (:func:`quarter_turn`
    once per quarter, the height alternating). K: [..., 3, 3], cam_from_world: [..., 4, 4] -> both."""
    W, H = size
    for _ in range(quarters % 4):
        K, cam_from_world = quarter_turn(K, cam_from_world, H)
        W, H = H, W
    return K, cam_from_world


def turn_image(a: np.ndarray, quarters: int) -> np.ndarray:
    """[..., H, W] turned ``quarters`` times a quarter clockwise (negative: counter-clockwise)."""
    return np.ascontiguousarray(np.rot90(a, -quarters, axes=(-2, -1)))


#: The mirror of a camera frame or of the world: x negated (determinant -1).
MIRROR_X = np.diag([-1.0, 1.0, 1.0, 1.0])


def mirror_cameras(K: np.ndarray, cam_from_world: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    """Cameras of images mirrored left to right (u -> W - u, pixel centres at +0.5), the world
    mirrored with them (x -> -x) so that every rotation stays a rotation: a camera-frame point
    X_c = R X + t becomes M X_c = (M R M)(M X) + M t with M = diag(-1, 1, 1), so
    cam_from_world' = M4 cam_from_world M4 and K' = A K M (A: u -> W - u), i.e. cx' = W - cx and
    the skew negated. Depth along the optical axis is unchanged.
    K: [..., 3, 3] at width W, cam_from_world: [..., 4, 4] -> (K', cam_from_world')."""
    return mirror_intrinsics(K, width), mirror_poses(cam_from_world)


def mirror_intrinsics(K: np.ndarray, width: float) -> np.ndarray:
    """K [..., 3, 3] at width W of :func:`mirror_cameras`: A K M."""
    A = np.array([[-1.0, 0.0, width], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    return A @ np.asarray(K, np.float64) @ MIRROR_X[:3, :3]


def mirror_poses(cam_from_world: np.ndarray) -> np.ndarray:
    """cam_from_world [..., 4, 4] of :func:`mirror_cameras`: M4 cam_from_world M4."""
    return MIRROR_X @ np.asarray(cam_from_world, np.float64) @ MIRROR_X


def mirror_image(a: np.ndarray) -> np.ndarray:
    """[..., H, W] mirrored left to right."""
    return np.ascontiguousarray(a[..., ::-1])


def crop_intrinsics(K: ArrayLike, x0: float, y0: float) -> ArrayLike:
    """K of an image cropped by ``x0`` columns on the left and ``y0`` rows on top."""
    out = K.clone() if isinstance(K, torch.Tensor) else np.array(K, dtype=np.float64, copy=True)
    out[..., 0, 2] = out[..., 0, 2] - x0
    out[..., 1, 2] = out[..., 1, 2] - y0
    return out


def pixel_grid(h: int, w: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Pixel centres, homogeneous. -> [3, h*w] rows (u, v, 1), u = j + 0.5, v = i + 0.5, row-major."""
    v, u = torch.meshgrid(
        torch.arange(h, device=device, dtype=dtype) + 0.5,
        torch.arange(w, device=device, dtype=dtype) + 0.5,
        indexing="ij",
    )
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)])


def unproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Back-project every pixel centre. depth: [B, 1, H, W], K: [B, 3, 3] -> xyz_cam [B, 3, H*W]."""
    b, _, h, w = depth.shape
    rays = torch.linalg.inv(K) @ pixel_grid(h, w, depth.device, depth.dtype)  # [B, 3, HW]
    return rays * depth.reshape(b, 1, h * w)


def transform(a_from_b: torch.Tensor, xyz_b: torch.Tensor) -> torch.Tensor:
    """Apply 4x4 transforms. a_from_b: [B, 4, 4], xyz_b: [B, 3, N] -> xyz_a [B, 3, N]."""
    return a_from_b[:, :3, :3] @ xyz_b + a_from_b[:, :3, 3:4]


def project(xyz_cam: torch.Tensor, K: torch.Tensor, eps: float = 1e-8) -> tuple[torch.Tensor, torch.Tensor]:
    """Perspective projection. xyz_cam: [B, 3, N], K: [B, 3, 3] -> (uv [B, 2, N], z [B, 1, N])."""
    z = xyz_cam[:, 2:3]
    p = K @ xyz_cam
    return p[:, :2] / z.clamp(min=eps), z


def uv_to_grid(uv: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """Continuous pixel coordinates to grid_sample's [-1, 1] (align_corners=False).

    uv: [B, 2, ...] -> grid [B, ..., 2].
    """
    g = torch.stack([uv[:, 0] / w * 2 - 1, uv[:, 1] / h * 2 - 1], dim=-1)
    return g


def sample(image: torch.Tensor, uv: torch.Tensor, padding_mode: str = "zeros") -> torch.Tensor:
    """Bilinear samples of image at pixel coordinates. image: [B, C, H, W], uv: [B, 2, h, w] -> [B, C, h, w]."""
    h, w = image.shape[-2:]
    return F.grid_sample(image, uv_to_grid(uv, h, w), mode="bilinear",
                         padding_mode=padding_mode, align_corners=False)


def camera_centre(cam_from_world: ArrayLike) -> ArrayLike:
    """World position of the camera centre, C = -R^T t. [..., 4, 4] -> [..., 3]."""
    R = cam_from_world[..., :3, :3]
    t = cam_from_world[..., :3, 3:4]
    if isinstance(R, torch.Tensor):
        return (-R.transpose(-1, -2) @ t)[..., 0]
    return (-np.swapaxes(R, -1, -2) @ t)[..., 0]


def relative_pose(dst_from_world: torch.Tensor, src_from_world: torch.Tensor) -> torch.Tensor:
    """dst_from_src = dst_from_world @ inv(src_from_world). [B, 4, 4] each -> [B, 4, 4]."""
    return dst_from_world @ torch.linalg.inv(src_from_world)


def transform_inverse(a_from_b: torch.Tensor, xyz_a: torch.Tensor) -> torch.Tensor:
    """Apply the inverse of 4x4 transforms: xyz_b = R^-1 (xyz_a - t). a_from_b: [B, 4, 4], xyz_a: [B, 3, N] -> [B, 3, N].

    Uses the true inverse of R (not R^T): calibrated rotations (DTU) are orthonormal only to a few
    1e-7, and the reference Fast-MVSNet inverts them; this keeps float32 results close to it.
    """
    return torch.linalg.inv(a_from_b[:, :3, :3]) @ (xyz_a - a_from_b[:, :3, 3:4])


def project_normalized(xyz_cam: torch.Tensor, K: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Perspective projection dividing by z first: uv = (K @ (x/z, y/z, 1))[:2].

    The same values as :func:`project` up to float rounding, in the reference network's order.
    xyz_cam: [B, 3, N], K: [B, 3, 3] -> uv [B, 2, N].
    """
    z = xyz_cam[:, 2:3].clamp(min=eps)
    n = torch.cat([xyz_cam[:, :2] / z, torch.ones_like(z)], 1)
    return (K @ n)[:, :2]


def grid_matrix(h: int, w: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """3x3 map from homogeneous pixel coordinates to grid_sample's [-1, 1] coordinates.

    The matrix form of :func:`uv_to_grid` (``u / W * 2 - 1``, align_corners=False): for
    ``g = grid_matrix(h, w) @ K @ xyz_cam``, ``g[:2] / g[2]`` is the grid point and ``g[2]`` the depth.
    """
    return torch.tensor([[2.0 / w, 0.0, -1.0], [0.0, 2.0 / h, -1.0], [0.0, 0.0, 1.0]], device=device, dtype=dtype)


#: Zero border (pixels) of the tables read by :func:`sample_hwc` and :func:`padded_coords`; 4 keeps
#: every tap of a 4x4 stencil around any clamped coordinate inside the table.
SAMPLE_PAD = 4


def pad_hwc(image_hwc: torch.Tensor, pad: int = SAMPLE_PAD) -> torch.Tensor:
    """Zero-pad a channels-last image on all four sides. [B, H, W, C] -> [B, H + 2 pad, W + 2 pad, C]."""
    return F.pad(image_hwc, (0, 0, pad, pad, pad, pad))


def padded_coords(uv: torch.Tensor, h: int, w: int, pad: int = SAMPLE_PAD):
    """Bilinear coordinates of pixel positions in a table zero-padded by ``pad`` (:func:`pad_hwc`).

    Pixel coordinate u reads the continuous index x = u - 0.5 (pixel centres at +0.5), exactly what
    grid_sample(align_corners=False) does with u / W * 2 - 1. x is clamped to [1, W + 2 pad - 3]
    in the padded frame: points moved by the clamp are so far outside that every tap of theirs
    (up to a 4x4 stencil, columns x0 - 1 .. x0 + 2) reads the zero border, so the result is exact.
    Non-finite coordinates also read zeros.
    uv: [B, 2, N] -> (row index of tap (x0, y0) in the flattened [B * Hp * Wp] table [B, N] int64,
    fx [B, N], fy [B, N], Wp).
    """
    hp, wp = h + 2 * pad, w + 2 * pad
    xy = torch.nan_to_num(uv + (pad - 0.5), nan=0.0, posinf=0.0, neginf=0.0)
    x = xy[:, 0].clamp(1.0, wp - 3.0)
    y = xy[:, 1].clamp(1.0, hp - 3.0)
    x0, y0 = x.floor(), y.floor()
    base = (torch.arange(uv.shape[0], device=uv.device) * (hp * wp)).view(-1, 1)
    index = y0.long() * wp + x0.long() + base
    return index, x - x0, y - y0, wp


def bilinear_taps(uv: torch.Tensor, h: int, w: int, pad: int = SAMPLE_PAD) -> tuple[torch.Tensor, torch.Tensor]:
    """The 4 bilinear taps of :func:`sample` (same convention, zero padding) as rows of a padded table.

    uv: [B, 2, N] -> (index [B*N, 4] int64 into the flattened :func:`pad_hwc` table, weight [B*N, 4]).
    Differentiable with respect to uv through the weights.
    """
    index, fx, fy, wp = padded_coords(uv, h, w, pad)
    offsets = torch.tensor([0, 1, wp, wp + 1], device=uv.device)
    gx, gy = 1 - fx, 1 - fy
    weight = torch.stack([gy * gx, gy * fx, fy * gx, fy * fx], -1).reshape(-1, 4)   # (y0x0, y0x1, y1x0, y1x1)
    return index.reshape(-1, 1) + offsets, weight


def sample_hwc(image_hwc: torch.Tensor, uv: torch.Tensor, padded: bool = False, pad: int = SAMPLE_PAD) -> torch.Tensor:
    """Bilinear samples of a channels-last image (the convention of :func:`sample`, zero padding).

    image_hwc: [B, H, W, C] (or, with ``padded``, the :func:`pad_hwc` table of such an image, to
    pad once and sample many times), uv: [B, 2, N] in the unpadded image's pixels -> [B, N, C].
    One gather of whole C-vectors per tap (embedding_bag): on CPU several times faster than
    grid_sample's per-channel gathers for C >= 16.
    """
    table = image_hwc if padded else pad_hwc(image_hwc, pad)
    b, hp, wp, c = table.shape
    index, weight = bilinear_taps(uv, hp - 2 * pad, wp - 2 * pad, pad)
    out = F.embedding_bag(index, table.reshape(b * hp * wp, c), per_sample_weights=weight.to(table.dtype), mode="sum")
    return out.view(b, -1, c)
