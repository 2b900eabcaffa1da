"""Fusion on exact depth maps: an analytic scene (a ground plane and a sphere) seen by a ring of
hand-placed cameras, its depth maps ray-cast in closed form with the geometry.py conventions."""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from fastmvs_cli import geometry
from fastmvs_cli.config import FuseConfig
from fastmvs_cli.depth_io import DepthCamera, write_cam_txt, write_pfm
from fastmvs_cli.errors import DepthFileError
from fastmvs_cli.fusion import (PLY_PROPERTIES, FuseInput, FusionError, depth_normals, fuse_views,
                                ply_header, write_ply)
from fastmvs_cli.synthetic.cameras import look_at
from shared_data import DTU, need

# the scene: plane z = PLANE_Z (world up = +z) and a sphere resting on it
PLANE_Z = -1.0
SPHERE_C = np.array([0.0, 0.0, 0.0])
SPHERE_R = 1.0
H, W = 64, 80  # depth-map size


def ring_cameras(n: int = 6, radius: float = 5.0, height: float = 2.0, spread_deg: float = 60.0, scale: int = 1):
    """n cameras on an arc around the sphere, all looking at it, for depth maps ``scale`` times
    [H, W] (focal 70 * scale). -> (K [3,3], [n, 4, 4])."""
    f = 70.0 * scale
    K = np.array([[f, 0, scale * W / 2], [0, f, scale * H / 2], [0, 0, 1]])
    angles = np.deg2rad(np.linspace(-spread_deg / 2, spread_deg / 2, n))
    poses = [look_at(np.array([radius * np.cos(a), radius * np.sin(a), height]), np.array([0, 0, -0.3]))
             for a in angles]
    return K, np.stack(poses)


def raycast(K: np.ndarray, cam_from_world: np.ndarray, h: int = H, w: int = W) -> np.ndarray:
    """Exact z-depth [h, w] float32 of plane + sphere at every pixel centre (0: no surface)."""
    rays = (np.linalg.inv(K) @ geometry.pixel_grid(h, w, dtype=torch.float64).numpy())  # [3, hw], z = 1
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    c = R @ SPHERE_C + t  # sphere centre, camera frame
    a = (rays ** 2).sum(0)
    b = -2 * (rays * c[:, None]).sum(0)
    cc = c @ c - SPHERE_R ** 2
    disc = b * b - 4 * a * cc
    s_sphere = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
    s_sphere = np.where(s_sphere > 0, s_sphere, np.inf)
    n = R @ np.array([0.0, 0.0, 1.0])  # plane normal in the camera frame
    d = n @ (R @ np.array([0, 0, PLANE_Z]) + t)  # n . x = d on the plane
    denom = n @ rays
    with np.errstate(divide="ignore", invalid="ignore"):
        s_plane = np.where(np.abs(denom) > 1e-12, d / denom, np.inf)
    s_plane = np.where(s_plane > 0, s_plane, np.inf)
    s = np.minimum(s_sphere, s_plane)
    s = np.where(s < 40.0, s, 0.0)  # far plane: nothing beyond (leaves invalid pixels above the horizon)
    return s.reshape(h, w).astype(np.float32)


def surface_distance(xyz: np.ndarray) -> np.ndarray:
    """Distance of world points [N, 3] to the nearest of plane and sphere."""
    d_plane = np.abs(xyz[:, 2] - PLANE_Z)
    d_sphere = np.abs(np.linalg.norm(xyz - SPHERE_C, axis=1) - SPHERE_R)
    return np.minimum(d_plane, d_sphere)


def checker(xyz: np.ndarray) -> np.ndarray:
    """0/1 checkerboard of world points [N, 3] (cells of 0.5; offset so the plane is not on a cell face)."""
    return np.floor((xyz + 0.123) * 2).sum(1) % 2


def checker_red(chk: np.ndarray) -> np.ndarray:
    """Red value (RGB) of the texture for checker values."""
    return 200 - 150 * chk


def texture(K: np.ndarray, cam_from_world: np.ndarray, depth: np.ndarray, upsample: int = 2) -> np.ndarray:
    """BGR uint8 [upsample*h, upsample*w, 3] image: a world-space checkerboard (pixel-replicated,
    so an image larger than the depth map resizes back to the same two colours)."""
    h, w = depth.shape
    xyz = geometry.unproject(torch.from_numpy(depth.astype(np.float64))[None, None],
                             torch.from_numpy(K)[None])[0].numpy()
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    xw = (R.T @ (xyz - t[:, None])).T
    chk = checker(xw).reshape(h, w)
    img = np.stack([60 + 150 * chk, 100 + 0 * chk, checker_red(chk)], -1).astype(np.uint8)
    img[depth <= 0] = 0
    return np.repeat(np.repeat(img, upsample, 0), upsample, 1)


