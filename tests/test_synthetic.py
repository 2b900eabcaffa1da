"""The synthetic data engine writes real, exact COLMAP projects (conventions checked end to end)."""

from __future__ import annotations

import time

import cv2
import numpy as np
import open3d as o3d
import pycolmap
import pytest
import torch

from fastmvs_cli import geometry as G
from fastmvs_cli.depth_io import stem_of
from fastmvs_cli.errors import FastMVSError
from fastmvs_cli.synthetic import load_scene, make_scene


def _observations(rec: pycolmap.Reconstruction):
    """Every observation: (image name, K [3,3], cam_from_world [3,4], keypoint [2], xyz [3])."""
    for im in rec.images.values():
        K = rec.cameras[im.camera_id].calibration_matrix()
        T = im.cam_from_world().matrix()
        for p2 in im.points2D:
            if p2.has_point3D():
                yield im.name, K, T, np.asarray(p2.xy), rec.points3D[p2.point3D_id].xyz


def test_model_reads_back(synthetic_scene):
    s = synthetic_scene
    rec = pycolmap.Reconstruction(str(s.sparse_dir))
    assert rec.num_reg_images() == s.num_views == 8
    assert rec.num_points3D() == len(s.point_ids) > 500
    for cam in rec.cameras.values():
        assert cam.model.name == "PINHOLE" and (cam.width, cam.height) == s.size
    by_name = {im.name: im for im in rec.images.values()}
    assert sorted(by_name) == s.names
    for v, name in enumerate(s.names):
        im = by_name[name]
        assert im.image_id == s.image_ids[v]
        np.testing.assert_allclose(im.cam_from_world().matrix(), s.cam_from_world[v, :3], atol=1e-12)
        np.testing.assert_allclose(rec.cameras[im.camera_id].calibration_matrix(), s.K[v], atol=1e-12)
        assert (s.images_dir / name).is_file() and s.image(name).shape == (s.size[1], s.size[0], 3)
        assert s.depth(name).shape == (s.size[1], s.size[0])
        assert (s.path / "gt" / "depth" / f"{stem_of(name)}.pfm").is_file()
    # ids are not in name order (like dtu_scan65), and every track is long enough
    assert s.image_ids != sorted(s.image_ids)
    assert min(p.track.length() for p in rec.points3D.values()) >= 2
    # the scene can be reopened from disk
    again = load_scene(s.path)
    assert again.names == s.names and again.image_ids == s.image_ids
    np.testing.assert_allclose(again.K, s.K)
    np.testing.assert_allclose(again.points_xyz, s.points_xyz, atol=1e-9)


def test_points_project_onto_their_keypoints(synthetic_scene):
    rec = pycolmap.Reconstruction(str(synthetic_scene.sparse_dir))
    errs = []
    for _, K, T, kp, xyz in _observations(rec):
        x = T[:, :3] @ xyz + T[:, 3]
        assert x[2] > 0
        errs.append(np.abs((K @ x)[:2] / x[2] - kp).max())
    assert len(errs) > 3000
    assert max(errs) < 1e-3


def test_gt_depth_at_keypoints_equals_point_depth(synthetic_scene):
    s = synthetic_scene
    rec = pycolmap.Reconstruction(str(s.sparse_dir))
    depths = {n: s.depth(n) for n in s.names}
    nearest, bilinear = [], []
    for name, K, T, kp, xyz in _observations(rec):
        z = (T[:, :3] @ xyz + T[:, 3])[2]
        D = depths[name]
        j, i = int(kp[0]), int(kp[1])  # the pixel containing the keypoint (centre at +0.5)
        nearest.append(abs(D[i, j] - z) / z)
        # bilinear between pixel centres
        x, y = kp[0] - 0.5, kp[1] - 0.5
        x0, y0 = int(np.clip(np.floor(x), 0, D.shape[1] - 2)), int(np.clip(np.floor(y), 0, D.shape[0] - 2))
        fx, fy = x - x0, y - y0
        patch = D[y0:y0 + 2, x0:x0 + 2].astype(np.float64)
        if (patch > 0).all():
            d = (patch[0, 0] * (1 - fx) + patch[0, 1] * fx) * (1 - fy) + (patch[1, 0] * (1 - fx) + patch[1, 1] * fx) * fy
            bilinear.append(abs(d - z) / z)
    nearest, bilinear = np.array(nearest), np.array(bilinear)
    # nearest pixel: off by at most the depth change within half a pixel (and a few silhouette pixels)
    assert np.mean(nearest < 1e-2) > 0.99 and np.median(nearest) < 2e-3
    # interpolated between pixel centres: exact up to float32 and the surface curvature
    assert np.median(bilinear) < 2e-5 and np.mean(bilinear < 1e-3) > 0.97


