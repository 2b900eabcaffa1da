"""The whole frame gets depth (issue 16.4): the network input is padded to a multiple of 64 and the
maps cropped back, so every pixel of the resized image has depth, at odd image sizes and with
views turned upright; the written camera, fusion and its colours agree with that size.

Scenes: exact synthetic projects (fastmvs_cli.synthetic.make_scene) of 333x250 and 250x333 (the
latter with its cameras on their side on a wide ring, so the views are turned a quarter before the network)
at --max-size 201: resized 201x151 / 151x201 (both sides odd), depth maps 101x76 / 76x101.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from fastmvs_cli import depth_io
from fastmvs_cli.config import FuseConfig, SceneConfig, ViewConfig
from fastmvs_cli.eval.metrics import sample_depth
from fastmvs_cli.scene import load_scene
from fastmvs_cli.synthetic import make_scene

MAX_SIZE = 201
SCENES = {"landscape": dict(size=(333, 250), roll_deg=0.0),
          "portrait": dict(size=(250, 333), roll_deg=90.0, view_step_deg=30.0)}  # a 210-degree ring: up is known
VIEWS = ViewConfig(num_depth=48, num_src=3)

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module", params=sorted(SCENES))
def odd(request, tmp_path_factory):
    """(synthetic scene, loaded Scene at --max-size 201, workspace) of one odd-sized project."""
    root = tmp_path_factory.mktemp(f"odd_{request.param}")
    syn = make_scene(root / "project", kind="object", num_views=8, seed=3, texture_size=256,
                     **SCENES[request.param])
    ws = root / "ws"
    return request.param, syn, load_scene(syn.path, workspace=ws, config=SceneConfig(max_size=MAX_SIZE)), ws


def resized_size(view) -> tuple[int, int]:
    W0, H0 = view.image_camera.size
    return round(W0 * view.scale[0]), round(H0 * view.scale[1])


def pixel_centres_in_original(view, shape) -> np.ndarray:
    """Where the depth map's pixel centres fall in the original image, by the convention alone
    (not by the written camera): depth (j + 0.5) -> resized 2 (j + 0.5) -> original / s. -> [h, w, 2]."""
    h, w = shape
    u, v = np.meshgrid(2 * (np.arange(w) + 0.5) / view.scale[0], 2 * (np.arange(h) + 0.5) / view.scale[1])
    return np.stack([u, v], -1)


def exact_maps(syn, view) -> np.ndarray:
    """The GT depth sampled at a view's depth-map pixel centres (0 where the GT has no surface or an edge)."""
    W1, H1 = resized_size(view)
    shape = (-(-H1 // 2), -(-W1 // 2))
    gt = depth_io.read_pfm(syn.depth_path(view.name))
    return sample_depth(gt, pixel_centres_in_original(view, shape), 0.05, nearest_fallback=False).astype(np.float32)


@pytest.fixture(scope="module")
def network_run(odd):
    """Our default weights on two views of the scene (the first one turned for the portrait scene)."""
    from fastmvs_cli.depth import FeatureCache, run_depth
    from fastmvs_cli.views import plan_view
    from fastmvs_cli.estimator import load_estimator

    name, syn, scene, ws = odd
    model = load_estimator(None, "cpu", "float32")
    cache = FeatureCache(model, scene)
    plans = [plan_view(scene, scene.views[k], VIEWS) for k in (2, 5)]
    for p in plans:
        run_depth(scene, p, model, ws, cache=cache)
    return plans


def test_scene_keeps_every_resized_pixel(odd):
    name, syn, scene, ws = odd
    for v in scene.views:
        W1, H1 = resized_size(v)
        assert (W1, H1) == ((201, 151) if name == "landscape" else (151, 201))
        assert v.camera.size == (W1 + 1, H1 + 1) and v.crop == (0, 0)  # even sides: one filled column and row
        img = scene.load_image(v)
        assert img.shape == (H1 + 1, W1 + 1, 3)
        ref = cv2.resize(cv2.imread(str(v.path)), (W1, H1), interpolation=cv2.INTER_LINEAR)
        assert np.array_equal(img[:H1, :W1], ref) and np.array_equal(img[H1, :W1], ref[-1])  # edge replicated


def test_depth_map_covers_the_resized_image(odd, network_run):
    name, syn, scene, ws = odd
    if name == "portrait":
        assert network_run[0].quarters % 2 == 1, "the portrait scene's cameras lie on their side: views turned"
    for p in network_run:
        paths = {k: ws / "depth" / f"{depth_io.stem_of(p.ref.name)}{s}" for k, s in
                 (("depth", ".pfm"), ("conf", ".conf.pfm"), ("cam", "_cam.txt"), ("made", ".made_with.json"))}
        d, c = depth_io.read_pfm(paths["depth"]), depth_io.read_pfm(paths["conf"])
        W1, H1 = resized_size(p.ref)
        assert d.shape == c.shape == ((H1 + 1) // 2, (W1 + 1) // 2)  # ceil(H1 / 2) x ceil(W1 / 2)
        assert np.isfinite(d).all() and (d > 0).all(), "every pixel, border ones included, has depth"
        cam = depth_io.read_cam_txt(paths["cam"])
        np.testing.assert_allclose(cam.K, np.diag([0.5, 0.5, 1]) @ p.ref.camera.K, rtol=1e-9, atol=1e-9)  # 10 digits
        import json

        made = json.loads(paths["made"].read_text())
        assert made["size"] == list(p.ref.camera.size) and made["pad"] == "edge"


def test_written_camera_puts_exact_depth_on_the_surface(odd, network_run):
    """Back-projecting the GT depth sampled at the depth map's pixel centres with the written
    camera lands on the GT mesh, and the written camera's rays are the original camera's rays."""
    from fastmvs_cli.eval.cloud import mesh_distances, read_mesh

    name, syn, scene, ws = odd
    verts, tris = read_mesh(syn.mesh_path)
    for p in network_run:
        v = p.ref
        stem = depth_io.stem_of(v.name)
        cam = depth_io.read_cam_txt(ws / "depth" / f"{stem}_cam.txt")
        shape = depth_io.read_pfm(ws / "depth" / f"{stem}.pfm").shape
        uv0 = pixel_centres_in_original(v, shape)
        K0 = syn.K[syn.names.index(v.name)]
        h, w = shape
        grid = np.stack([*np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5), np.ones((h, w))], -1)  # [h, w, 3]
        rays = grid @ np.linalg.inv(cam.K).T  # z = 1
        proj = rays @ K0.T
        assert np.abs(proj[..., :2] / proj[..., 2:] - uv0).max() < 1e-4  # original pixels (cam file: 10 digits)
        gt = exact_maps(syn, v)
        ok = gt > 0
        assert ok.mean() > 0.5
        xyz_cam = rays[ok] * gt[ok][:, None]
        T = cam.cam_from_world
        xyz = (xyz_cam - T[:3, 3]) @ T[:3, :3]
        dist = mesh_distances(xyz, verts, tris)
        scale = float(np.median(gt[ok]))
        assert np.median(dist) < 1e-4 * scale and np.percentile(dist, 99) < 2e-3 * scale, np.percentile(dist, [50, 99])
        # the border columns and rows too (what the crop used to drop)
        border = np.zeros_like(ok)
        border[:, :4] = border[:, -4:] = border[:4] = border[-4:] = True
        bd = mesh_distances(((rays[ok & border] * gt[ok & border][:, None]) - T[:3, 3]) @ T[:3, :3], verts, tris)
        assert np.median(bd) < 1e-4 * scale


def test_network_depth_at_the_border_is_sane(odd, network_run):
    """Our default weights at this tiny size: the outer 4 pixels of the depth map (what the crop
    used to drop, and then some) have sane depth (bench/bench_pad.py measures it properly)."""
    name, syn, scene, ws = odd
    for p in network_run:
        d = depth_io.read_pfm(ws / "depth" / f"{depth_io.stem_of(p.ref.name)}.pfm").astype(np.float64)
        gt = exact_maps(syn, p.ref).astype(np.float64)
        border = np.zeros(d.shape, bool)
        border[:, :4] = border[:, -4:] = border[:4] = border[-4:] = True
        rel = np.abs(d - gt) / np.where(gt > 0, gt, 1)
        b, i = rel[(gt > 0) & border], rel[(gt > 0) & ~border]
        assert b.size > 100
        # tiny maps (76 x 101) and wide baselines: loose bounds that only garbage would break
        assert np.median(b) < 0.15 and (b < 0.1).mean() > 0.4, (np.median(b), (b < 0.1).mean())
        assert np.median(b) < 4 * np.median(i) + 0.02, (np.median(b), np.median(i))


def exact_workspace(syn, ws: Path):
    """A workspace of exact depth maps (GT at the depth-map pixel centres) with the depth stage's
    cameras (depth.depth_camera), every view at --max-size 201. -> (scene, ws)."""
    from fastmvs_cli.depth import depth_camera
    from fastmvs_cli.views import plan_view

    scene = load_scene(syn.path, workspace=ws, config=SceneConfig(max_size=MAX_SIZE))
    for v in scene.views:
        d = exact_maps(syn, v)
        stem = depth_io.stem_of(v.name)
        depth_io.write_pfm(ws / "depth" / f"{stem}.pfm", d)
        depth_io.write_pfm(ws / "depth" / f"{stem}.conf.pfm", np.ones_like(d))
        depth_io.write_cam_txt(ws / "depth" / f"{stem}_cam.txt", depth_camera(plan_view(scene, v, VIEWS), d.shape))
    return scene, ws


def test_export_at_odd_size_puts_keypoints_where_points_project(odd, tmp_path):
    """The COLMAP workspace of odd-sized depth maps: images and cameras at the depth maps' size,
    the sparse observations where the points project with those cameras."""
    import pycolmap

    from fastmvs_cli.export import run_export

    name, syn, _, _ = odd
    scene, ws = exact_workspace(syn, tmp_path / "ws")
    out = run_export(scene, FuseConfig(), ws, view_config=VIEWS, device="cpu")
    rec = pycolmap.Reconstruction(str(out / "sparse"))
    assert rec.num_points3D() > 100
    worst = 0.0
    for img in rec.images.values():
        cam = rec.cameras[img.camera_id]
        W1, H1 = resized_size(scene.view(img.name))
        assert (cam.width, cam.height) == ((W1 + 1) // 2, (H1 + 1) // 2)
        assert cv2.imread(str(out / "images" / img.name)).shape[:2] == (cam.height, cam.width)
        for p in img.points2D:
            if p.has_point3D():
                xyz = rec.points3D[p.point3D_id].xyz
                uv = cam.img_from_cam(img.cam_from_world() * xyz)
                worst = max(worst, float(np.abs(np.asarray(uv) - np.asarray(p.xy)).max()))
    assert worst < 1e-3, worst


def test_fused_exact_depth_at_odd_size_recovers_surface_and_colour(odd, tmp_path):
    """Exact depth maps written at the odd size with the depth stage's camera: fused points lie on
    the mesh, and each point's colour is the original image's colour where it projects."""
    from fastmvs_cli.eval.cloud import mesh_distances, read_mesh
    from fastmvs_cli.fusion import fuse_views, neighbour_stems, run_fuse, scene_inputs

    name, syn, scene0, _ = odd
    scene, ws = exact_workspace(syn, tmp_path / "ws")
    res = run_fuse(scene, FuseConfig(), ws, device="cpu", view_config=VIEWS)  # the camera check passes
    assert res.totals["geometric"] > 0.3 * res.totals["with_depth"], res.totals
    items = scene_inputs(scene, ws / "depth", neighbour_stems(scene, FuseConfig(), VIEWS))
    cloud = fuse_views(items, FuseConfig(), "cpu")
    verts, tris = read_mesh(syn.mesh_path)
    dist = mesh_distances(cloud.xyz.astype(np.float64), verts, tris)
    scale = float(np.median([syn.depth(n)[syn.depth(n) > 0].mean() for n in syn.names]))
    assert np.median(dist) < 1e-3 * scale, np.median(dist)
    # colours: each point in its reference view's original image (the synthetic truth's camera)
    diffs, shifted = [], []
    for k, st in enumerate(cloud.stats):
        sel = cloud.view_index == k
        if not sel.any():
            continue
        i = syn.names.index(next(v.name for v in scene.views if depth_io.stem_of(v.name) == st.stem))
        T, K0 = syn.cam_from_world[i], syn.K[i]
        xc = cloud.xyz[sel].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        uv = xc[:, :2] / xc[:, 2:] * K0[[0, 1], [0, 1]] + K0[:2, 2]
        img = cv2.imread(str(syn.images_dir / syn.names[i])).astype(np.float32)
        step = 2 / scene.views[[v.name for v in scene.views].index(syn.names[i])].scale[0]  # one depth pixel

        def at(du):  # bilinear at the projection (shifted by du depth pixels), as RGB
            m = np.stack([uv[:, 0] - 0.5 + du * step, uv[:, 1] - 0.5], -1).astype(np.float32)[:, None]
            return cv2.remap(img, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[:, 0, ::-1]

        rgb = cloud.rgb[sel].astype(np.float32)
        diffs.append(np.abs(rgb - at(0.0)).mean(1))
        shifted.append(np.abs(rgb - at(1.0)).mean(1))
    diffs, shifted = np.concatenate(diffs), np.concatenate(shifted)
    assert np.median(diffs) < 1.5 and np.mean(diffs) < 3, (np.median(diffs), np.mean(diffs))
    assert np.mean(shifted) > 3 * np.mean(diffs), (np.mean(shifted), np.mean(diffs))


def test_crop_mode_is_the_reference_centre_crop(odd):
    name, syn, scene, ws = odd
    cropped = load_scene(syn.path, workspace=ws, config=SceneConfig(max_size=MAX_SIZE, pad="crop"))
    v = cropped.views[0]
    assert v.camera.size == ((192, 128) if name == "landscape" else (128, 192))
    W1, H1 = resized_size(v)
    assert v.crop == ((W1 - v.camera.width) // 2, (H1 - v.camera.height) // 2)
    full = scene.load_image(scene.views[0])
    x0, y0 = v.crop
    assert np.array_equal(cropped.load_image(v), full[y0:y0 + v.camera.height, x0:x0 + v.camera.width])


def test_feature_cache_keys_the_padding(odd):
    """Features of the same image at another padding are not reused."""
    from types import SimpleNamespace as NS

    from fastmvs_cli.depth import FeatureCache

    name, syn, scene, ws = odd
    calls = []
    model = NS(device=torch.device("cpu"), caches_features=True,
               extract_features=lambda img: calls.append(img.shape) or "f")
    reflect = load_scene(syn.path, workspace=ws, config=SceneConfig(max_size=MAX_SIZE, pad="reflect"))
    v = scene.views[0]
    a = FeatureCache(model, scene)
    img, _, K = a.get(v, v.camera.size, 1)
    assert img.shape[-2] % 64 == 0 and img.shape[-1] % 64 == 0
    a.get(v, v.camera.size, 1)
    assert a.misses == 1 and a.hits == 1
    a.scene = reflect  # the same view and size, another padding: a new key
    img2, _, K2 = a.get(reflect.views[0], v.camera.size, 1)
    assert a.misses == 2 and not torch.equal(img, img2) and np.allclose(K, K2)


def test_outputs_are_cropped_back_in_place(odd):
    """A stand-in network whose maps are its padded reference input averaged over each output
    pixel's footprint: after padding, turning and cropping back, every written map equals the
    view's network image averaged the same way (exact alignment at odd sizes, turned or not)."""
    from types import SimpleNamespace as NS

    from fastmvs_cli.depth import infer_view
    from fastmvs_cli.geometry import turn_image
    from fastmvs_cli.views import plan_view

    name, syn, scene, ws = odd
    seen = []

    def net(images, K, T, dv):  # images [1, V, 3, Hp, Wp]
        seen.append(tuple(images.shape[-2:]))
        ref = images[:, 0, :1]
        return {k: torch.nn.functional.avg_pool2d(ref, f) for k, f in
                (("refined_depth", 2), ("confidence", 2), ("propagated_depth", 4), ("coarse_depth", 8))}

    for k in (2, 5):
        plan = plan_view(scene, scene.views[k], VIEWS)
        maps = infer_view(NS(device=torch.device("cpu"), forward=net), scene, plan)
        img = scene.load_image(plan.ref)[..., 0].astype(np.float64)  # [Hc, Wc] even sides
        Hc, Wc = img.shape
        assert seen[-1][0] % 64 == 0 and seen[-1][1] % 64 == 0
        half = img.reshape(Hc // 2, 2, Wc // 2, 2).mean((1, 3))
        assert maps["refined_depth"].shape == maps["confidence"].shape == half.shape
        np.testing.assert_allclose(maps["refined_depth"], half, atol=1e-3)
        # the 1/4 and 1/8 stages: ceil(size / f); a last partial block holds the edge-padded input
        turned = turn_image(img, plan.quarters)
        for key, f in (("propagated_depth", 4), ("coarse_depth", 8)):
            h, w = -(-turned.shape[0] // f), -(-turned.shape[1] // f)
            full = np.pad(turned, ((0, h * f - turned.shape[0]), (0, w * f - turned.shape[1])), mode="edge")
            expect = turn_image(full.reshape(h, f, w, f).mean((1, 3)), -plan.quarters)
            assert maps[key].shape == expect.shape == (-(-Hc // f), -(-Wc // f)), key
            np.testing.assert_allclose(maps[key], expect, atol=1e-3)
