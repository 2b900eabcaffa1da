"""Views turned upright before the network (fastmvs_cli.orientation): up from a ring of cameras,
the quarter turns that undo a rolled camera, sources taken upside down from their reference, and
depth maps that come back in the view's own orientation (scored against exact GT depth)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fastmvs_cli.config import SceneConfig, ViewConfig
from fastmvs_cli.depth import FeatureCache, infer_view
from fastmvs_cli.orientation import scene_up, source_quarters, upright_quarters
from fastmvs_cli.scene import load_scene
from fastmvs_cli.synthetic import make_scene
from fastmvs_cli.views import plan_views
from fastmvs_cli.estimator import load_estimator

VIEWS = ViewConfig(num_src=2, num_depth=48)
KW = dict(num_views=8, size=(320, 256), texture_size=128, seed=5, view_step_deg=30.0)  # a 210-degree arc


@pytest.fixture(scope="module")
def rolled(tmp_path_factory):
    """The same ring rendered upright and with the camera rolled 90 / 180 / 270 degrees."""
    root = tmp_path_factory.mktemp("roll")
    return {r: make_scene(root / f"r{r}", roll_deg=float(r), **KW) for r in (0, 90, 180, 270)}


def _scene(syn, tmp_path):
    return load_scene(syn.path, workspace=tmp_path / f"ws_{syn.path.name}", config=SceneConfig(max_size=320))


def test_rolled_rings_are_turned_back_upright(rolled, tmp_path):
    expect = {0: 0, 90: 3, 180: 2, 270: 1}  # clockwise quarters that undo the roll
    for r, syn in rolled.items():
        plans = plan_views(_scene(syn, tmp_path), VIEWS)
        assert {p.quarters for p in plans} == {expect[r]}, r
        off = plan_views(_scene(syn, tmp_path), replace(VIEWS, upright=False))
        assert {p.quarters for p in off} == {0}


def test_layouts_that_do_not_tell_up_are_left_alone():
    def cams(centres, look):
        T = np.tile(np.eye(4), (len(centres), 1, 1))
        for k, (c, z) in enumerate(zip(centres, look)):
            z = z / np.linalg.norm(z)
            x = np.cross(z, [0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])  # upright
            x /= np.linalg.norm(x)
            R = np.stack([x, np.cross(z, x), z])
            T[k, :3, :3], T[k, :3, 3] = R, -R @ c
        return T
    line = np.stack([np.linspace(0, 5, 8), np.zeros(8), np.zeros(8)], 1)          # a walk along a facade
    assert scene_up(cams(line, [np.array([0.0, 1.0, 0.0])] * 8)) is None
    wall = np.stack([np.tile(np.arange(4.0), 2), np.zeros(8), np.repeat([0.0, 1.0], 4)], 1)
    assert scene_up(cams(wall, [np.array([0.0, 1.0, 0.0])] * 8)) is None        # a plane facing its normal
    a = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    ring = np.stack([3 * np.cos(a), 3 * np.sin(a), np.full(12, 2.0)], 1)
    up = scene_up(cams(ring, [np.array([0.0, 0.0, 1.0]) - c for c in ring]))    # looking down at the origin
    assert up is not None and up @ np.array([0.0, 0.0, 1.0]) > 0.99


def _ring_cams(elevation_deg: float, upright: bool, n: int = 12) -> np.ndarray:
    """A ring of n cameras looking out (a courtyard walk) or in, tilted up by elevation_deg
    (negative: down); image tops towards world +z when ``upright``, else upside down."""
    T = np.tile(np.eye(4), (n, 1, 1))
    for k, a in enumerate(np.linspace(0, 2 * np.pi, n, endpoint=False)):
        c = np.array([5 * np.cos(a), 5 * np.sin(a), 0.0])
        e = np.deg2rad(elevation_deg)
        z = np.array([np.cos(a) * np.cos(e), np.sin(a) * np.cos(e), np.sin(e)])  # looking outwards
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)  # camera y (image down) towards world -z: tops up
        R = np.stack([x, y, z]) if upright else np.stack([-x, -y, z])
        T[k, :3, :3], T[k, :3, 3] = R, -R @ c
    return T


def test_an_upright_capture_is_never_turned_upside_down():
    """Courtyard / facade walks shot upright with the cameras looking slightly up (castle-P30 about
    11 degrees, entry-P10 3): up is where the image tops point, no view is turned. Only cameras that
    clearly look down say a whole capture was taken upside down."""
    z = np.array([0.0, 0.0, 1.0])
    for elev in (3.0, 11.0, 25.0, -5.0, -40.0):
        T = _ring_cams(elev, upright=True)
        up = scene_up(T)
        assert up is not None and up @ z > 0.99, elev
        assert {upright_quarters(t, up) for t in T} == {0}, elev
    # upside-down photos of cameras looking 40 degrees down: the look decides, every view gets a half turn
    T = _ring_cams(-40.0, upright=False)
    up = scene_up(T)
    assert up is not None and up @ z > 0.99
    assert {upright_quarters(t, up) for t in T} == {2}


def test_a_camera_looking_nearly_along_up_is_not_turned():
    """Up (world +z) seen by a camera tilted 10 degrees from looking straight down: its image-plane
    component is sin(10 deg) = 0.17 long, below ring_min_in_plane (0.3): no turn; with the guard
    off, the weak component still decides (up points along -x in the image: a quarter turn)."""
    t = np.deg2rad(10.0)
    z_cam = np.array([np.sin(t), 0.0, -np.cos(t)])          # optical axis, nearly straight down
    x_cam = np.array([-np.cos(t), 0.0, -np.sin(t)])         # up is along -x_cam by sin(t): "left" in the image
    y_cam = np.cross(z_cam, x_cam)
    T = np.eye(4)
    T[:3, :3] = np.stack([x_cam, y_cam, z_cam])            # rows: world -> camera
    up = np.array([0.0, 0.0, 1.0])
    assert abs(np.hypot(*(T[:3, :3] @ up)[:2]) - np.sin(t)) < 1e-9
    assert upright_quarters(T, up, ViewConfig().ring_min_in_plane) == 0
    assert upright_quarters(T, up, 0.0) == 1


def test_turned_inference_returns_depth_in_the_views_own_orientation(rolled, tmp_path):
    """Rolled 90 degrees: with and without turning, the refined depth is scored against the GT of
    the unturned view; both must be close to it (a depth map left turned would be far off), and the
    feature-cache path must give the same maps as the plain one."""
    model = load_estimator(None, "cpu", "float32")
    syn = rolled[90]
    scene = _scene(syn, tmp_path)
    errs = {}
    for up in (False, True):
        plans = plan_views(scene, replace(VIEWS, upright=up))[:2]
        cache = FeatureCache(model, scene)
        rel = []
        for plan in plans:
            pred = infer_view(model, scene, plan)["refined_depth"]
            cached = infer_view(model, scene, plan, cache)["refined_depth"]
            np.testing.assert_allclose(cached, pred, rtol=1e-4, atol=1e-4)
            gt = syn.depth(plan.ref.name)
            h, w = pred.shape
            gt = gt[1::2, 1::2][:h, :w]
            ok = (gt > plan.depth.depth_min) & (gt < plan.depth.depth_max)
            assert pred.shape == (scene.views[0].camera.size[1] // 2, scene.views[0].camera.size[0] // 2)
            rel.append(np.abs(pred[ok] - gt[ok]) / gt[ok])
        errs[up] = float(np.median(np.concatenate(rel)))
    assert errs[True] < 0.02 and errs[False] < 0.05, errs


def _rolled(T: np.ndarray, deg: float) -> np.ndarray:
    """The camera T [4, 4] rolled ``deg`` about its optical axis."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    R = np.eye(4)
    R[:2, :2] = [[c, -s], [s, c]]
    return R @ T