def test_depth_maps_agree_across_views(synthetic_scene):
    """unproject(GT depth of view a) moved into view b lands on b's GT depth where b sees the same surface."""
    s = synthetic_scene
    h, w = s.size[1], s.size[0]
    for a, b in [(0, 1), (2, 3), (5, 6)]:
        Da = torch.tensor(s.depth(s.names[a]), dtype=torch.float64)[None, None]  # [1, 1, H, W]
        Db = torch.tensor(s.depth(s.names[b]), dtype=torch.float64)[None, None]
        Ka, Kb = torch.tensor(s.K[a])[None], torch.tensor(s.K[b])[None]
        b_from_a = G.relative_pose(torch.tensor(s.cam_from_world[b])[None], torch.tensor(s.cam_from_world[a])[None])
        uv, z = G.project(G.transform(b_from_a, G.unproject(Da, Ka)), Kb)  # [1, 2, HW], [1, 1, HW]
        sampled = G.sample(Db, uv.reshape(1, 2, h, w)).reshape(-1)
        u, v = uv[0, 0], uv[0, 1]
        valid = (Da.reshape(-1) > 0) & (u >= 1) & (u < w - 1) & (v >= 1) & (v < h - 1) & (sampled > 0)
        rel = ((sampled - z[0, 0]) / z[0, 0]).abs()[valid]
        assert valid.float().mean() > 0.4
        # most of the overlap is mutually visible and agrees to float precision; the rest is occlusion
        assert rel.median() < 1e-5, (a, b, rel.median())
        assert (rel < 1e-3).float().mean() > 0.75
        # a half-pixel error in the convention would show: shifting the projection by 0.5 px breaks agreement
        shifted = G.sample(Db, (uv + 0.5).reshape(1, 2, h, w)).reshape(-1)
        rel_shift = ((shifted - z[0, 0]) / z[0, 0]).abs()[valid & (shifted > 0)]
        assert rel_shift.median() > 10 * rel.median()


def test_dense_points_and_mesh(synthetic_scene):
    s = synthetic_scene
    mesh = o3d.io.read_triangle_mesh(str(s.mesh_path))
    pcd = o3d.io.read_point_cloud(str(s.points_path))
    assert len(mesh.triangles) > 100 and len(pcd.points) > 10000 and pcd.has_colors()
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    pts = np.asarray(pcd.points, np.float32)
    dist = rs.compute_distance(o3d.core.Tensor(pts)).numpy()
    scale = np.median(np.linalg.norm(pts - G.camera_centre(s.cam_from_world[0]), axis=1))
    # voxel averaging pulls points slightly off curved surfaces; they stay within a pixel footprint
    assert np.quantile(dist, 0.99) < 5e-3 * scale