def analytic_inputs(n: int = 6, noise: dict[int, float] | None = None, seed: int = 0, spread_deg: float = 60.0,
                    neighbours: int | None = None, scale: int = 1):
    """FuseInputs of the analytic scene; every view's neighbours are all the others (or the
    ``neighbours`` nearest on either side, around a closed ring).

    noise: {view index: relative std} multiplicative Gaussian noise on that view's depth.
    """
    K, poses = ring_cameras(n, spread_deg=spread_deg, scale=scale)
    rng = np.random.default_rng(seed)
    items = []
    stems = [f"v{i:02d}" for i in range(n)]
    for i in range(n):
        d = raycast(K, poses[i], scale * H, scale * W)
        img = texture(K, poses[i], d)
        if noise and i in noise:
            d = np.where(d > 0, d * (1 + noise[i] * rng.standard_normal(d.shape)), 0).astype(np.float32)
        nbs = ([s for s in stems if s != stems[i]] if neighbours is None else
               [stems[(i + k) % n] for k in range(-neighbours, neighbours + 1) if k])
        items.append(FuseInput(stems[i], d, np.ones_like(d), DepthCamera(poses[i], K, 1.0, 0.1, 96, 10.5), img, nbs))
    return items


def write_depth_dir(items: list[FuseInput], depth_dir: Path) -> list[FuseInput]:
    """Write the inputs as a workspace depth/ folder and return file-based inputs for it."""
    out = []
    for it in items:
        write_pfm(depth_dir / f"{it.stem}.pfm", it.depth)
        write_pfm(depth_dir / f"{it.stem}.conf.pfm", it.conf)
        write_cam_txt(depth_dir / f"{it.stem}_cam.txt", it.camera)
        out.append(FuseInput.from_depth_dir(depth_dir, it.stem, it.image, it.neighbours))
    return out


DEVICE = os.environ.get("FASTMVS_TEST_DEVICE", "cpu")  # e.g. FASTMVS_TEST_DEVICE=cuda pytest ...


def test_raycast_fixture_is_exact():
    """The fixture itself: back-projected GT pixels lie on the analytic surface."""
    K, poses = ring_cameras(3)
    d = raycast(K, poses[1])
    assert (d > 0).mean() > 0.5 and (d == 0).any()
    xyz = geometry.unproject(torch.from_numpy(d.astype(np.float64))[None, None], torch.from_numpy(K)[None])[0]
    m = torch.from_numpy(d.reshape(-1) > 0)
    xw = geometry.transform(torch.linalg.inv(torch.from_numpy(poses[1]))[None], xyz[:, m][None])[0].T.numpy()
    assert surface_distance(xw).max() < 1e-5 * 10


