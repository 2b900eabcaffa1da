"""Metrics of fastmvs eval: ground truth scores perfectly, known perturbations score as predicted."""

from __future__ import annotations

import numpy as np
import pytest

from fastmvs_cli.eval.cloud import evaluate_cloud, mesh_distances, nearest_distances, sample_mesh
from fastmvs_cli.eval.masks import MaskIndex, read_mask, read_point_ids, visual_hull
from fastmvs_cli.eval.metrics import (
    DepthPairs, auto_thresholds, dense_pairs, depth_map_pixels_in_image, pinhole_img_from_cam,
    sample_depth, sparse_pairs, summarize,
)
from fastmvs_cli.geometry import crop_intrinsics, scale_intrinsics
from shared_data import DTU, GOLDEN, need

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
    assert auto_thresholds(0.55, (0.0015, 0.003, 0.015)) == (0.001, 0.002, 0.01)  # temple, metres
    assert auto_thresholds(4.6, (0.0015, 0.003, 0.015)) == (0.005, 0.01, 0.05)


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


def test_relative_cloud_scores_judge_a_far_wall_by_its_distance():
    # camera at the origin, a wall at z = 1 and one at z = 4; the estimate is the GT pushed 0.4 % out
    # along every ray, as depth errors grow with distance: an absolute 0.01 passes the near wall only
    v1, f1 = _square()
    v = np.concatenate([v1 + [0, 0, 1], v1 * [1, 1, 0] + [0, 0, 4]])
    f = np.concatenate([f1, f1 + 4])
    gt = sample_mesh(v, f, 20000, seed=1)
    pred = sample_mesh(v, f, 20000, seed=2) * 1.004
    s = evaluate_cloud(pred, gt, thresholds=(0.01,), gt_mesh=(v, f), centres=np.zeros((1, 3)),
                       rel_thresholds=(0.002, 0.005, 0.02))
    assert abs(s["precision"][0.01] - 0.5) < 0.02  # the far wall is 0.016 off
    r = s["relative"]  # off by 0.004 z / |p|: 0.23-0.4 % of the distance on both walls
    assert r["precision"][0.005] == 1.0 and r["precision"][0.002] == 0.0
    assert r["recall"][0.02] > 0.99 and r["fscore"][0.02] > 0.99  # recall: samples ~0.01 apart
    assert "relative" not in evaluate_cloud(pred, gt, thresholds=(0.01,), gt_mesh=(v, f))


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
    # a vote: inside the masks of half the views that see it is enough at min_share 0.5
    assert visual_hull(pts, views, min_share=0.5).tolist() == [True, True, True, False, False, True]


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


# --- run_eval on an exact scene: a sphere seen from a ring (no network, no renderer) -------------

SPHERE_R = 1.0