def test_a_source_rolled_past_90_degrees_from_its_reference_gets_a_half_turn():
    """Reference and source 20 degrees apart on a ring (z up); the source rolled by r about its
    optical axis: a half turn more than the reference's exactly when |r| > 90 degrees, whatever the
    reference's own turn; a source whose image plane barely sees the reference's up is left alone."""
    def cam(angle_deg):
        a = np.radians(angle_deg)
        c = np.array([3 * np.cos(a), 3 * np.sin(a), 1.0])
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        T = np.eye(4)
        T[:3, :3] = np.stack([x, np.cross(z, x), z])
        T[:3, 3] = -T[:3, :3] @ c
        return T

    ref = cam(0.0)
    for q in range(4):
        ref_q = _rolled(ref, -90.0 * q)  # a reference that needs q quarters to be upright
        assert upright_quarters(ref_q, np.array([0.0, 0.0, 1.0])) == q
        for r in (0, 45, 80, 100, 135, 180, 225, 260, 280, 315):
            extra = 2 if 90 < r < 270 else 0
            assert source_quarters(ref_q, q, _rolled(cam(20.0), r - 90.0 * q)) == (q + extra) % 4, (q, r)
    side = np.eye(4)  # a source looking along the reference's top (its x the reference's)
    top, x = -ref[1, :3], ref[0, :3]
    side[:3, :3] = np.stack([x, np.cross(top, x), top])
    assert np.hypot(*(side[:3, :3] @ top)[:2]) < 1e-9
    assert source_quarters(ref, 0, _rolled(side, 180.0)) == 0