def test_deterministic_and_options(tmp_path):
    kw = dict(num_views=3, size=(96, 80), texture_size=64, dense_points=False)
    a = make_scene(tmp_path / "a", seed=3, **kw)
    b = make_scene(tmp_path / "b", seed=3, **kw)
    c = make_scene(tmp_path / "c", seed=4, **kw)
    assert np.array_equal(a.image(a.names[0]), b.image(b.names[0]))
    assert np.array_equal(a.depth(a.names[1]), b.depth(b.names[1]))
    assert not np.array_equal(a.depth(a.names[1]), c.depth(c.names[1]))
    # degradations change the photos but never the geometry
    d = make_scene(tmp_path / "d", seed=3, exposure_sigma=0.3, noise_sigma=3.0, blur_sigma=1.5, jpeg_quality=80, **kw)
    assert d.names[0].endswith(".jpg") and (d.images_dir / d.names[0]).is_file()
    assert np.array_equal(a.depth(a.names[1]), d.depth(d.names[1]))
    assert np.abs(a.image(a.names[0]).astype(int) - d.image(d.names[0]).astype(int)).mean() > 1.0
    # anti-aliasing with 2 x 2 colour rays: same depth, nearly the same photo
    e = make_scene(tmp_path / "e", seed=3, supersample=2, **kw)
    assert np.array_equal(a.depth(a.names[1]), e.depth(e.names[1]))
    assert np.abs(a.image(a.names[0]).astype(int) - e.image(e.names[0]).astype(int)).mean() < 8.0
    with pytest.raises(FastMVSError, match="synthetic scene options: SyntheticConfig has no field 'no_such_option'"):
        make_scene(tmp_path / "e", no_such_option=1, **kw)
    with pytest.raises(FastMVSError, match="kind"):
        make_scene(tmp_path / "e", kind="moon", **kw)


def test_backdrop_adds_a_far_wall_behind_the_same_scene(tmp_path):
    """backdrop=4: a wall and floor 4 camera distances out fill what was background colour, the scene
    in front stays that of the seed (same depth where it was hit), and the sparse model reaches the
    wall: the far background of a hand-held capture, with exact depth."""
    kw = dict(num_views=3, size=(160, 128), texture_size=64, dense_points=False, seed=5, elevation_deg=(5.0, 15.0))
    plain = make_scene(tmp_path / "plain", **kw)
    far = make_scene(tmp_path / "far", backdrop=4.0, **kw)
    d0, d1 = plain.depth(plain.names[0]), far.depth(far.names[0])
    assert (d0 == 0).mean() > 0.1 and (d1 > 0).mean() > 0.99  # the wall fills the picture's background
    assert np.allclose(d1[d0 > 0], d0[d0 > 0], rtol=1e-6)
    assert np.median(d1[d0 == 0]) > 3.0 * np.median(d0[d0 > 0])
    rec = pycolmap.Reconstruction(str(far.sparse_dir))
    img = rec.image(1)
    T = img.cam_from_world().matrix()  # [3, 4] world -> camera
    z = [T[2, :3] @ rec.point3D(p.point3D_id).xyz + T[2, 3] for p in img.points2D if p.has_point3D()]
    assert max(z) / min(z) > 4 and np.mean(np.array(z) > 12) > 0.05


@pytest.mark.parametrize("kind", ["facade", "room"])
def test_other_kinds(tmp_path, kind):
    s = make_scene(tmp_path / kind, kind=kind, num_views=4, size=(160, 128), texture_size=128, dense_points=False)
    rec = pycolmap.Reconstruction(str(s.sparse_dir))
    assert rec.num_reg_images() == 4 and rec.num_points3D() > 100
    for n in s.names:
        D = s.depth(n)
        assert (D > 0).mean() > 0.6  # mostly surfaces in view
        assert np.all(np.isfinite(D)) and D.min() >= 0
    img = s.image(s.names[0])
    assert img.std() > 5  # not a blank image