def sphere_depth(K: np.ndarray, cam_from_world: np.ndarray, h: int, w: int) -> np.ndarray:
    """Exact z-depth of the sphere (radius SPHERE_R at the origin) at the pixel centres; 0 = background."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5
    d = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # camera rays with z = 1
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    C = -R.T @ t
    wv = d @ R  # world directions (R^T d)
    a = (wv ** 2).sum(-1)
    b = wv @ C
    disc = b ** 2 - a * (C @ C - SPHERE_R ** 2)
    z = (-b - np.sqrt(np.maximum(disc, 0))) / a
    return np.where(disc > 0, z, 0.0)


def sphere_surface_points(n: int, seed: int, around: np.ndarray | None = None, max_deg: float = 180.0) -> np.ndarray:
    """n points on the sphere, within max_deg of the direction ``around``."""
    rng = np.random.default_rng(seed)
    out = []
    while sum(len(o) for o in out) < n:
        p = rng.normal(size=(4 * n, 3))
        p /= np.linalg.norm(p, axis=1, keepdims=True)
        if around is not None:
            p = p[p @ around >= np.cos(np.deg2rad(max_deg))]
        out.append(p)
    return np.concatenate(out)[:n] * SPHERE_R


SPHERE_CAMERA = np.array([[300.0, 0, 161.0], [0, 295.0, 118.5], [0, 0, 1]])  # 320 x 240


@pytest.fixture(scope="module")
def sphere_project(tmp_path_factory):
    """A COLMAP project of 8 cameras on a 60 degree arc around a sphere, with exact GT depth, mesh and points.

    The sparse points lie on the cap within 30 degrees of the arc's middle, so every camera sees
    every point (the builder has no occlusion test); the GT points are the part any camera sees.
    """
    import open3d as o3d
    from colmap_builder import CameraSpec, ImageSpec, ring_poses, write_project
    from fastmvs_cli.depth_io import write_pfm

    root = tmp_path_factory.mktemp("sphere")
    K = SPHERE_CAMERA
    cam = CameraSpec(width=320, height=240, params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    poses = ring_poses(8, arc_deg=60.0)
    imgs = [ImageSpec(f"view_{k:02d}.png", 0, poses[k]) for k in range(8)]
    middle = np.array([np.sin(np.deg2rad(30)), 0.0, -np.cos(np.deg2rad(30))])
    write_project(root, [cam], imgs, sphere_surface_points(400, 3, middle, 30.0), min_track=3)
    for k, T in enumerate(poses):
        write_pfm(root / "gt" / "depth" / f"view_{k:02d}.pfm", sphere_depth(K, T, 240, 320).astype(np.float32))
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=SPHERE_R, resolution=200)
    o3d.io.write_triangle_mesh(str(root / "gt" / "mesh.ply"), mesh)
    centres = np.stack([-T[:3, :3].T @ T[:3, 3] for T in poses])
    gt = sphere_surface_points(80000, 4)
    seen = ((gt @ centres.T) > 2.0).any(axis=1)  # p . C > r^2 is in front of the limb; 2: within 60 degrees
    o3d.io.write_point_cloud(str(root / "gt" / "points.ply"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(gt[seen])))
    return root


def write_estimates(project, workspace, scale: float = 1.0, views: int | None = None) -> None:
    """Depth maps of the true sphere (times ``scale``) at half the network size, and their fused cloud."""
    import open3d as o3d
    from fastmvs_cli.depth_io import DepthCamera, write_cam_txt, write_pfm
    from fastmvs_cli.scene import load_scene

    scene = load_scene(project, workspace=workspace)
    pts = []
    for v in scene.views[:views]:
        K = scale_intrinsics(v.camera.K, 0.5)
        h, w = v.camera.height // 2, v.camera.width // 2
        z = sphere_depth(K, v.cam_from_world, h, w) * scale
        stem = v.name.rsplit(".", 1)[0]
        write_pfm(workspace / "depth" / f"{stem}.pfm", z.astype(np.float32))
        write_pfm(workspace / "depth" / f"{stem}.conf.pfm", np.ones((h, w), np.float32))
        write_cam_txt(workspace / "depth" / f"{stem}_cam.txt", DepthCamera(v.cam_from_world, K, 2.5, 0.02, 96, 4.4))
        vv, uu = np.nonzero(z > 0)
        rays = np.c_[uu + 0.5, vv + 0.5, np.ones(len(uu))] @ np.linalg.inv(K).T * z[vv, uu, None]
        pts.append((rays - v.cam_from_world[:3, 3]) @ v.cam_from_world[:3, :3])  # camera -> world
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(pts)))
    o3d.io.write_point_cloud(str(workspace / "fused.ply"), pcd)


def test_run_eval_true_estimates_score_perfectly(sphere_project, tmp_path):
    from fastmvs_cli.config import EvalConfig
    from fastmvs_cli.eval.run import report_rows, run_eval, write_report

    ws = tmp_path / "ws"
    write_estimates(sphere_project, ws)
    rep = run_eval(sphere_project, workspace=ws, config=EvalConfig(thresholds=(0.005, 0.05)))
    d = rep["depth_vs_gt"]
    assert d["views"] == 8 and d["count"] > 8 * 3000  # the sphere covers ~ a quarter of each 160x96 map
    assert d["completeness"] == 1.0 and d["median_rel"] < 1e-4 and d["within_rel"][0.005] == 1.0  # curved: ~1e-5
    s = rep["depth_vs_sparse"]
    assert s["count"] > 1000 and s["completeness"] == 1.0 and s["median_rel"] < 1e-4
    assert s["within_rel"][0.005] > 0.99  # points at the limb fall back to the nearest pixel
    c = rep["cloud_vs_gt"]
    # accuracy against the mesh: its chords (1e-4) and float32 files; completeness: the depth-map
    # pixels are ~0.02 apart on the surface
    assert c["accuracy_median"] < 5e-4 and c["precision"][0.005] == 1.0 and c["completeness_median"] < 0.02
    assert c["fscore"][0.05] > 0.99
    assert rep["cloud_vs_sparse"]["recall"][0.05] == 1.0
    assert c["relative"]["precision"][0.005] == 1.0 and c["relative"]["fscore"][0.02] > 0.99
    assert rep["cloud_vs_sparse"]["recall_rel"][0.01] == 1.0
    out = write_report(rep, ws / "eval.json")
    import json

    back = json.loads(out.read_text())
    assert back["depth_vs_gt"]["within_rel"]["0.005"] == 1.0 and back["thresholds"] == [0.005, 0.05]
    assert any(r[1] == "completeness" and r[2] == "100.0 %" for r in report_rows(rep))
    assert any(r[1] == "recall @ 1 % of the camera distance" and r[2] == "100.0 %" for r in report_rows(rep))


def test_run_eval_sparse_and_dense_agree_on_a_known_error(sphere_project, tmp_path):
    from fastmvs_cli.eval.run import run_eval

    ws = tmp_path / "ws"
    write_estimates(sphere_project, ws, scale=1.01, views=5)
    from fastmvs_cli.scene import load_scene

    rep = run_eval(sphere_project, scene=load_scene(sphere_project, workspace=ws))  # an already loaded scene
    d, s = rep["depth_vs_gt"], rep["depth_vs_sparse"]
    assert d["views"] == 5 and s["views"] == 5
    assert abs(d["median_rel"] - 0.01) < 1e-4 and abs(s["median_rel"] - 0.01) < 1e-4
    assert d["within_rel"][0.005] == 0.0 and s["within_rel"][0.005] < 0.01
    assert abs(d["median_abs"] - s["median_abs"]) < 0.1 * d["median_abs"]
    # automatic thresholds from the median depth of the sparse points (3 .. 3.3 on this cap)
    assert 3.0 < rep["median_sparse_depth"] < 3.3
    assert rep["thresholds"] == list(auto_thresholds(rep["median_sparse_depth"], rep["settings"]["auto_threshold_fractions"]))


def test_run_eval_masks_restrict_to_the_object(sphere_project, tmp_path):
    import cv2
    from fastmvs_cli.eval.run import run_eval

    ws = tmp_path / "ws"
    write_estimates(sphere_project, ws)
    masks = tmp_path / "masks"
    masks.mkdir()
    for k in range(8):
        m = np.zeros((240, 320), np.uint8)
        m[:120] = 255  # the upper half of every image is 'the object': the upper half of the sphere
        cv2.imwrite(str(masks / f"view_{k:02d}.png"), m)
    full = run_eval(sphere_project, workspace=ws)
    rep = run_eval(sphere_project, workspace=ws, mask_dir=masks)
    d = rep["depth_vs_gt"]
    ratio = d["reference_count"] / full["depth_vs_gt"]["reference_count"]
    assert 0.4 < ratio < 0.6 and d["completeness"] == 1.0 and d["median_rel"] < 1e-4
    assert 0.3 < rep["depth_vs_sparse"]["count"] / full["depth_vs_sparse"]["count"] < 0.7
    c = rep["cloud_vs_gt"]  # both clouds cut to the visual hull: still complete and accurate
    assert 0.3 < c["gt_points"] / full["cloud_vs_gt"]["gt_points"] < 0.7 and c["fscore"][0.05] > 0.99


def test_run_eval_maps_through_a_distorted_original_camera(tmp_path):
    """GT depth in the frame of a SIMPLE_RADIAL original vs depth maps of the undistorted network camera."""
    import pycolmap
    from colmap_builder import CameraSpec, ImageSpec, ring_poses, write_project
    from fastmvs_cli.depth_io import write_pfm
    from fastmvs_cli.eval.run import run_eval

    root = tmp_path / "radial"
    params = [300.0, 161.0, 118.5, -0.08]
    poses = ring_poses(4, arc_deg=30.0)
    middle = np.array([np.sin(np.deg2rad(15)), 0.0, -np.cos(np.deg2rad(15))])
    write_project(root, [CameraSpec("SIMPLE_RADIAL", 320, 240, params)],
                  [ImageSpec(f"r{k}.png", 0, poses[k]) for k in range(4)],
                  sphere_surface_points(300, 5, middle, 30.0), min_track=3)
    cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=320, height=240, params=params)
    v, u = np.mgrid[0:240, 0:320].astype(np.float64) + 0.5
    xy = cam.cam_from_img(np.c_[u.ravel(), v.ravel()])  # distorted pixel centres -> normalised rays
    for k, T in enumerate(poses):
        # the sphere's z along each original (distorted) pixel's ray
        R, t = T[:3, :3], T[:3, 3]
        C = -R.T @ t
        wv = np.c_[xy, np.ones(len(xy))] @ R
        a, b = (wv ** 2).sum(-1), wv @ C
        disc = b ** 2 - a * (C @ C - SPHERE_R ** 2)
        z = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, 0.0).reshape(240, 320)
        write_pfm(root / "gt" / "depth" / f"r{k}.pfm", z.astype(np.float32))
    ws = tmp_path / "ws"
    write_estimates(root, ws)  # undistorts the images into ws, depth maps in the pinhole network camera
    rep = run_eval(root, workspace=ws)
    d = rep["depth_vs_gt"]
    assert d["views"] == 4 and d["count"] > 4 * 2000
    assert d["completeness"] > 0.999 and d["median_rel"] < 1e-4 and d["within_rel"][0.005] > 0.999
    # the same GT read as if the original were the pinhole (distortion ignored) is visibly wrong
    from fastmvs_cli.depth_io import read_cam_txt, read_pfm

    est = read_pfm(ws / "depth" / "r0.pfm").astype(np.float64)
    K0 = np.array([[300.0, 0, 161.0], [0, 300.0, 118.5], [0, 0, 1]])
    uv = depth_map_pixels_in_image(read_cam_txt(ws / "depth" / "r0_cam.txt").K, est.shape, pinhole_img_from_cam(K0))
    gt = sample_depth(read_pfm(root / "gt" / "depth" / "r0.pfm"), uv, 0.05, False)
    wrong = summarize(dense_pairs(est, gt), REL, ABS)
    assert wrong["mean_rel"] > 10 * d["mean_rel"] + 1e-4


def test_run_eval_without_estimates_says_what_to_run(sphere_project, tmp_path):
    from fastmvs_cli.eval.run import EvalError, run_eval

    with pytest.raises(EvalError, match="fastmvs depth"):
        run_eval(sphere_project, workspace=tmp_path / "empty")


def test_eval_command_prints_a_table_and_writes_json(sphere_project, tmp_path):
    import json

    from typer.testing import CliRunner
    from fastmvs_cli.cli import app

    ws = tmp_path / "ws"
    write_estimates(sphere_project, ws, views=3)
    res = CliRunner().invoke(app, ["eval", str(sphere_project), "--output", str(ws), "--thresholds", "0.01,0.05"])
    assert res.exit_code == 0, res.output
    assert "depth vs GT depth" in res.output and "within 0.5 %" in res.output and "P / R / F @ 0.05" in res.output
    rep = json.loads((ws / "eval.json").read_text())
    assert rep["thresholds"] == [0.01, 0.05] and rep["depth_vs_gt"]["views"] == 3
    res = CliRunner().invoke(app, ["eval", str(sphere_project), "--output", str(ws), "--thresholds", "1,x"])
    assert res.exit_code != 0 and "--thresholds" in (res.output + str(res.exception))


# --- a rendered synthetic scene (conftest's session fixture): the sparse metric agrees with the dense one


def mesh_depth_maps(project, workspace, perturb=None) -> None:
    """Depth maps by ray casting the GT mesh at each depth map's own pixel centres (independent of the
    GT depth files and of eval's resampling); ``perturb(z, u, v) -> z`` changes them in a known way."""
    import open3d as o3d
    from fastmvs_cli.depth_io import DepthCamera, stem_of, write_cam_txt, write_pfm
    from fastmvs_cli.scene import load_scene

    mesh = o3d.io.read_triangle_mesh(str(project / "gt" / "mesh.ply"))
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    for v in load_scene(project, workspace=workspace).views:
        K = scale_intrinsics(v.camera.K, 0.5)
        h, w = v.camera.height // 2, v.camera.width // 2
        vv, uu = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5
        d_cam = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(K).T  # z = 1
        R, t = v.cam_from_world[:3, :3], v.cam_from_world[:3, 3]
        d_world = d_cam @ R
        origin = np.broadcast_to(-R.T @ t, d_world.shape)
        hit = rc.cast_rays(o3d.core.Tensor(np.concatenate([origin, d_world], -1).astype(np.float32)))
        z = hit["t_hit"].numpy().astype(np.float64)  # ray parameter along a z = 1 direction: the depth
        z[~np.isfinite(z)] = 0.0
        if perturb is not None:
            z = np.where(z > 0, perturb(z, uu, vv), 0.0)
        stem = stem_of(v.name)
        write_pfm(workspace / "depth" / f"{stem}.pfm", z.astype(np.float32))
        write_cam_txt(workspace / "depth" / f"{stem}_cam.txt", DepthCamera(v.cam_from_world, K, 1.0, 0.1, 96, 10.5))