def test_sources_taken_upside_down_are_matched_the_same_way_up(tmp_path):
    """A ring with every other camera rolled 180 degrees: every view is turned upright, each source
    on its own, and the depth is far better than with sources left turned like their reference."""
    syn = make_scene(tmp_path / "flip", half_turn_every=2, **KW)
    scene = _scene(syn, tmp_path)
    model = load_estimator(None, "cpu", "float32")
    plans = plan_views(scene, VIEWS)
    up = scene_up(np.stack([v.cam_from_world for v in scene.views]))
    assert up is not None
    for plan in plans:
        own = [upright_quarters(v.cam_from_world, up) for v in plan.views]
        assert plan.view_quarters == own, plan.ref.name
    mixed = [p for p in plans if len(set(p.view_quarters)) > 1]
    assert len(mixed) == len(plans)  # every view's best sources are its (flipped) neighbours
    errs = {}
    for name, turns in (("own", None), ("like the reference", "ref")):
        rel = []
        for plan in mixed[1:4]:
            if turns == "ref":
                plan = replace(plan, source_turns=(plan.quarters,) * len(plan.sources))
            pred = infer_view(model, scene, plan)["refined_depth"]
            h, w = pred.shape
            gt = syn.depth(plan.ref.name)[1::2, 1::2][:h, :w]
            ok = (gt > plan.depth.depth_min) & (gt < plan.depth.depth_max)
            rel.append(np.abs(pred[ok] - gt[ok]) / gt[ok])
        rel = np.concatenate(rel)
        errs[name] = (float(np.median(rel)), float(np.mean(rel < 0.01)))
    assert errs["own"][0] < 0.02 and errs["own"][1] > errs["like the reference"][1] + 0.1, errs


def test_mirrored_cameras_see_the_mirrored_world_at_mirrored_pixels():
    """geometry.mirror_cameras: a point X seen by (K, T) at (u, v) with depth z is seen by the mirrored
    cameras, in the mirrored world (x -> -x), at (W - u, v) with the same depth; their rotations stay
    rotations (the network and COLMAP need proper ones)."""
    from fastmvs_cli.geometry import MIRROR_X, mirror_cameras

    rng = np.random.default_rng(0)
    K = np.array([[500.0, 1.5, 170.3], [0.0, 510.0, 120.2], [0.0, 0.0, 1.0]])
    W = 320
    for _ in range(5):
        q, _r = np.linalg.qr(rng.normal(size=(3, 3)))
        T = np.eye(4)
        T[:3, :3] = q * np.sign(np.linalg.det(q))
        T[:3, 3] = rng.normal(size=3)
        X = np.c_[rng.normal(size=(20, 3)), np.ones(20)]
        X = X[(T @ X.T)[2] > 0.1]
        K2, T2 = mirror_cameras(K, T, W)
        assert abs(np.linalg.det(T2[:3, :3]) - 1.0) < 1e-9
        p, p2 = K @ (T @ X.T)[:3], K2 @ (T2 @ (MIRROR_X @ X.T))[:3]
        np.testing.assert_allclose(p2[2], p[2], atol=1e-12)                       # depth along the axis
        np.testing.assert_allclose(p2[0] / p2[2], W - p[0] / p[2], atol=1e-9)     # u -> W - u
        np.testing.assert_allclose(p2[1] / p2[2], p[1] / p[2], atol=1e-9)


def test_mirrored_inference_returns_depth_in_the_views_own_frame(rolled, tmp_path):
    """DepthEstimator.mirrored (the adapted weights' second network under --adapt) on turned views
    (the ring rolled 90 degrees, turned upright first): its depth, mirrored back, is as close to the
    exact depth of the unmirrored view as the plain network's (a map left mirrored, or cameras
    mirrored with the wrong centre, would be far off), and differs from it (another look, not the
    same pass); the feature cache gives the same maps as the plain path."""
    import dataclasses

    model = load_estimator(None, "cpu", "float32")
    mirrored = dataclasses.replace(model, mirrored=True)
    syn = rolled[90]
    scene = _scene(syn, tmp_path)
    plans = plan_views(scene, replace(VIEWS, upright=True))[:2]
    assert all(p.view_quarters[0] % 2 for p in plans)
    rel, differ = {False: [], True: []}, []
    cache = FeatureCache(mirrored, scene)
    for plan in plans:
        gt = syn.depth(plan.ref.name)
        maps = {}
        for m, est in ((False, model), (True, mirrored)):
            maps[m] = infer_view(est, scene, plan)["refined_depth"]
            h, w = maps[m].shape
            g = gt[1::2, 1::2][:h, :w]
            ok = (g > plan.depth.depth_min) & (g < plan.depth.depth_max)
            rel[m].append(np.abs(maps[m][ok] - g[ok]) / g[ok])
        np.testing.assert_allclose(infer_view(mirrored, scene, plan, cache)["refined_depth"], maps[True],
                                   rtol=1e-4, atol=1e-4)
        differ.append(np.mean(np.abs(maps[True] - maps[False]) > 1e-4 * maps[False]))
    med = {m: float(np.median(np.concatenate(r))) for m, r in rel.items()}
    assert med[True] < 0.02 and med[True] < 1.5 * med[False] + 0.002, med
    assert min(differ) > 0.1, differ