def test_untextured_and_glossy_materials(tmp_path):
    kw = dict(num_views=2, size=(128, 96), texture_size=64, dense_points=False, seed=1)
    flat = make_scene(tmp_path / "flat", untextured_fraction=1.0, shadows=False, light_jitter_deg=0.0, **kw)
    rich = make_scene(tmp_path / "rich", untextured_fraction=0.0, texture_richness=1.0, shadows=False, **kw)

    def texture_energy(s):
        """Mean |Laplacian| of the photo inside surfaces (away from depth edges)."""
        g = cv2.cvtColor(s.image(s.names[0]), cv2.COLOR_BGR2GRAY).astype(np.float32)
        lap = np.abs(cv2.Laplacian(g, cv2.CV_32F))
        d = s.depth(s.names[0])
        inside = cv2.erode((d > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        smooth = np.abs(cv2.Laplacian(d, cv2.CV_32F)) < 1e-2 * d
        return lap[inside & cv2.erode(smooth.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)].mean()

    e_flat, e_rich = texture_energy(flat), texture_energy(rich)
    assert e_flat < 2.0 and e_rich > 5 * e_flat + 1.0
    dim = dict(untextured_fraction=1.0, shadows=False, light_jitter_deg=0.0, ambient=0.2, light_strength=(0.4, 0.4))
    kw["seed"] = 3  # a layout where a curved object faces the light (flat faces rarely show the highlight)
    matte = make_scene(tmp_path / "matte", glossy_fraction=0.0, **dim, **kw)
    glossy = make_scene(tmp_path / "glossy", glossy_fraction=1.0, **dim, **kw)
    # the same scene (changing one option changes nothing else), with highlights added on top
    assert np.array_equal(matte.depth(matte.names[0]), glossy.depth(glossy.names[0]))
    diff = np.stack([glossy.image(n).astype(int) - matte.image(n).astype(int) for n in matte.names]).max(-1)
    assert diff.min() >= 0 and np.mean(diff >= 30) > 0.001


def test_temple_like_options(tmp_path):
    """table=False: objects over the background (depth 0 there, the background colour in the photo);
    colonnades and relief change the geometry, and GT depth still agrees across views exactly."""
    kw = dict(num_views=3, size=(160, 128), texture_size=64, dense_points=False, seed=2, num_objects=1,
              untextured_fraction=1.0, view_step_deg=22.0)
    on_table = make_scene(tmp_path / "table", **kw)
    floating = make_scene(tmp_path / "float", table=False, background=(0.0, 0.0, 0.0), noise_sigma=0.0, **kw)
    d0, d1 = on_table.depth(on_table.names[0]), floating.depth(floating.names[0])
    assert (d0 > 0).mean() > 0.95 and 0.02 < (d1 > 0).mean() < 0.6
    assert np.array_equal(d0[d1 > 0] > 0, np.ones(int((d1 > 0).sum()), bool))  # same objects, table gone
    img = floating.image(floating.names[0])
    assert img[cv2.dilate((d1 > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) == 0].max() <= 2
    # cameras rolled upside down see the picture turned by 180 degrees (up to the principal point's
    # small random offset from the centre)
    rolled = make_scene(tmp_path / "roll", table=False, roll_deg=180.0, **kw)
    same = [(rolled.depth(n) > 0) == (np.rot90(floating.depth(n), 2) > 0) for n in rolled.names]
    unturned = [(rolled.depth(n) > 0) == (floating.depth(n) > 0) for n in rolled.names]
    assert np.mean(same) > 0.975 and np.mean(same) > np.mean(unturned) + 0.01
    temple = make_scene(tmp_path / "temple", table=False, colonnade_fraction=1.0, relief=0.02, roll_deg=90.0, **kw)
    dt = temple.depth(temple.names[0])
    assert 0.02 < (dt > 0).mean() < 0.8 and not np.array_equal(dt > 0, d1 > 0)
    h, w = dt.shape
    Da = torch.tensor(dt, dtype=torch.float64)[None, None]
    Db = torch.tensor(temple.depth(temple.names[1]), dtype=torch.float64)[None, None]
    b_from_a = G.relative_pose(torch.tensor(temple.cam_from_world[1])[None], torch.tensor(temple.cam_from_world[0])[None])
    uv, z = G.project(G.transform(b_from_a, G.unproject(Da, torch.tensor(temple.K[0])[None])), torch.tensor(temple.K[1])[None])
    sampled = G.sample(Db, uv.reshape(1, 2, h, w)).reshape(-1)
    ok = (Da.reshape(-1) > 0) & (sampled > 0)
    rel = ((sampled - z[0, 0]) / z[0, 0]).abs()[ok]
    assert ok.sum() > 200 and rel.median() < 1e-4


def test_render_time_small_scene(tmp_path):
    t = time.perf_counter()
    s = make_scene(tmp_path / "timed", num_views=8, size=(320, 256), texture_size=256, seed=7)
    elapsed = time.perf_counter() - t
    # about 1 s on an idle 2-core machine; generous for a shared CI machine
    assert elapsed < 10.0, s.timings


def test_photo_textures_and_hemisphere(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    rng = np.random.default_rng(0)
    for i in range(2):  # two "photos": coloured gradients with a few rectangles
        img = np.zeros((90, 120, 3), np.uint8)
        img[:] = rng.integers(0, 255, 3)
        for _ in range(6):
            x, y = rng.integers(0, 100), rng.integers(0, 70)
            img[y:y + 20, x:x + 20] = rng.integers(0, 255, 3)
        cv2.imwrite(str(photos / f"p{i}.jpg"), img)
    (photos / "notes.txt").write_text("not an image")
    s = make_scene(tmp_path / "s", num_views=4, size=(128, 96), photos=str(photos), photo_fraction=1.0, hemisphere=True,
                   untextured_fraction=0.0, dense_points=False, seed=5)
    import json

    kinds = [m["kind"] for m in json.loads((s.path / "gt" / "scene.json").read_text())["materials"]]
    assert "photo" in kinds
    # hemisphere views all look at the object from above the table
    centres = np.array([G.camera_centre(T) for T in s.cam_from_world])
    assert (centres[:, 2] > 0).all()
    with pytest.raises(FastMVSError, match="photo texture folder"):
        make_scene(tmp_path / "t", num_views=2, size=(64, 64), photos=str(tmp_path / "missing"))


def test_scale_and_one_camera_per_image(tmp_path):
    kw = dict(num_views=3, size=(96, 80), texture_size=64, dense_points=False, seed=2)
    a = make_scene(tmp_path / "a", **kw)
    b = make_scene(tmp_path / "b", scale=100.0, **kw)  # e.g. millimetres instead of decimetres
    da, db = a.depth(a.names[0]), b.depth(b.names[0])
    m = (da > 0) & (db > 0)
    assert m.mean() > 0.5 and np.mean(np.abs(db[m] / da[m] - 100.0) < 1e-3) > 0.999
    np.testing.assert_allclose(G.camera_centre(b.cam_from_world), 100 * G.camera_centre(a.cam_from_world), rtol=1e-9)
    c = make_scene(tmp_path / "c", camera_per_image=True, **kw)
    rec = pycolmap.Reconstruction(str(c.sparse_dir))
    assert rec.num_cameras() == 3 and len({im.camera_id for im in rec.images.values()}) == 3
    assert len({tuple(K.ravel()) for K in c.K}) == 3  # principal points differ slightly per image
    # written files get ordinary permissions (not the 0600 of temporary files)
    import os

    umask = os.umask(0)
    os.umask(umask)
    for p in (c.images_dir / c.names[0], c.depth_path(c.names[0]), c.mesh_path, c.sparse_dir / "points3D.bin"):
        assert p.stat().st_mode & 0o777 == 0o666 & ~umask, p


def test_photo_texture_crops_tile_and_vary(tmp_path):
    """A photo texture mirror-tiles seamlessly; with an rng each material takes its own random crop
    (a few photos give many textures), without one the centre square."""
    from fastmvs_cli.synthetic.textures import photo_texture

    yy, xx = np.mgrid[0:200, 0:300]
    img = np.stack([(xx * 0.8) % 256, (yy * 1.2) % 256, ((xx + yy) * 0.5) % 256], -1).astype(np.uint8)
    path = tmp_path / "p.png"
    cv2.imwrite(str(path), img)
    centre = photo_texture(path, 64)
    assert centre.shape == (64, 64, 3) and centre.dtype == np.float32
    np.testing.assert_array_equal(centre, photo_texture(path, 64))  # deterministic without rng
    # mirror-tiled: the right half is the left half flipped, the bottom the top flipped, so the tile wraps
    np.testing.assert_array_equal(centre[:, 32:], centre[:, :32][:, ::-1])
    np.testing.assert_array_equal(centre[32:], centre[:32][::-1])
    crops = [photo_texture(path, 64, np.random.default_rng(s)) for s in range(4)]
    for c in crops:
        np.testing.assert_array_equal(c[:, 32:], c[:, :32][:, ::-1])
    assert all(np.abs(a - b).mean() > 1e-3 for i, a in enumerate(crops) for b in crops[i + 1:])
    assert all(np.abs(c - centre).mean() > 1e-3 for c in crops)
    np.testing.assert_array_equal(crops[0], photo_texture(path, 64, np.random.default_rng(0)))  # seeded