def test_synthetic_true_depth_scores_perfectly_dense_and_sparse(synthetic_scene, tmp_path):
    from fastmvs_cli.eval.run import run_eval

    ws = tmp_path / "ws"
    mesh_depth_maps(synthetic_scene.path, ws)
    rep = run_eval(synthetic_scene.path, workspace=ws)
    d, s = rep["depth_vs_gt"], rep["depth_vs_sparse"]
    assert d["views"] == 8 and d["count"] > 8 * 10000
    # measured: median 5e-8 (float32 files), 99.99 % within 0.5 %; sparse 99.9 % (a few points at edges)
    assert d["completeness"] > 0.999 and d["median_rel"] < 1e-5 and d["within_rel"][0.005] > 0.995
    assert s["count"] > 1000 and s["completeness"] > 0.99 and s["median_rel"] < 1e-5 and s["within_rel"][0.01] > 0.98


def test_synthetic_sparse_metric_agrees_with_dense(synthetic_scene, tmp_path):
    """A known depth error scores the same on the sparse points as on all pixels."""
    from fastmvs_cli.eval.run import run_eval

    ws = tmp_path / "ws"
    mesh_depth_maps(synthetic_scene.path, ws, perturb=lambda z, u, v: z * 1.01)
    rep = run_eval(synthetic_scene.path, workspace=ws)
    d, s = rep["depth_vs_gt"], rep["depth_vs_sparse"]
    assert abs(d["median_rel"] - 0.01) < 2e-4 and abs(s["median_rel"] - 0.01) < 2e-4
    assert d["within_rel"][0.005] < 0.01 and s["within_rel"][0.005] < 0.02
    assert d["within_rel"][0.02] > 0.99 and s["within_rel"][0.02] > 0.98
    # an error that varies quickly over the image (1 % +- 1 %, period 16 depth-map pixels), so that
    # points and pixels sample the same error distribution wherever the surface and its texture are
    ws2 = tmp_path / "ws2"
    mesh_depth_maps(synthetic_scene.path, ws2,
                    perturb=lambda z, u, v: z * (1.01 + 0.01 * np.sin(2 * np.pi * u / 16) * np.sin(2 * np.pi * v / 16)))
    rep = run_eval(synthetic_scene.path, workspace=ws2)
    d, s = rep["depth_vs_gt"], rep["depth_vs_sparse"]
    # measured: median 0.964 % vs 1.001 %, within 0.5 %: 18.8 % vs 17.9 %, within 1 %: 50.0 % vs 49.9 %
    assert 0.008 < d["median_rel"] < 0.012 and abs(d["median_rel"] - s["median_rel"]) < 0.001
    assert 0.1 < d["within_rel"][0.005] < 0.3 and abs(d["within_rel"][0.005] - s["within_rel"][0.005]) < 0.03
    assert abs(d["within_rel"][0.01] - s["within_rel"][0.01]) < 0.03


