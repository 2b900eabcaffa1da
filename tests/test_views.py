"""fastmvs_cli.views: MVSNet source scores, source choice, depth ranges (hand-built, synthetic, DTU)."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import pytest

from colmap_builder import CameraSpec, ImageSpec, keep_observations, look_at, ring_poses, ring_project, sphere_points, write_project
from fastmvs_cli.config import ViewConfig
from fastmvs_cli.errors import ViewError
from fastmvs_cli.scene import load_scene
from fastmvs_cli.views import (check_config, depth_range, plan_view, plan_views, planes_for, planes_for_size, trim_tails,
                              view_depths, view_samples, view_scores)
from shared_data import DTU, need



def brute_force_scores(scene, cfg: ViewConfig) -> np.ndarray:
    """The MVSNet score written as the plain double loop over pairs and shared points (test oracle)."""
    V = len(scene.views)
    S = np.zeros((V, V))
    pos = {int(p): k for k, p in enumerate(scene.point_ids)}
    for i in range(V):
        for j in range(i + 1, V):
            shared = set(scene.views[i].point3D_ids.tolist()) & set(scene.views[j].point3D_ids.tolist())
            for p in shared:
                X = scene.points_xyz[pos[p]]
                a, b = scene.views[i].centre - X, scene.views[j].centre - X
                cos = a @ b / np.linalg.norm(a) / np.linalg.norm(b)
                theta = np.degrees(np.arccos(np.clip(cos, -1, 1)))
                sigma = cfg.sigma_low if theta <= cfg.theta0 else cfg.sigma_high
                S[i, j] += np.exp(-((theta - cfg.theta0) ** 2) / (2 * sigma**2))
            S[j, i] = S[i, j]
    return S


def arc_project(root: Path, angles_deg: list[float], n_points: int = 150, radius: float = 6.0):
    """Cameras on a horizontal arc at the given azimuths, all looking at a small ball of points."""
    imgs = []
    for k, a in enumerate(angles_deg):
        r = np.deg2rad(a)
        c = np.array([radius * np.sin(r), 0.0, -radius * np.cos(r)])
        imgs.append(ImageSpec(f"cam_{k}.png", 0, look_at(c, np.zeros(3)), image_id=10 + 3 * k))
    write_project(root, [CameraSpec("PINHOLE", 320, 240, [600, 600, 160, 120])], imgs,
                  sphere_points(n_points, radius=0.4, seed=3))
    return load_scene(root)


def test_scores_match_the_formula_and_rank_by_angle(tmp_path):
    # reference at 0 deg; others at 5, 10, 20, 2 and 30 deg: expected order 5, 10, 20, 30, 2
    # (exp(-25^2/200) > exp(-3^2/2));
    # a second camera at 0 deg (no baseline) scores ~0 and is not a source
    angles = [0.0, 30.0, 10.0, 2.0, 20.0, 5.0, 0.0]
    scene = arc_project(tmp_path, angles)
    cfg = ViewConfig()
    S = view_scores(scene, cfg)
    assert np.allclose(S, S.T) and np.all(np.diag(S) == 0)
    assert np.allclose(S, brute_force_scores(scene, cfg), rtol=1e-6, atol=1e-9)  # arccos loses digits near 0 deg
    plan = plan_view(scene, "cam_0.png", ViewConfig(num_src=6, min_score_ratio=0.0))  # every score, ranked
    got = [angles[int(v.name[4])] for v, _ in plan.sources]
    assert got == [5.0, 10.0, 20.0, 30.0, 2.0]
    assert 0 < S[0, 6] < 0.01  # the duplicate camera
    scores = [s for _, s in plan.sources]
    assert scores == sorted(scores, reverse=True) and scores[0] > 100
    # the score is close to N * exp(...) of the separation angle (points near the centre)
    n_shared = len(set(scene.views[0].point3D_ids) & set(scene.views[5].point3D_ids))
    assert scores[0] > 0.8 * n_shared


def test_scores_vectorised_and_chunked(tmp_path, monkeypatch):
    import fastmvs_cli.views as views_mod

    ring_project(tmp_path, n_views=12, n_points=800)
    scene = load_scene(tmp_path)
    t = time.perf_counter()
    S = view_scores(scene)
    assert time.perf_counter() - t < 1.0
    assert np.allclose(S, brute_force_scores(scene, ViewConfig()), rtol=1e-9, atol=1e-9)
    # the same in many small chunks of point pairs
    monkeypatch.setattr(views_mod, "_PAIR_CHUNK", 1000)
    scene._cache.clear()
    assert np.allclose(view_scores(scene), S, rtol=1e-12, atol=1e-12)


def test_scores_over_the_pair_budget_are_a_sample_of_long_tracks(tmp_path):
    """Issue 16.7: beyond score_pair_budget the score is an unbiased weighted sample of the
    long-track points (linear cost); it keeps the same best sources and scores within a few %."""
    import dataclasses

    ring_project(tmp_path, n_views=24, n_points=3000)  # every point seen by all 24 views: 276 pairs each
    scene = load_scene(tmp_path)
    exact = view_scores(scene)
    cfg = dataclasses.replace(ViewConfig(), score_pair_budget=100_000, score_exact_track=8)
    S = view_scores(scene, cfg)
    assert not np.array_equal(S, exact)  # sampled: ~360 of 3000 points
    big = exact > 0.2 * exact.max()
    assert np.median(np.abs(S[big] - exact[big]) / exact[big]) < 0.1
    assert abs(S.sum() / exact.sum() - 1) < 0.05  # unbiased
    for i in range(len(scene.views)):
        best = set(np.argsort(-exact[i])[:2])
        assert best & set(np.argsort(-S[i])[:3])
    # within the budget: exact
    scene._cache.clear()
    assert np.array_equal(view_scores(scene, dataclasses.replace(cfg, score_pair_budget=10**9)), exact)


def test_zero_score_views_never_chosen_and_explicit_sources(tmp_path):
    # a ring of 6 plus one camera far away looking elsewhere: it shares no points
    poses = ring_poses(6)
    away = look_at(np.array([50.0, 0.0, 0.0]), np.array([100.0, 0.0, 0.0]))
    imgs = [ImageSpec(f"r{k}.png", 0, poses[k]) for k in range(6)] + [ImageSpec("away.png", 0, away)]
    pts = np.vstack([sphere_points(300), np.array([[100.0, 0.0, 0.0]]) + sphere_points(20, seed=5)])
    write_project(tmp_path, [CameraSpec()], imgs, pts, min_track=1)
    scene = load_scene(tmp_path)
    S = view_scores(scene)
    ia = scene.index("away.png")
    assert np.all(S[ia] == 0)
    for v in scene.views:
        if v.name == "away.png":
            continue
        plan = plan_view(scene, v.name, ViewConfig(num_src=10))
        assert "away.png" not in [s.name for s, _ in plan.sources]
        assert all(sc > 0 for _, sc in plan.sources)
    with pytest.raises(ViewError, match="no source"):
        plan_view(scene, "away.png")
    assert [p.ref.name for p in plan_views(scene)] == sorted(f"r{k}.png" for k in range(6))
    # explicit sources: by id and by name, in the given order, duplicates dropped
    r3 = scene.view("r3.png")
    plan = plan_view(scene, "r0.png", sources=[str(r3.image_id), "r1.png", "r3.png"])
    assert [s.name for s, _ in plan.sources] == ["r3.png", "r1.png"]
    with pytest.raises(ViewError, match="reference view itself"):
        plan_view(scene, "r0.png", sources=["r0.png"])
    with pytest.raises(ViewError):
        plan_view(scene, "r0.png", sources=["nope.png"])


def test_synthetic_sources_are_true_neighbours_and_range_brackets_depth(synthetic_scene, tmp_path):
    syn = synthetic_scene
    scene = load_scene(syn.path, workspace=tmp_path / "ws")
    C = np.stack([v.centre for v in scene.views])
    for plan in plan_views(scene):
        i = scene.index(plan.ref)
        # true neighbours: smallest angle between the viewing directions at the scene centre
        d = np.linalg.norm(C - C[i], axis=1)
        nearest = [int(j) for j in np.argsort(d) if j != i][:5]
        assert scene.index(plan.sources[0][0]) in nearest[:2]
        assert all(scene.index(s) in nearest for s, _ in plan.sources)
        gt = syn.depth(plan.ref.name)
        z = gt[gt > 0]
        r = plan.depth
        inside = np.mean((z >= r.depth_min) & (z <= r.depth_max))
        assert inside > 0.97, (plan.ref.name, inside, r)
        # and not wastefully wide: within 1.6x the span of the true depths
        assert r.depth_max - r.depth_min < 1.6 * (np.percentile(z, 99) - np.percentile(z, 1))


def test_far_background_points_do_not_stretch_the_range(tmp_path):
    # object points at depth ~3.6..4.4 and 5 % of points on a far wall at depth ~20
    poses = ring_poses(5, arc_deg=40)
    near = sphere_points(380, radius=0.4, seed=1)
    c0 = -poses[0][:3, :3].T @ poses[0][:3, 3]
    far = -c0 / np.linalg.norm(c0) * 16 + np.random.default_rng(2).normal(scale=0.3, size=(20, 3))
    imgs = [ImageSpec(f"v{k}.png", 0, poses[k]) for k in range(5)]
    write_project(tmp_path, [CameraSpec("PINHOLE", 320, 240, [300, 300, 160, 120])], imgs, np.vstack([near, far]))
    scene = load_scene(tmp_path)
    v = scene.view("v0.png")
    z = view_depths(scene, v)
    assert z.max() > 15  # the far points are observed
    r = depth_range(scene, v)
    assert r.depth_max < 5.0 and r.depth_min > 3.0
    assert r.tails[1] == np.sum(z > 15) and r.tails[3] == 0, r.tails  # the far points: left out, counted
    kept = trim_tails(z)
    assert kept.max() < 5 and len(kept) >= 0.9 * len(z)
    # a wide but continuous spread is not trimmed
    spread = np.linspace(2.0, 30.0, 500)
    assert len(trim_tails(spread)) == 500


def test_a_far_wall_the_other_points_leave_bare_keeps_its_depth(tmp_path):
    # the same share of far points as above (5 %), but spread over view 0's picture as a wall
    # behind the object is, where no object point falls: the range reaches the wall. The same
    # points put among the object's (scattered outliers) are trimmed.
    poses = ring_poses(5, arc_deg=40)
    near = sphere_points(380, radius=0.4, seed=1)
    K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
    T = poses[0]
    rng = np.random.default_rng(2)
    px = np.c_[rng.uniform(20, 300, 10), rng.uniform(20, 220, 10), np.ones(10)]  # [10, 3] over the image
    px = np.vstack([px, px + [4.0, 3.0, 0.0]])  # [20, 3]: features come in groups on a textured wall

    def behind(pixels: np.ndarray, depth: float = 20.0) -> np.ndarray:  # view 0's pixels at that depth -> [n, 3] world
        return (pixels @ np.linalg.inv(K).T * depth - T[:3, 3]) @ T[:3, :3]

    imgs = [ImageSpec(f"v{k}.png", 0, poses[k]) for k in range(5)]
    write_project(tmp_path / "wall", [CameraSpec("PINHOLE", 320, 240, [300, 300, 160, 120])], imgs,
                  np.vstack([near, behind(px)]))
    scene = load_scene(tmp_path / "wall")
    v = scene.view("v0.png")
    z, cells = view_samples(scene, v)
    bare = np.setdiff1d(cells[z > 15], cells[z < 15])
    assert np.mean(z > 15) < 0.1 and len(bare) >= 5, len(bare)  # a tail of the points, alone in 5+ of 64 cells
    r = depth_range(scene, v)
    assert r.depth_max > 20 and r.depth_min > 3.0 and r.sampling == "inverse", r
    assert r.tails[1] == 0 and r.tails[3] == np.sum(z > 15), r.tails  # kept, counted
    assert trim_tails(z, ViewConfig(), cells).max() > 19  # kept ...
    assert trim_tails(z).max() < 5  # ... where the image positions are not given
    assert depth_range(scene, v, ViewConfig(tail_keep_area=1.5)).depth_max < 5.0  # above 1: trimmed as before
    with pytest.raises(ViewError, match="tail_keep_area"):
        check_config(ViewConfig(tail_keep_area=0.0))
    with pytest.raises(ViewError, match="tail_cell_agree"):
        check_config(ViewConfig(tail_cell_agree=0.5))

    # far points that do not agree in depth within a cell (strays, outliers) are not a surface: the
    # same pixels, every second point 1.5x deeper
    write_project(tmp_path / "lone", [CameraSpec("PINHOLE", 320, 240, [300, 300, 160, 120])], imgs,
                  np.vstack([near, behind(px[:10]), behind(px[10:], 30.0)]))
    scene = load_scene(tmp_path / "lone")
    v = scene.view("v0.png")
    assert view_depths(scene, v).max() > 25 and depth_range(scene, v).depth_max < 5.0

    # outliers: 20 far points, each at the pixel of an object point in view 0
    xc = near @ T[:3, :3].T + T[:3, 3]
    on_object = np.c_[xc[:20, :2] / xc[:20, 2:] @ K[:2, :2].T + K[:2, 2], np.ones(20)]
    write_project(tmp_path / "outliers", [CameraSpec("PINHOLE", 320, 240, [300, 300, 160, 120])], imgs,
                  np.vstack([near, behind(on_object)]))
    scene = load_scene(tmp_path / "outliers")
    v = scene.view("v0.png")
    assert view_depths(scene, v).max() > 15 and depth_range(scene, v).depth_max < 5.0


def test_few_points_take_the_range_from_neighbours(tmp_path, caplog):
    cam = CameraSpec("PINHOLE", 320, 240, [300, 300, 160, 120])
    ring_project(tmp_path, n_views=8, camera=cam)
    keep_observations(tmp_path / "sparse" / "0", "view_02.png", 4)  # image_id 3
    scene = load_scene(tmp_path)
    v = scene.view(3)
    assert len(v.point3D_ids) == 4
    with caplog.at_level(logging.WARNING, logger="fastmvs"):
        r = depth_range(scene, v)
    assert "neighbours" in caplog.text and r.origin == "neighbours"
    true_z = view_depths(scene, v, np.arange(len(scene.point_ids)), in_image=True)
    assert r.depth_min < np.percentile(true_z, 2) and r.depth_max > np.percentile(true_z, 98)


def test_depth_overrides(tmp_path):
    ring_project(tmp_path, n_views=4)
    scene = load_scene(tmp_path)
    v = scene.views[0]
    auto = depth_range(scene, v)
    D = planes_for(v)
    assert auto.num_depth == D and auto.origin == "points"
    assert np.isclose(auto.values()[-1], auto.depth_max) and len(auto.values()) == D
    r = depth_range(scene, v, ViewConfig(depth_min=2.0, depth_max=6.0, num_depth=48))
    assert (r.depth_min, r.depth_max, r.num_depth, r.origin) == (2.0, 6.0, 48, "fixed")
    assert np.isclose(r.depth_interval, 4.0 / 47)
    r = depth_range(scene, v, ViewConfig(depth_min=2.0, depth_interval=0.05, num_depth=32))
    assert np.isclose(r.depth_max, 2.0 + 31 * 0.05)
    r = depth_range(scene, v, ViewConfig(depth_interval=0.01))
    assert r.depth_min == auto.depth_min and np.isclose(r.depth_max, auto.depth_min + (D - 1) * 0.01)
    r = depth_range(scene, v, ViewConfig(depth_max=9.0))
    assert r.depth_min == auto.depth_min and r.depth_max == 9.0
    for bad in (ViewConfig(num_depth=50), ViewConfig(num_depth=0), ViewConfig(depth_min=5.0, depth_max=4.0),
                ViewConfig(depth_min=1.0, depth_max=2.0, depth_interval=0.1), ViewConfig(depth_interval=-1.0),
                ViewConfig(depth_min=-1.0, depth_max=2.0)):
        with pytest.raises(ViewError):
            depth_range(scene, v, bad)


@need(DTU)
def test_dtu_ring_neighbours_and_depth_ranges():
    scene = load_scene(DTU)
    t = time.perf_counter()
    plans = plan_views(scene)
    assert time.perf_counter() - t < 2.0
    assert len(plans) == 49
    C = np.stack([v.centre for v in scene.views])
    for p in plans:
        i = scene.index(p.ref)
        nearest = [int(j) for j in np.argsort(np.linalg.norm(C - C[i], axis=1)) if j != i][:8]
        assert len(p.sources) == 4
        assert all(scene.index(s) in nearest for s, _ in p.sources), p.ref.name
        r = p.depth
        assert 350 < r.depth_min < r.depth_max < 1100, (p.ref.name, r)
        z = view_depths(scene, p.ref)
        assert np.mean((z >= r.depth_min) & (z <= r.depth_max)) > 0.9
    # the reference network's golden sources for 000010 (shared/golden/README.md), as a set
    p10 = plan_view(scene, "000010.jpg")
    assert {s.name for s, _ in p10.sources} == {"000012.jpg", "000009.jpg", "000000.jpg", "000013.jpg"}
    # views that see the far background (1300-2000 mm) keep a range near the object's
    for name in ("000037.jpg", "000038.jpg", "000039.jpg"):
        z = view_depths(scene, scene.view(name))
        assert z.max() > 1800
        r = plan_view(scene, name).depth
        assert r.depth_max < 800


def test_weak_sources_after_the_second_are_left_out(tmp_path):
    """The last view of a walk: its neighbours at 5 and 10 degrees share everything, a view at 32
    degrees scores ~3 % of the best (> min_score). With --num-src 3 it is left out (it is the third,
    below min_score_ratio of the best, and too wide for the geometric fill); as the second source
    it is kept whatever its score; min_score_ratio 0 keeps it as the old rule did."""
    scene = arc_project(tmp_path / "walk", [0.0, 5.0, 10.0, 32.0])
    S = view_scores(scene)
    i, weak = scene.index("cam_0.png"), scene.index("cam_3.png")
    assert ViewConfig().min_score <= S[i, weak] < ViewConfig().min_score_ratio * S[i].max(), S[i]
    names = lambda plan: [v.name for v, _ in plan.sources]  # noqa: E731
    assert names(plan_view(scene, "cam_0.png", ViewConfig(num_src=3))) == ["cam_1.png", "cam_2.png"]
    assert names(plan_view(scene, "cam_0.png", ViewConfig(num_src=3, min_score_ratio=0.0))) == [
        "cam_1.png", "cam_2.png", "cam_3.png"]
    pair = arc_project(tmp_path / "pair", [0.0, 5.0, 32.0])
    assert names(plan_view(pair, "cam_0.png", ViewConfig(num_src=3))) == ["cam_1.png", "cam_2.png"]


def test_a_source_weak_only_for_lack_of_shared_points_comes_back_by_view_geometry(tmp_path, caplog):
    """The weak-source rule judges scores; the geometric fill judges what the views see. A view at
    20 degrees that keeps only 4 of its observations (a thin model there) scores under
    min_score_ratio of the best and is left out by the score rule, but it sees the reference's
    surface at a good angle, so the fill (which runs where sources are short) brings it back,
    and says so. Entry-P10's weak sources, by contrast, fail the fill's own test as well."""
    arc_project(tmp_path, [0.0, 5.0, 10.0, 20.0])
    keep_observations(tmp_path / "sparse" / "0", "cam_3.png", 4)
    scene = load_scene(tmp_path)
    S = view_scores(scene)
    i, thin = scene.index("cam_0.png"), scene.index("cam_3.png")
    assert ViewConfig().min_score <= S[i, thin] < ViewConfig().min_score_ratio * S[i].max(), S[i]
    with caplog.at_level(logging.INFO, logger="fastmvs"):
        plan = plan_view(scene, "cam_0.png", ViewConfig(num_src=3))
    assert [v.name for v, _ in plan.sources] == ["cam_1.png", "cam_2.png", "cam_3.png"]
    assert "1 more by view geometry (cam_3.png)" in caplog.text


def test_thin_sparse_model_sources_filled_by_view_geometry(tmp_path, caplog):
    """A 16-view ring (10 degree steps) whose sparse model is thin (2 points sampled per view, 30 in all): the
    shared-point score alone gives some views fewer than --num-src sources; view geometry fills them
    up with views that see the same surface within 30 degrees."""
    import logging

    from fastmvs_cli.synthetic import make_scene
    from fastmvs_cli.views import geometric_scores, select_sources

    make_scene(tmp_path, kind="object", num_views=16, size=(160, 128), seed=9_100_008, table=False,
               view_step_deg=10.0, points_per_view=2)
    scene = load_scene(tmp_path)
    cfg = ViewConfig()
    S = view_scores(scene, cfg)
    by_points = [int(((S[i] >= cfg.min_score) & (np.arange(len(S)) != i)).sum()) for i in range(len(S))]
    assert min(by_points) < cfg.num_src, by_points  # the model is thin enough to starve some views
    G = geometric_scores(scene, cfg)
    with caplog.at_level(logging.INFO, logger="fastmvs"):
        for i, v in enumerate(scene.views):
            src = select_sources(scene, v, cfg)
            assert len(src) == cfg.num_src, (v.name, by_points[i])
            for s, _ in src:  # every source looks at the same part of the scene from within 35 degrees
                cos = np.dot(v.cam_from_world[2, :3], s.cam_from_world[2, :3])
                assert cos > np.cos(np.deg2rad(35)), (v.name, s.name)
                assert S[i, scene.index(s)] >= cfg.min_score or G[i, scene.index(s)] >= cfg.fill_min_overlap
    assert "more by view geometry" in caplog.text


def poor_view_project(root: Path) -> dict[str, int]:
    """A ring of 8 around a ball of points plus three poor views (issue 16.6): ``sky.png`` looks away
    from everything (0 points), ``three.png`` looks at the ball but keeps only 3 of its observations,
    ``edge.png`` (narrow lens) sees 2 points at the ball's edge and nothing else. -> name: points seen."""
    pts = sphere_points(400)
    poses = ring_poses(8)
    narrow = CameraSpec("PINHOLE", 320, 240, [4000.0, 4000.0, 160.0, 120.0])
    centre = np.array([4.0 * np.sin(0.3), 0.0, -4.0 * np.cos(0.3)])
    edge = None
    for off in np.linspace(0.5, 1.5, 201):  # aim beside the ball until exactly 2 points are in the image
        T = look_at(centre, np.array([off * np.cos(0.3), 0.0, off * np.sin(0.3)]))
        xc = pts @ T[:3, :3].T + T[:3, 3]
        uv = xc[:, :2] / xc[:, 2:] * 4000.0 + np.array([160.0, 120.0])
        if np.sum((uv[:, 0] >= 0) & (uv[:, 0] < 320) & (uv[:, 1] >= 0) & (uv[:, 1] < 240)) == 2:
            edge = T
            break
    assert edge is not None
    sky = look_at(np.array([0.0, 0.0, -4.0]), np.array([0.0, 0.0, -10.0]))
    imgs = [ImageSpec(f"r{k}.png", 0, poses[k]) for k in range(8)] + [
        ImageSpec("sky.png", 0, sky), ImageSpec("three.png", 0, ring_poses(16)[3]), ImageSpec("edge.png", 1, edge)]
    write_project(root, [CameraSpec(), narrow], imgs, pts)
    rec = keep_observations(root / "sparse" / "0", "three.png", 3)
    return {i.name: int(i.num_points3D) for i in rec.images.values()}


