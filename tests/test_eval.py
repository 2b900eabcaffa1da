"""Metrics of fastmvs eval: ground truth scores perfectly, known perturbations score as predicted."""

from __future__ import annotations

import numpy as np
import pytest

from fastmvs_cli.eval.cloud import evaluate_cloud, mesh_distances, nearest_distances, sample_mesh
from fastmvs_cli.eval.masks import MaskIndex, read_point_ids, visual_hull
from fastmvs_cli.eval.metrics import (
    DepthPairs, auto_thresholds, dense_pairs, depth_map_pixels_in_image, pinhole_img_from_cam,
    sample_depth, sparse_pairs, summarize,
)
from fastmvs_cli.geometry import crop_intrinsics, scale_intrinsics

REL = (0.005, 0.01, 0.02)
ABS = (0.01, 0.02, 0.1)

# A slanted plane n . x_cam = c in front of the camera (depth 2.2 .. 3.4 over the image).
PLANE_N = np.array([0.25, -0.15, 1.0])
PLANE_C = 2.8
K_FULL = np.array([[300.0, 0, 163.0], [0, 290.0, 118.0], [0, 0, 1]])  # 330 x 250 image


def plane_depth(K: np.ndarray, h: int, w: int, offset: float = 0.5) -> np.ndarray:
    """Exact z of the plane at the pixel centres (j + offset, i + offset) of an h x w image of camera K."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64) + offset
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    return PLANE_C / (rays @ PLANE_N)


def network_depth_camera() -> tuple[np.ndarray, tuple[int, int]]:
    """Depth-map K and shape of a 330x250 image resized by 0.8 (264x200), centre-cropped to 256x192, halved."""
    K_net = crop_intrinsics(scale_intrinsics(K_FULL, 0.8), (264 - 256) / 2, (200 - 192) / 2)
    return scale_intrinsics(K_net, 0.5), (96, 128)


def gt_in_depth_camera(gt_full: np.ndarray, K_depth: np.ndarray, shape) -> np.ndarray:
    uv = depth_map_pixels_in_image(K_depth, shape, pinhole_img_from_cam(K_FULL))
    return sample_depth(gt_full, uv, edge_tolerance=0.05, nearest_fallback=False)


def test_true_depth_scores_perfectly_through_resize_and_crop():
    gt_full = plane_depth(K_FULL, 250, 330)
    K_d, shape = network_depth_camera()
    pred = plane_depth(K_d, *shape)
    s = summarize(dense_pairs(pred, gt_in_depth_camera(gt_full, K_d, shape)), REL, ABS)
    assert s["count"] == 96 * 128 and s["completeness"] == 1.0
    assert s["median_rel"] < 1e-9 and s["mean_abs"] < 1e-9
    assert all(v == 1.0 for v in s["within_rel"].values())
    assert all(v == 1.0 for v in s["within_abs"].values()) and s["beyond_abs"] == 0.0


def test_half_pixel_shift_is_detected():
    """Pixel centres at integer coordinates (the classic bug) must not score as perfect."""
    gt_full = plane_depth(K_FULL, 250, 330)
    K_d, shape = network_depth_camera()
    shifted = plane_depth(K_d, *shape, offset=0.0)
    s = summarize(dense_pairs(shifted, gt_in_depth_camera(gt_full, K_d, shape)), REL, ABS)
    assert s["median_rel"] > 1e-4  # half a depth-map pixel of slope: ~4e-4 (the exact centres give < 1e-9)


def test_scaled_depth_scores_as_predicted():
    gt_full = plane_depth(K_FULL, 250, 330)
    K_d, shape = network_depth_camera()
    gt = gt_in_depth_camera(gt_full, K_d, shape)
    pred = plane_depth(K_d, *shape) * 1.01
    s = summarize(dense_pairs(pred, gt), REL, ABS)
    assert abs(s["median_rel"] - 0.01) < 1e-9 and abs(s["mean_rel"] - 0.01) < 1e-9
    assert abs(s["mean_abs"] - 0.01 * gt.mean()) < 1e-9
    assert s["within_rel"][0.005] == 0.0 and s["within_rel"][0.02] == 1.0
    # absolute errors are 0.022 .. 0.034 scene units
    assert s["within_abs"][0.01] == 0.0 and s["within_abs"][0.1] == 1.0 and s["beyond_abs"] == 0.0


def test_completeness_confidence_and_mask():
    K_d, shape = network_depth_camera()
    gt = plane_depth(K_d, *shape)
    gt[:, :32] = 0  # no surface on the left quarter
    pred = plane_depth(K_d, *shape)
    pred[:48] = 0  # no estimate on the top half
    conf = np.ones(shape)
    conf[:, 64:] = 0.1  # right half unconfident
    s = summarize(dense_pairs(pred, gt), REL, ABS)
    assert s["reference_count"] == 96 * 96 and abs(s["completeness"] - 0.5) < 1e-12
    s = summarize(dense_pairs(pred, gt, conf, min_confidence=0.5), REL, ABS)
    assert abs(s["completeness"] - (48 * 32) / (96 * 96)) < 1e-12
    mask = np.zeros(shape, bool)
    mask[48:, :] = True  # the object is the bottom half: fully estimated
    s = summarize(dense_pairs(pred, gt, mask=mask), REL, ABS)
    assert s["reference_count"] == 48 * 96 and s["completeness"] == 1.0 and s["median_rel"] < 1e-12


def test_depth_edges_are_left_out_of_ground_truth_but_estimates_fall_back_to_nearest():
    depth = np.full((20, 20), 5.0)
    depth[:, 10:] = 10.0
    uv = np.array([[10.0, 5.5], [9.0, 5.5], [12.0, 5.5], [10.0, -3.0]])  # on the edge, left, right, outside
    gt = sample_depth(depth, uv, 0.05, nearest_fallback=False)
    est = sample_depth(depth, uv, 0.05, nearest_fallback=True)
    assert gt.tolist() == [0.0, 5.0, 10.0, 0.0]
    assert est[0] in (5.0, 10.0) and est[1:].tolist() == [5.0, 10.0, 0.0]


def test_sparse_points_score_like_the_dense_truth():
    K_d, shape = network_depth_camera()
    rng = np.random.default_rng(0)
    # points on the plane, seen by a camera at the origin looking down +z (cam_from_world = identity)
    uv = rng.uniform([0, 0], [128, 96], size=(500, 2))
    rays = np.c_[uv, np.ones(500)] @ np.linalg.inv(K_d).T
    xyz = rays * (PLANE_C / (rays @ PLANE_N))[:, None]
    behind = np.array([[0.0, 0.0, -3.0], [50.0, 0.0, 3.0]])  # behind the camera, outside the frame
    xyz_all = np.r_[xyz, behind]
    depth = plane_depth(K_d, *shape)
    pairs, in_frame = sparse_pairs(depth, K_d, np.eye(4), xyz_all)
    assert in_frame.sum() == 500 and pairs.reference_count == 500
    s = summarize(pairs, REL, ABS)
    assert s["completeness"] == 1.0 and s["median_rel"] < 1e-9 and s["within_rel"][0.005] == 1.0
    s = summarize(sparse_pairs(depth * 1.01, K_d, np.eye(4), xyz_all)[0], REL, ABS)
    assert abs(s["median_rel"] - 0.01) < 1e-9 and s["within_rel"][0.005] == 0.0
    conf = np.zeros(shape)
    s = summarize(sparse_pairs(depth, K_d, np.eye(4), xyz_all, conf, min_confidence=0.5)[0], REL, ABS)
    assert s["count"] == 0 and s["completeness"] == 0.0


def test_pairs_pool_over_views():
    a = DepthPairs(np.array([1.0, 2.0]), np.array([1.0, 2.0]), 4)
    b = DepthPairs(np.array([3.3]), np.array([3.0]), 1)
    s = summarize(DepthPairs.concat([a, b]), REL, ABS)
    assert s["count"] == 3 and s["completeness"] == 3 / 5 and abs(s["median_abs"]) < 1e-12
    assert abs(s["within_rel"][0.02] - 2 / 3) < 1e-12


def test_auto_thresholds_give_dtu_millimetres():
    assert auto_thresholds(650.0, (0.0015, 0.003, 0.015)) == (1.0, 2.0, 10.0)
    assert auto_thresholds(0.55, (0.0015, 0.003, 0.015)) == (0.0008, 0.002, 0.008)


def _square(size: float = 1.0):
    v = np.array([[0, 0, 0], [size, 0, 0], [size, size, 0], [0, size, 0]], dtype=np.float64)
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def test_cloud_ground_truth_scores_perfectly():
    v, f = _square()
    gt = sample_mesh(v, f, 20000, seed=1)
    s = evaluate_cloud(gt, gt, thresholds=(0.001, 0.01))
    assert s["accuracy_mean"] == 0.0 and s["completeness_mean"] == 0.0
    assert s["fscore"][0.001] == 1.0 and s["fscore"][0.01] == 1.0
    s = evaluate_cloud(gt, gt, thresholds=(0.001,), gt_mesh=(v, f))
    assert s["accuracy_median"] < 1e-6 and s["fscore"][0.001] == 1.0


def test_cloud_shifted_by_offset_scores_the_offset():
    v, f = _square()
    gt = sample_mesh(v, f, 20000, seed=1)
    offset = 0.004
    pred = sample_mesh(v, f, 20000, seed=2) + np.array([0.0, 0.0, offset])
    s = evaluate_cloud(pred, gt, thresholds=(0.002, 0.01), gt_mesh=(v, f))
    assert abs(s["accuracy_mean"] - offset) < 1e-6 and abs(s["accuracy_median"] - offset) < 1e-6
    assert s["precision"][0.002] == 0.0 and s["precision"][0.01] == 1.0 and s["fscore"][0.002] == 0.0
    # completeness: >= the offset, a little more for point spacing (~0.007 between samples)
    assert offset <= s["completeness_median"] < offset + 0.005
    # half the cloud missing: recall drops to about a half, precision stays
    s = evaluate_cloud(pred[pred[:, 0] < 0.5], gt, thresholds=(0.01,), gt_mesh=(v, f))
    assert abs(s["recall"][0.01] - 0.5) < 0.03 and s["precision"][0.01] == 1.0


def test_mesh_distance_is_precise_far_from_the_origin():
    v, f = _square(10.0)
    far = np.array([5000.0, -3000.0, 800.0])
    q = np.array([[5.0, 5.0, 0.5], [2.0, 3.0, -1.0]])
    d = mesh_distances(q + far, v + far, f)
    assert np.allclose(d, [0.5, 1.0], atol=1e-4)
    assert np.allclose(nearest_distances(q, np.array([[5.0, 5.0, 0.0]])), [0.5, np.sqrt(9 + 4 + 1)])


def test_visual_hull_keeps_points_inside_every_mask():
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    mask = np.zeros((100, 100), bool)
    mask[40:60, 40:60] = True  # a 20 px square: +-0.5 units at depth 5
    front = np.eye(4)
    front[2, 3] = 5.0  # camera 5 units before the origin, looking along +z
    side = np.array([[0, 0, -1, 0], [0, 1, 0, 0], [1, 0, 0, 5.0], [0, 0, 0, 1]], float)  # at x=-5 looking along +x
    views = [(front, pinhole_img_from_cam(K), mask), (side, pinhole_img_from_cam(K), mask)]
    pts = np.array([[0, 0, 0], [0.7, 0, 0], [0, 0, 0.7], [0, 0.7, 0], [0, 0, -20], [0, 0, 10]], float)
    # origin inside both; x=0.7 outside the front mask; z=0.7 outside the side mask; y=0.7 outside
    # both; (0,0,-20) is seen by no camera; (0,0,10) is in the front frame only, inside its mask
    assert visual_hull(pts, views).tolist() == [True, False, False, False, False, True]


def test_mask_lookup_by_stem_colmap_name_and_number(tmp_path):
    import cv2

    for name in ("007.png", "a__b.png", "c.jpg.png"):
        cv2.imwrite(str(tmp_path / name), np.zeros((4, 4), np.uint8))
    (tmp_path / "ids.txt").write_text("# ids\n3\n17 42\n")
    idx = MaskIndex(tmp_path)
    assert idx.find("000007.jpg").name == "007.png"
    assert idx.find("a/b.jpg").name == "a__b.png"
    assert idx.find("c.jpg").name == "c.jpg.png"
    assert idx.find("000008.jpg") is None
    assert read_point_ids(tmp_path / "ids.txt").tolist() == [3, 17, 42]


@pytest.mark.parametrize("shape", [(7, 9)])
def test_pixels_in_same_image_are_the_pixel_centres(shape):
    K = np.array([[20.0, 0, 4.5], [0, 20.0, 3.5], [0, 0, 1]])
    uv = depth_map_pixels_in_image(K, shape, pinhole_img_from_cam(K))
    assert np.allclose(uv[2, 3], [3.5, 2.5]) and uv.shape == (*shape, 2)