@need(DTU / "masks", DTU / "points3D_ids_inside_all_masks.txt")
def test_dtu_masks_match_images_and_their_hull_matches_the_listed_points(tmp_path):
    """scan65's masks (000.png <-> 000000.jpg, original frame) keep the listed object points and drop the rest."""
    from fastmvs_cli.eval.inputs import colmap_camera, img_from_cam
    from fastmvs_cli.scene import load_scene

    project = DTU
    scene = load_scene(project, workspace=tmp_path / "ws")
    idx = MaskIndex(project / "masks")
    views = []
    for v in scene.views:
        cam = colmap_camera(scene.cameras[v.camera_id])
        views.append((v.cam_from_world, img_from_cam(cam), read_mask(idx.find(v.name), (cam.height, cam.width))))
    listed = np.isin(scene.point_ids, read_point_ids(project / "points3D_ids_inside_all_masks.txt"))
    inside = visual_hull(scene.points_xyz, views, min_share=0.9)
    # measured: 5,132 of the 5,251 listed points inside, 10 of the 4,084 others
    assert (inside & listed).sum() > 0.95 * listed.sum()
    assert (inside & ~listed).sum() < 0.01 * (~listed).sum()


@need(GOLDEN / "ref010_full_raw_bneval_1280x960_ac1.npz", DTU / "masks")
def test_golden_depth_of_dtu_view_10_scores_like_the_measured_reference(tmp_path):
    """The reference network's refined depth of 000010 (1280x960 input) against the triangulated points.

    shared/golden/README.md measured 0.428 mm median, 83.4 % within 1 mm and 96.1 % within 2 mm
    over all 49 views; one view must land close (we measure 0.444 mm, 81.5 %, 96.9 %).
    """
    from fastmvs_cli.config import EvalConfig
    from fastmvs_cli.depth_io import DepthCamera, write_cam_txt, write_pfm
    from fastmvs_cli.eval.run import run_eval
    from fastmvs_cli.scene import load_scene

    golden = GOLDEN / "ref010_full_raw_bneval_1280x960_ac1.npz"
    project = DTU
    ws = tmp_path / "ws"
    scene = load_scene(project, workspace=ws)
    view = scene.view("000010.jpg")
    assert (view.camera.width, view.camera.height) == (1280, 960)
    depth = np.load(golden)["refined_depth"]  # [480, 640] mm, read in place (never copied into the repo)
    write_pfm(ws / "depth" / "000010.pfm", depth)
    write_cam_txt(ws / "depth" / "000010_cam.txt",
                  DepthCamera(view.cam_from_world, scale_intrinsics(view.camera.K, 0.5), 425.0, 5.325, 96, 930.9))
    rep = run_eval(project, scene=scene, config=EvalConfig(thresholds=(1.0, 2.0, 10.0)), use_masks=False)
    s = rep["depth_vs_sparse"]
    assert s["views"] == 1 and s["count"] > 1000 and s["completeness"] > 0.99
    assert 0.35 < s["median_abs"] < 0.55
    assert 0.75 < s["within_abs"][1.0] < 0.9 and s["within_abs"][2.0] > 0.93 and s["beyond_abs"] < 0.01
    # on the object only: the listed points inside every mask, a subset of those seen
    rep = run_eval(project, scene=scene, config=EvalConfig(thresholds=(1.0, 2.0, 10.0)))
    assert rep["mask_point_ids"] is not None and 300 < rep["depth_vs_sparse"]["count"] < s["count"]