def test_a_poor_view_does_not_stop_the_project(tmp_path, caplog):
    """Issue 16.6: a view with 0-3 sparse points takes its range from its neighbours' points in its
    image, else from its sources' ranges, else it is skipped with a warning (never an error)."""
    seen = poor_view_project(tmp_path)
    assert (seen["sky.png"], seen["three.png"], seen["edge.png"]) == (0, 3, 2)
    scene = load_scene(tmp_path)
    skipped: dict[str, str] = {}
    with caplog.at_level(logging.WARNING, logger="fastmvs"):
        plans = {p.ref.name: p for p in plan_views(scene, ViewConfig(num_depth=48, num_src=3), skipped=skipped)}
    assert skipped == {"sky.png": "no source views"} and "sky.png" in caplog.text
    assert plans["three.png"].depth.origin == "neighbours"
    assert plans["edge.png"].depth.origin == "sources" and plans["edge.png"].sources
    z_true = view_depths(scene, scene.view("three.png"), np.arange(len(scene.point_ids)), in_image=True)
    for name in ("three.png", "edge.png", "r0.png"):
        d = plans[name].depth
        assert 2.0 < d.depth_min < 3.5 and 4.5 < d.depth_max < 6.0, (name, d)  # the ball: 3..5 from the ring
    assert plans["three.png"].depth.depth_min <= z_true.min() and plans["three.png"].depth.depth_max >= z_true.max()
    # one view alone in info (its plan is asked for): the same fallbacks, never a crash
    assert plan_view(scene, "edge.png", ViewConfig(num_depth=48)).depth.origin == "sources"


def test_planes_follow_the_image_size():
    """Without --num-depth, D is 48 per 640 pixels of the longest side (the network's training and
    test settings: 48 at 640, 96 at 1280), a multiple of 8, at least 32; --num-depth wins."""
    assert [planes_for_size(n) for n in (1280, 960, 640, 480, 320, 100)] == [96, 72, 48, 40, 32, 32]
    assert planes_for_size(1000) == 72 and planes_for_size(1600) == 120
    assert planes_for_size(320, ViewConfig(num_depth=96)) == 96
    with pytest.raises(ViewError):
        check_config(ViewConfig(min_planes=12))