def test_fused_gt_depth_lies_on_surface():
    items = analytic_inputs()
    cloud = fuse_views(items, FuseConfig(eta=0.12, views=3), DEVICE)
    tot = cloud.totals()
    assert tot["photometric"] == tot["with_depth"]  # confidence 1 everywhere
    # most valid pixels are seen consistently by >= 3 of the 5 other views
    assert cloud.num_points > 0.6 * tot["with_depth"], tot
    dist = surface_distance(cloud.xyz.astype(np.float64))
    pixel_footprint = 5.0 / 70.0  # ~depth / focal: one pixel on the surface
    # exact on the plane (inverse depth interpolates exactly there); on the sphere the bilinear
    # chord error (second order); a few points at occlusion edges blend two surfaces slightly
    assert np.median(dist) < 1e-4 * pixel_footprint, np.percentile(dist, [50, 99, 100])
    assert np.percentile(dist, 99) < 0.05 * pixel_footprint, np.percentile(dist, [50, 99, 100])
    assert dist.max() < 0.25 * pixel_footprint, np.percentile(dist, [50, 99, 100])
    # normals: unit, close to the analytic normal and facing the cameras
    assert np.allclose(np.linalg.norm(cloud.normals, axis=1), 1, atol=1e-4)
    on_plane = np.abs(cloud.xyz[:, 2] - PLANE_Z) < 1e-3
    on_sphere = ~on_plane
    n_true = np.where(on_plane[:, None], np.array([0, 0, 1.0]),
                      (cloud.xyz - SPHERE_C) / np.linalg.norm(cloud.xyz - SPHERE_C, axis=1, keepdims=True))
    cos = (cloud.normals * n_true).sum(1)
    assert np.median(cos[on_plane]) > 0.999 and np.median(cos[on_sphere]) > 0.99
    assert np.percentile(cos, 5) > 0.9
    # each point records its reference view and pixel: that pixel's own 3D point is within a pixel
    v, pix = cloud.view_index, cloud.pixel_index
    assert len(v) == len(pix) == cloud.num_points and np.array_equal(np.bincount(v), [s.geometric for s in cloud.stats])
    for i in range(len(items)):
        m = v == i
        d = items[i].depth.reshape(-1)[pix[m]].astype(np.float64)
        assert (d > 0).all()
        K, T = items[i].camera.K, items[i].camera.cam_from_world
        uv1 = np.stack([pix[m] % W + 0.5, pix[m] // W + 0.5, np.ones(m.sum())])
        own = (np.linalg.inv(T) @ np.vstack([np.linalg.inv(K) @ uv1 * d, np.ones(m.sum())]))[:3].T
        assert np.percentile(np.linalg.norm(own - cloud.xyz[m], axis=1), 99) < 0.5 * pixel_footprint
    # colours come from the reference image: the two checker colours only (red channel 200 or 50)
    assert set(np.unique(cloud.rgb[:, 0])) <= {50, 200} and len(np.unique(cloud.rgb[:, 0])) == 2


def test_more_tolerant_settings_never_give_fewer_points():
    items = analytic_inputs(noise={i: 0.002 for i in range(6)}, seed=1)
    by_eta = [fuse_views(items, FuseConfig(eta=e, views=3), DEVICE).num_points for e in (0.05, 0.12, 0.5, 2.0, 8.0)]
    assert all(a <= b for a, b in zip(by_eta, by_eta[1:])), by_eta
    assert by_eta[-1] > 1.5 * by_eta[0], by_eta  # the setting matters on noisy maps
    by_v = [fuse_views(items, FuseConfig(eta=0.5, views=v), DEVICE).num_points for v in (0, 1, 2, 3, 4, 5)]
    assert all(a >= b for a, b in zip(by_v, by_v[1:])), by_v
    assert by_v[0] > by_v[-1]
    # V = 0 keeps every pixel with a depth
    assert by_v[0] == sum(int((it.depth > 0).sum()) for it in items)


def test_noisy_view_is_rejected_by_geometric_filter():
    clean = fuse_views(analytic_inputs(), FuseConfig(eta=0.12, views=2), DEVICE)
    noisy = fuse_views(analytic_inputs(noise={2: 0.05}), FuseConfig(eta=0.12, views=2), DEVICE)
    c = {s.stem: s.geometric for s in clean.stats}
    n = {s.stem: s.geometric for s in noisy.stats}
    # 5 % depth noise (about 0.4-2 px of disparity here): most of that view's pixels are
    # inconsistent with its neighbours (those kept are the ones whose noise happened to be tiny)
    assert n["v02"] < 0.25 * c["v02"], (n["v02"], c["v02"])
    # the other views lose at most the pixels that needed v02 as one of their two consistent views
    for s in c:
        if s != "v02":
            assert n[s] > 0.85 * c[s], (s, n[s], c[s])
    # and what the noisy view still contributes lies near the surface (the average with neighbours)
    assert np.percentile(surface_distance(noisy.xyz.astype(np.float64)), 95) < 0.02


def test_photometric_filter_drops_low_confidence():
    items = analytic_inputs(4)
    conf = np.ones((H, W), np.float32)
    conf[:, : W // 2] = 0.1  # left half unconfident
    items[0] = replace(items[0], conf=conf)
    cloud = fuse_views(items, FuseConfig(prob=0.2, eta=0.12, views=1), DEVICE)
    st = {s.stem: s for s in cloud.stats}
    left_valid = int((items[0].depth[:, : W // 2] > 0).sum())
    assert st["v00"].photometric == st["v00"].with_depth - left_valid
    assert fuse_views(items, FuseConfig(prob=0.05, eta=0.12, views=1), DEVICE).stats[0].photometric == st["v00"].with_depth


def test_depth_normals_plane_and_edges():
    """A tilted plane: normals from the depth gradient equal the plane normal, facing the camera."""
    K = torch.tensor([[50.0, 0, 20], [0, 50.0, 15], [0, 0, 1]])[None]
    n_true = torch.tensor([0.3, -0.2, -1.0])
    n_true = n_true / n_true.norm()
    rays = torch.linalg.inv(K[0]) @ geometry.pixel_grid(30, 40)
    depth = (-4.0 / (n_true @ rays)).reshape(30, 40)  # plane n.x = -4 (in front: n.x<0 side faces camera)
    depth[10:14, 10:14] = 0  # a hole
    xyz = geometry.unproject(depth[None, None], K)[0].reshape(3, 30, 40)
    n = depth_normals(xyz, depth)
    good = depth > 0
    cos = (n.permute(1, 2, 0)[good] @ n_true)
    assert cos.min() > 0.9999


def test_ply_written_binary_with_all_properties(tmp_path):
    import open3d as o3d

    items = analytic_inputs(4)
    cloud = fuse_views(items, FuseConfig(views=2), DEVICE)
    path = write_ply(tmp_path / "fused.ply", cloud)
    fmt, count, props = ply_header(path)
    assert fmt.startswith("binary") and count == cloud.num_points
    assert [p for p in props if p in PLY_PROPERTIES] == list(PLY_PROPERTIES)
    back = o3d.t.io.read_point_cloud(str(path))
    assert np.allclose(back.point.positions.numpy(), cloud.xyz, atol=1e-5)
    assert np.array_equal(back.point.colors.numpy(), cloud.rgb)
    assert not [p for p in tmp_path.iterdir() if p.name != "fused.ply"]  # no temporary left


def test_files_roundtrip_and_missing_or_corrupt_file_errors(tmp_path):
    items = analytic_inputs(4)
    files = write_depth_dir(items, tmp_path / "depth")
    a = fuse_views(items, FuseConfig(views=2), DEVICE)
    b = fuse_views(files, FuseConfig(views=2), DEVICE)
    assert a.num_points == b.num_points and np.allclose(a.xyz, b.xyz, atol=1e-6)
    (tmp_path / "depth" / "v02.pfm").write_bytes(b"PF\n80 64\n-1\n garbage")
    with pytest.raises(DepthFileError, match=r"v02\.pfm.*rerun `fastmvs depth`"):
        fuse_views(files, FuseConfig(views=2), DEVICE)
    (tmp_path / "depth" / "v02.pfm").unlink()
    with pytest.raises(DepthFileError, match=r"v02\.pfm.*missing"):
        fuse_views(files, FuseConfig(views=2), DEVICE)
    write_pfm(tmp_path / "depth" / "v02.pfm", items[2].depth)
    (tmp_path / "depth" / "v01_cam.txt").write_text("extrinsic\n1 0 0\n")
    with pytest.raises(DepthFileError, match=r"v01_cam\.txt"):
        fuse_views(files, FuseConfig(views=2), DEVICE)


def test_bad_settings_refused():
    items = analytic_inputs(3)
    for cfg in (FuseConfig(eta=0), FuseConfig(prob=1.5), FuseConfig(views=-1), FuseConfig(check_views=0)):
        with pytest.raises(FusionError):
            fuse_views(items, cfg, DEVICE)


def test_bounded_cache_gives_same_cloud():
    items = analytic_inputs(6)
    for it in items:  # only the next two views as neighbours, so a small cache must evict
        i = int(it.stem[1:])
        it.neighbours = [f"v{(i + k) % 6:02d}" for k in (1, 2)]
    big = fuse_views(items, FuseConfig(views=1, cache_maps=16), DEVICE)
    small = fuse_views(items, FuseConfig(views=1, cache_maps=1), DEVICE)
    assert big.num_points == small.num_points and np.array_equal(big.xyz, small.xyz)
    assert big.map_loads == 6  # each map read once
    assert 6 < small.map_loads <= 6 * 3  # the cache (raised to neighbours + 1 = 3) had to evict
    assert small.peak_maps == 3


def test_memory_does_not_grow_with_views():
    """Twice the views, same neighbours per view: the same number of maps in memory at once."""
    peaks = []
    for n in (6, 12):
        items = analytic_inputs(n)
        for it in items:
            i = int(it.stem[1:])
            it.neighbours = [f"v{(i + k) % n:02d}" for k in (1, 2, 3)]
        cloud = fuse_views(items, FuseConfig(views=2, cache_maps=4), DEVICE)
        assert cloud.map_loads >= n
        peaks.append(cloud.peak_maps)
    assert peaks == [4, 4]


def test_cache_friendly_order():
    from fastmvs_cli.fusion import cache_friendly_order

    nbs = {"a": ["d", "b"], "b": ["a", "c"], "c": ["b"], "d": ["a", "e"], "e": ["d"], "f": []}
    order = cache_friendly_order(list("abcdef"), nbs)
    assert sorted(order) == list("abcdef") and order[:3] == ["a", "d", "e"]
    assert order == ["a", "d", "e", "b", "c", "f"]


# --------------------------------------------------------------------------------------------
# the same analytic scene as a real COLMAP project (network size = image size, depth maps at half)

IMG_H, IMG_W = 128, 192  # multiples of 64: the scene loader keeps this size


def analytic_project(root: Path, n: int = 6, n_points: int = 500):
    """COLMAP project of the analytic scene + its workspace depth/ folder (GT maps at half size).

    Returns (scene, workspace)."""
    from colmap_builder import CameraSpec, ImageSpec, write_project

    from fastmvs_cli.scene import load_scene

    K_img = np.array([[140.0, 0, IMG_W / 2], [0, 140.0, IMG_H / 2], [0, 0, 1]])
    _, poses = ring_cameras(n)
    names = [f"img/v{i:02d}.png" for i in range(n)]  # a subfolder: stems become img__v00
    # sparse points: surface points seen unoccluded by the first camera, on a coarse grid
    d0 = raycast(K_img, poses[0], IMG_H, IMG_W)
    xyz = geometry.unproject(torch.from_numpy(d0.astype(np.float64))[None, None], torch.from_numpy(K_img)[None])[0]
    pick = np.flatnonzero(d0.reshape(-1) > 0)
    pick = np.random.default_rng(0).choice(pick, size=min(n_points, pick.size), replace=False)
    xw = geometry.transform(torch.linalg.inv(torch.from_numpy(poses[0]))[None], xyz[:, pick][None])[0].T.numpy()
    cams = [CameraSpec("PINHOLE", IMG_W, IMG_H, [140.0, 140.0, IMG_W / 2, IMG_H / 2])]
    write_project(root, cams, [ImageSpec(names[i], 0, poses[i]) for i in range(n)], xw, write_images=False)
    for i in range(n):
        img_path = root / "images" / names[i]
        img_path.parent.mkdir(parents=True, exist_ok=True)
        import cv2

        cv2.imwrite(str(img_path), texture(K_img, poses[i], raycast(K_img, poses[i], IMG_H, IMG_W), 1))
    scene = load_scene(root)
    ws = Path(scene.workspace)
    for v in scene.views:
        assert (v.camera.width, v.camera.height) == (IMG_W, IMG_H)
        K_d = geometry.scale_intrinsics(v.camera.K, 0.5)
        d = raycast(K_d, v.cam_from_world, IMG_H // 2, IMG_W // 2)
        from fastmvs_cli.depth_io import stem_of

        stem = stem_of(v.name)
        write_pfm(ws / "depth" / f"{stem}.pfm", d)
        write_pfm(ws / "depth" / f"{stem}.conf.pfm", np.ones_like(d))
        write_cam_txt(ws / "depth" / f"{stem}_cam.txt", DepthCamera(v.cam_from_world, K_d, 1.0, 0.1, 96, 10.5))
    return scene, ws


def test_run_fuse_on_project_writes_ply_and_counts(tmp_path):
    import open3d as o3d

    from fastmvs_cli.fusion import run_fuse

    scene, ws = analytic_project(tmp_path / "proj")
    res = run_fuse(scene, FuseConfig(views=2), device=DEVICE)
    assert res.path == ws / "fused.ply" and res.json_path.is_file()
    assert [s.neighbours for s in res.cloud_stats] == [4] * 6  # ViewConfig.num_src sources each
    cloud = o3d.t.io.read_point_cloud(str(res.path))
    xyz = cloud.point.positions.numpy().astype(np.float64)
    assert xyz.shape[0] == res.totals["geometric"] > 0.5 * res.totals["with_depth"]
    assert np.percentile(surface_distance(xyz), 99) < 0.05 * 5.0 / 70.0
    # colours: the checkerboard's colour at each point (a blend of both on its edges: 2x resize)
    red = cloud.point.colors.numpy()[:, 0].astype(float)
    near = np.linalg.norm(xyz, axis=1) < 3  # far away on the grazing plane, cells are below one pixel
    err = np.abs(red - checker_red(checker(xyz)))[near]
    assert (err <= 75).mean() > 0.97 and (err == 0).mean() > 0.5, np.histogram(err, [0, 1, 38, 76, 113, 151])
    # --check-views: more neighbours checked -> never fewer points at the same V
    more = run_fuse(scene, FuseConfig(views=2, check_views=5), device=DEVICE)
    assert [s.neighbours for s in more.cloud_stats] == [5] * 6
    assert more.totals["geometric"] >= res.totals["geometric"]


def test_cli_fuse_and_missing_file_error(tmp_path, monkeypatch, capsys):
    import json
    import sys
    from types import SimpleNamespace

    from fastmvs_cli.cli import main

    scene, ws = analytic_project(tmp_path / "proj")
    monkeypatch.chdir(tmp_path / "proj")  # PROJECT defaults to the current folder

    def run(*args):
        """The console script in-process: exit code, stdout, stderr."""
        monkeypatch.setattr(sys, "argv", ["fastmvs", *args])
        try:
            main()
            code = 0
        except SystemExit as exc:
            code = exc.code
        out = capsys.readouterr()
        return SimpleNamespace(returncode=code, stdout=out.out, stderr=out.err)

    r = run("fuse", "--eta", "0.12", "--views", "2", "--device", "cpu", "--per-view")
    assert r.returncode == 0, r.stderr
    assert "photometric" in r.stdout and "geometric" in r.stdout and "fused.ply" in r.stdout
    assert all(f"img__v{i:02d}" in r.stdout for i in range(6))  # the per-view table
    info = json.loads((ws / "fused.json").read_text())
    assert info["config"]["views"] == 2 and info["points"] == info["totals"]["geometric"] > 0
    r = run("export", "--device", "cpu", "--to", str(tmp_path / "dense"))
    assert r.returncode == 0, r.stderr
    assert len(list((tmp_path / "dense" / "stereo" / "depth_maps" / "img").glob("*.geometric.bin"))) == 6
    # a missing confidence map: one clear line, exit 2, and the old PLY is left as it was
    before = (ws / "fused.ply").read_bytes()
    (ws / "depth" / "img__v03.conf.pfm").unlink()
    r = run("fuse", "--views", "3", "--device", "cpu")
    assert r.returncode == 2
    assert "img__v03.conf.pfm" in r.stderr and "fastmvs depth" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert (ws / "fused.ply").read_bytes() == before
    assert not [p.name for p in ws.iterdir() if p.name.startswith(".fused")]
    # no PLY at all when there was none: nothing half-written
    (ws / "fused.ply").unlink()
    r = run("fuse", "--device", "cpu")
    assert r.returncode == 2 and not (ws / "fused.ply").exists()


def test_export_is_fused_by_pycolmap_near_our_cloud(tmp_path):
    import open3d as o3d
    import pycolmap

    from fastmvs_cli.export import EXPORT_MARKER, INPUT_TYPE, run_export
    from fastmvs_cli.fusion import run_fuse

    scene, ws = analytic_project(tmp_path / "proj")
    ours = run_fuse(scene, FuseConfig(views=2), device=DEVICE)
    out = run_export(scene, FuseConfig(), device=DEVICE)
    assert (out / EXPORT_MARKER).is_file() and out == ws / "colmap"
    name = scene.views[0].name
    dm = pycolmap.DepthMap()
    dm.read(str(out / "stereo" / "depth_maps" / f"{name}.geometric.bin"))
    from fastmvs_cli.depth_io import read_pfm, stem_of

    assert np.array_equal(dm.to_array(), read_pfm(ws / "depth" / f"{stem_of(name)}.pfm"))
    rec = pycolmap.Reconstruction(str(out / "sparse"))
    assert rec.num_reg_images() == 6 and rec.num_points3D() > 100
    cam = rec.cameras[rec.find_image_with_name(name).camera_id]
    assert (cam.width, cam.height) == (IMG_W // 2, IMG_H // 2)
    assert np.allclose(cam.params, [70, 70, IMG_W / 4 - 0.5, IMG_H / 4 - 0.5])  # COLMAP MVS pixel centres
    fused = pycolmap.stereo_fusion(str(out / "fused.ply"), str(out), workspace_format="COLMAP", input_type=INPUT_TYPE,
                                   options=pycolmap.StereoFusionOptions(min_num_pixels=3), output_type="PLY")
    xyz = np.array([p.xyz for p in fused.points3D.values()]).reshape(-1, 3)
    assert xyz.shape[0] > 100
    footprint = 5.0 / 70.0
    d_surf = surface_distance(xyz)
    assert np.median(d_surf) < 0.01 * footprint and np.percentile(d_surf, 90) < 0.1 * footprint
    ours_pc = o3d.io.read_point_cloud(str(ours.path))
    theirs = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    d_ours = np.asarray(theirs.compute_point_cloud_distance(ours_pc))
    assert np.percentile(d_ours, 90) < 0.5 * footprint, np.percentile(d_ours, [50, 90])
    # exporting again replaces the earlier export; a foreign folder is refused
    assert run_export(scene, FuseConfig(), device=DEVICE) == out
    (tmp_path / "foreign").mkdir()
    with pytest.raises(FusionError, match="not an earlier fastmvs export"):
        run_export(scene, FuseConfig(), out_dir=tmp_path / "foreign", device=DEVICE)


# --------------------------------------------------------------------------------------------
# the shared synthetic scene (conftest.synthetic_scene): GT depth maps ray-cast from its mesh


def mesh_depth_workspace(synthetic_scene, ws: Path):
    """load_scene of the synthetic project with workspace ``ws`` whose depth/ holds exact depth
    maps at half the network size, ray-cast from gt/mesh.ply. -> (scene, RaycastingScene, footprint)."""
    import open3d as o3d

    from fastmvs_cli.depth_io import stem_of
    from fastmvs_cli.scene import load_scene
    from fastmvs_cli.synthetic.render import pixel_rays

    scene = load_scene(synthetic_scene.path, workspace=ws)
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.t.io.read_triangle_mesh(str(synthetic_scene.mesh_path)))
    footprints = []
    for v in scene.views:
        w, h = v.camera.width // 2, v.camera.height // 2
        K = geometry.scale_intrinsics(v.camera.K, w / v.camera.width, h / v.camera.height)
        centre, dirs = pixel_rays(K, v.cam_from_world, (h, w))  # camera-frame z = 1: t_hit = depth
        rays = np.concatenate([np.broadcast_to(centre, dirs.shape), dirs], 1).astype(np.float32)
        t_hit = rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(h, w)
        d = np.where(np.isfinite(t_hit), t_hit, 0).astype(np.float32)
        stem = stem_of(v.name)
        write_pfm(ws / "depth" / f"{stem}.pfm", d)
        write_pfm(ws / "depth" / f"{stem}.conf.pfm", np.ones_like(d))
        write_cam_txt(ws / "depth" / f"{stem}_cam.txt", DepthCamera(v.cam_from_world, K, 1.0, 1.0, 96, 96.0))
        footprints.append(np.median(d[d > 0]) / K[0, 0])
    return scene, rc, float(np.median(footprints))


def test_fused_gt_depth_on_synthetic_mesh(synthetic_scene, tmp_path):
    import open3d as o3d

    from fastmvs_cli.fusion import run_fuse

    scene, rc, footprint = mesh_depth_workspace(synthetic_scene, tmp_path / "ws")
    gt = o3d.io.read_point_cloud(str(synthetic_scene.points_path))
    complete = {}
    # the paper's rule (eta 0.12 px, V 3 absolute) and the default rule (1 % depth agreement, V 2
    # among the neighbours that see the point): both on the mesh; the default blends a little more
    # at depth edges (the mean with neighbours agreeing within 1 %), and is more complete
    for name, cfg, p99, top in (("paper", FuseConfig(eta=0.12, views=3), 0.05, 0.25), ("default", FuseConfig(), 0.25, 1.5)):
        res = run_fuse(scene, cfg, device=DEVICE)
        ours = o3d.t.io.read_point_cloud(str(res.path))
        dist = rc.compute_distance(ours.point.positions).numpy() / footprint  # to the GT mesh, in pixels
        assert np.median(dist) < 0.01 and np.percentile(dist, 99) < p99 and dist.max() < top, (name, np.percentile(dist, [50, 99, 100]))
        # completeness: most of the GT cloud has a fused point within one pixel footprint
        comp = np.asarray(gt.compute_point_cloud_distance(ours.to_legacy())) / footprint
        complete[name] = (comp < 1).mean()
    assert complete["paper"] > 0.5 and complete["default"] > complete["paper"], complete


def two_cameras(baseline: float = 1.0, f: float = 70.0):
    """Reference at the origin looking along +z, neighbour translated by ``baseline`` along x, same orientation."""
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]])
    T_nb = np.eye(4)
    T_nb[0, 3] = -baseline  # cam_from_world: centre at (baseline, 0, 0)
    return K, np.eye(4), T_nb


def test_paper_rule_and_default_rule_by_hand():
    """A fronto-parallel plane at depth 10 in the reference and 10.5 in the neighbour (f = 70 px,
    baseline 1): the paper's discrepancy is f b |1/10 - 1/10.5| = 0.3333 px, ours |10.5 - 10| / 10 = 5 %."""
    K, T_ref, T_nb = two_cameras()
    ref = FuseInput("ref", np.full((H, W), 10.0, np.float32), None, DepthCamera(T_ref, K, 1, 1, 8, 8), None, ["nb"])
    nb = FuseInput("nb", np.full((H, W), 10.5, np.float32), None, DepthCamera(T_nb, K, 1, 1, 8, 8), None, ["ref"])
    disc = 70.0 * (1 / 10 - 1 / 10.5)
    assert abs(disc - 1 / 3) < 1e-9
    # a reference pixel is checked where its projection has four valid taps in the neighbour:
    # u' = u - f b / 10 = u - 7, so the columns u >= 7.5 land where all four taps are valid
    inside = H * (W - 7)

    def kept(cfg):
        return fuse_views([ref, nb], cfg, DEVICE, refs=["ref"]).stats[0].geometric

    assert kept(FuseConfig(eta=disc * 1.01, views=1)) == inside
    assert kept(FuseConfig(eta=disc * 0.99, views=1)) == 0
    with pytest.raises(FusionError, match="--views 2 needs 2 neighbours"):  # absolute V: one neighbour only
        kept(FuseConfig(eta=disc * 1.01, views=2))
    assert kept(FuseConfig(rel_depth=0.051)) == inside  # V = 2 among the neighbours that see it: here 1
    assert kept(FuseConfig(rel_depth=0.049)) == 0
    # the point is the mean of the reference point and the neighbour's, on the neighbour's ray
    cloud = fuse_views([ref, nb], FuseConfig(rel_depth=0.051), DEVICE, refs=["ref"])
    i = int(np.flatnonzero(cloud.pixel_index == (H // 2) * W + W // 2)[0])
    x = np.array([0.5, 0.5, 70.0]) / 70.0 * 10  # pixel centre (W/2 + 0.5, H/2 + 0.5), depth 10
    c = np.array([1.0, 0, 0])
    x_nb = c + 1.05 * (x - c)  # neighbour depth 10.5 along its ray through x
    assert np.allclose(cloud.xyz[i], (x + x_nb) / 2, atol=1e-5), (cloud.xyz[i], (x + x_nb) / 2)


def test_wide_baseline_pair_and_sparse_ring_fuse_densely():
    """Exact depth with 0.3 % noise at 256x320 (focal 280): once the baseline is wide the paper's
    rule demands a finer agreement than that (0.12 px is 0.3 % of depth for the pair, less on the
    ring), the default rule (1 % at any baseline) keeps most pixels."""
    def fused(items, cfg):
        cloud = fuse_views(items, cfg, DEVICE)
        return cloud, cloud.num_points / sum(int((it.depth > 0).sum()) for it in items)

    # a pair 40 degrees apart, each the other's only neighbour
    pair = analytic_inputs(n=2, noise={0: 0.003, 1: 0.003}, seed=3, spread_deg=40.0, scale=4)
    dflt, share = fused(pair, FuseConfig())
    _, paper_share = fused(pair, FuseConfig(eta=0.12, views=1))
    assert share > 0.6 and paper_share < 0.6 * share, (share, paper_share)
    assert np.percentile(surface_distance(dflt.xyz.astype(np.float64)), 95) < 0.02
    # a full ring of 8 cameras, 45 degrees apart, each checked against two neighbours on either side
    ring = analytic_inputs(n=8, noise={i: 0.003 for i in range(8)}, seed=4, spread_deg=315.0, neighbours=2, scale=4)
    dflt, share = fused(ring, FuseConfig())
    _, paper_share = fused(ring, FuseConfig(eta=0.12, views=3))
    assert share > 0.6 and paper_share < 0.2 * share, (share, paper_share)
    assert np.percentile(surface_distance(dflt.xyz.astype(np.float64)), 95) < 0.02


@need(DTU)
def test_view_colour_reduced_jpeg_matches_network_image(tmp_path):
    """DTU's JPEGs are decoded at 1/4 size for 640x480 depth maps; colours equal the network image
    resized to the depth-map size (what a plain implementation would do) within JPEG/filter noise."""
    import cv2

    from fastmvs_cli.fusion import ViewColour
    from fastmvs_cli.scene import load_scene
    scene = load_scene(DTU, workspace=tmp_path / "ws")
    for v in scene.views[:3]:
        h, w = v.camera.height // 2, v.camera.width // 2
        ours = ViewColour(v)(h, w).astype(np.float64)
        plain = cv2.resize(scene.load_image(v), (w, h), interpolation=cv2.INTER_AREA).astype(np.float64)
        assert ours.shape == plain.shape == (h, w, 3)
        diff = np.abs(ours - plain)
        assert diff.mean() < 1.5 and np.percentile(diff, 99) < 10, (diff.mean(), np.percentile(diff, 99))
        # a one-pixel misalignment would be far larger on DTU's textures
        shifted = np.abs(ours[:, 1:] - plain[:, :-1]).mean()
        assert shifted > 3 * diff.mean(), (shifted, diff.mean())


def test_depth_maps_of_another_network_size_are_refused(tmp_path):
    from fastmvs_cli.config import SceneConfig
    from fastmvs_cli.fusion import run_fuse
    from fastmvs_cli.scene import load_scene

    _, ws = analytic_project(tmp_path / "proj")
    # a centre-cropped 128x64 network image instead of 192x128 (the padded default keeps the whole
    # frame, so only the crop moves the principal point against the depth maps' camera)
    other = load_scene(tmp_path / "proj", config=SceneConfig(max_size=128, pad="crop"))
    with pytest.raises(FusionError, match=r"_cam\.txt: this depth map was made for another network size.*--max-size"):
        run_fuse(other, FuseConfig(views=2), device=DEVICE)
    assert not (ws / "fused.ply").exists()


def test_fuse_uses_the_views_that_have_depth_maps(tmp_path):
    from fastmvs_cli.fusion import run_fuse

    scene, ws = analytic_project(tmp_path / "proj")
    full = run_fuse(scene, FuseConfig(views=2), device=DEVICE)
    for p in (ws / "depth").glob("img__v05*"):  # one view never ran `fastmvs depth`
        p.unlink()
    part = run_fuse(scene, FuseConfig(views=2), device=DEVICE)
    assert len(part.cloud_stats) == len(full.cloud_stats) - 1
    assert 0 < part.totals["geometric"] < full.totals["geometric"]


def test_a_cloud_under_one_percent_of_the_survivors_warns_naming_filter_and_views(caplog):
    import logging

    from fastmvs_cli.fusion import warn_if_sparse

    items = analytic_inputs(noise={i: 0.01 for i in range(6)}, seed=5)
    tight = FuseConfig(eta=0.001, views=3)
    cloud = fuse_views(items, tight, DEVICE)
    assert cloud.num_points < 0.01 * cloud.totals()["photometric"]
    with caplog.at_level(logging.WARNING, logger="fastmvs"):
        warn_if_sparse(cloud.stats, tight)
    assert "--eta 0.001, --views 3" in caplog.text and "v0" in caplog.text and "neighbours" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="fastmvs"):
        warn_if_sparse(fuse_views(items, FuseConfig(), DEVICE).stats, FuseConfig())  # the default keeps most: silent
    assert caplog.text == ""


@pytest.mark.parametrize("config", [FuseConfig(), FuseConfig(eta=0.5, views=2)], ids=["default", "paper"])
def test_c_kernel_fuses_as_the_torch_code(config, monkeypatch):
    """The CPU kernel (network/kernels.c: fuse_reference) and the torch code give the same points,
    normals and colours, in the same order, on noisy maps where both filters reject pixels."""
    from fastmvs_cli.fusion import filters
    from fastmvs_cli.network import kernels

    if kernels.library() is None:
        pytest.skip("no C compiler here: the fused kernels are not built (the torch code is used)")
    items = analytic_inputs(noise={i: 0.004 for i in range(6)}, seed=3, neighbours=2)
    fast = fuse_views(items, config, "cpu")
    two = fuse_views(items, replace(config, cpu_threads=2), "cpu")  # rows shared by two threads
    assert two.vertices.tobytes() == fast.vertices.tobytes() and (two.pixel_index == fast.pixel_index).all()
    monkeypatch.setattr(filters, "_use_kernel", lambda device: False)
    ref = fuse_views(items, config, "cpu")
    assert 0.2 * ref.totals()["photometric"] < ref.num_points < 0.98 * ref.totals()["photometric"]
    ka = fast.view_index.astype(np.int64) << 32 | fast.pixel_index
    kb = ref.view_index.astype(np.int64) << 32 | ref.pixel_index
    common, ia, ib = np.intersect1d(ka, kb, return_indices=True)
    assert len(ka) - len(common) + len(kb) - len(common) <= 1e-4 * len(kb)  # tests decided by rounding
    assert np.abs(fast.xyz[ia] - ref.xyz[ib]).max() < 1e-4
    assert np.abs(fast.normals[ia] - ref.normals[ib]).max() < 1e-4
    assert (fast.rgb[ia] == ref.rgb[ib]).all()
    assert (np.diff(ia) > 0).all()  # the same order


def test_short_neighbour_warning_is_said_once(caplog):
    """reconstruct checks its plans' sources before the depth stage and fusion its inputs after:
    the same views short of --views are named once."""
    from fastmvs_cli.fusion import check_neighbour_counts

    cfg = FuseConfig(eta=0.12, views=3)
    with caplog.at_level("WARNING", logger="fastmvs"):
        check_neighbour_counts(cfg, {"a.jpg": ["b", "c", "d"], "q7.jpg": ["a"]}, "sources (--num-src)")
        check_neighbour_counts(cfg, {"a": ["b", "c", "d"], "q7": ["a"]})
    assert sum("fewer than 3" in r.getMessage() for r in caplog.records) == 1
