"""fastmvs_cli.scene on hand-built COLMAP projects (pycolmap) and on the real projects in ../shared."""

from __future__ import annotations

import os
import time

import cv2
import numpy as np
import pycolmap
import pytest

from colmap_builder import CameraSpec, ImageSpec, ring_poses, ring_project, sphere_points, write_project
from fastmvs_cli.config import SceneConfig
from fastmvs_cli.errors import ProjectError, ViewError
from fastmvs_cli.scene import load_scene, locate_model, network_fit
from shared_data import DATA, DTU, GOLDEN_SMALL, need


def project_uv(view, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates [N, 2] and depth [N] of world points in a view's network camera."""
    T = view.cam_from_world
    xc = xyz @ T[:3, :3].T + T[:3, 3]
    p = xc @ view.camera.K.T
    return p[:, :2] / p[:, 2:3], xc[:, 2]


# --- network size ------------------------------------------------------------------------------


def test_network_fit_sizes():
    """Default (pad): the network image is the resized image with even sides (no pixel lost)."""
    f = network_fit(1600, 1200, SceneConfig())
    assert f.resized == (1280, 960) and f.size == (1280, 960) and f.crop == (0, 0)
    f = network_fit(1600, 1200, SceneConfig(max_size=640))
    assert f.resized == (640, 480) and f.size == (640, 480) and f.crop == (0, 0) and f.scale == (0.4, 0.4)
    f = network_fit(1298, 1945, SceneConfig())  # lund_door after undistortion (portrait)
    assert f.resized == (854, 1280) and f.size == (854, 1280) and f.crop == (0, 0)
    assert f.scale == (854 / 1298, 1280 / 1945)
    f = network_fit(1536, 1024, SceneConfig(max_size=1000))  # castle-P30: an odd resized height
    assert f.resized == (1000, 667) and f.size == (1000, 668) and f.crop == (0, 0)
    f = network_fit(333, 250, SceneConfig(max_size=201))
    assert f.resized == (201, 151) and f.size == (202, 152)
    f = network_fit(640, 480, SceneConfig())  # never upscaled unless asked
    assert f.resized == (640, 480) and f.size == (640, 480)
    f = network_fit(640, 480, SceneConfig(upscale=True))
    assert f.resized == (1280, 960)
    f = network_fit(100, 50, SceneConfig())  # padded to the network input
    assert f.size == (100, 50)
    with pytest.raises(ProjectError, match="--pad"):
        network_fit(100, 50, SceneConfig(pad="zeros"))


def test_network_fit_sizes_crop():
    """pad='crop': the reference's centre crop to a multiple of 64."""
    f = network_fit(1600, 1200, SceneConfig(max_size=640, pad="crop"))
    assert f.resized == (640, 480) and f.size == (640, 448) and f.crop == (0, 16) and f.scale == (0.4, 0.4)
    f = network_fit(1298, 1945, SceneConfig(pad="crop"))
    assert f.resized == (854, 1280) and f.size == (832, 1280) and f.crop == (11, 0)
    f = network_fit(640, 480, SceneConfig(pad="crop"))
    assert f.resized == (640, 480) and f.size == (640, 448)
    with pytest.raises(ProjectError):
        network_fit(100, 50, SceneConfig(pad="crop"))  # 50 rows cannot hold 64


def test_input_padding():
    from fastmvs_cli.scene import input_padding, pad_array

    assert input_padding((640, 480), 64) == (0, 16, 0, 16)
    assert input_padding((202, 152), 64) == (24, 16, 30, 24)
    for w in range(2, 300, 2):
        left, top, right, bottom = input_padding((w, w + 2), 64)
        assert (w + left + right) % 64 == 0 and left % 8 == 0 and 0 <= right - left < 16
    a = np.arange(12.0).reshape(1, 3, 4)
    e = pad_array(a, 1, 0, 2, 1, "edge")
    assert e.shape == (1, 4, 7) and e[0, 0].tolist() == [0, 0, 1, 2, 3, 3, 3] and e[0, 3].tolist() == e[0, 2].tolist()
    r = pad_array(a, 1, 0, 2, 1, "reflect")
    assert r[0, 0].tolist() == [1, 0, 1, 2, 3, 2, 1] and r[0, 3].tolist() == r[0, 1].tolist()


def test_known_point_lands_on_its_pixel_after_resize_and_crop(tmp_path):
    """A bright blob drawn at a 3D point's projection in the original image is found, in the
    network image, at that point's projection through the network camera (resize + crop)."""
    cam = CameraSpec("PINHOLE", 1000, 750, [900.0, 910.0, 497.3, 371.9])
    pts = sphere_points(200, seed=1)
    ring_project(tmp_path, n_views=4, camera=cam, n_points=200)
    scene = load_scene(tmp_path, config=SceneConfig(max_size=640, pad="crop"))
    v = scene.views[0]
    assert (v.camera.width, v.camera.height) == (640, 448) and v.crop == (0, 16)
    # one target point near the image centre, drawn as a Gaussian blob (sigma 4 px) in the original
    target = np.array([[0.05, -0.03, 0.02]])
    T = v.cam_from_world
    xc = target @ T[:3, :3].T + T[:3, 3]
    K0 = v.image_camera.K
    uv0 = (xc @ K0.T)[0, :2] / xc[0, 2]
    jj, ii = np.meshgrid(np.arange(1000) + 0.5, np.arange(750) + 0.5)
    blob = 255 * np.exp(-((jj - uv0[0]) ** 2 + (ii - uv0[1]) ** 2) / (2 * 4.0**2))
    cv2.imwrite(str(v.path), np.repeat(np.round(blob).astype(np.uint8)[..., None], 3, axis=2))
    img = scene.load_image(v).astype(np.float64)[..., 0]
    assert img.shape == (448, 640)
    w = img / img.sum()
    jn, in_ = np.meshgrid(np.arange(640) + 0.5, np.arange(448) + 0.5)
    found = np.array([(w * jn).sum(), (w * in_).sum()])
    expect, _ = project_uv(v, target)
    assert np.abs(found - expect[0]).max() < 0.03, (found, expect)
    # and every sparse observation is where its 3D point projects with the network camera
    for view in scene.views:
        idx = np.searchsorted(scene.point_ids, view.point3D_ids)
        uv, z = project_uv(view, scene.points_xyz[idx])
        assert np.all(z > 0)
        assert np.abs(uv - view.keypoints_uv).max() < 1e-6
    assert len(pts) == 200


# --- reading projects --------------------------------------------------------------------------


def test_reads_text_model_ids_subfolders_cameras_unregistered(tmp_path):
    cams = [CameraSpec("PINHOLE", 320, 240, [300, 300, 160, 120]),
            CameraSpec("SIMPLE_PINHOLE", 400, 300, [350, 200, 150])]
    poses = ring_poses(6)
    imgs = [ImageSpec(f"set_b/img{k}.png" if k % 2 else f"set_a/img{k}.png", k % 2, poses[k], image_id=100 - 7 * k)
            for k in range(6)]
    write_project(tmp_path, cams, imgs, sphere_points(300), text=True, model_subdir="sparse")
    cv2.imwrite(str(tmp_path / "images" / "set_a" / "unposed.png"), np.zeros((240, 320, 3), np.uint8))  # not registered
    assert (tmp_path / "sparse" / "images.txt").is_file()
    scene = load_scene(tmp_path)
    assert [v.name for v in scene.views] == sorted(f"set_{'b' if k % 2 else 'a'}/img{k}.png" for k in range(6))
    assert scene.unregistered == ["set_a/unposed.png"]
    assert sorted(v.image_id for v in scene.views) == sorted(100 - 7 * k for k in range(6))
    assert {v.camera_id for v in scene.views} == {1, 2}
    assert {v.camera.size for v in scene.views} == {(320, 240), (400, 300)}
    assert not scene.undistorted and scene.workspace == tmp_path / "fastmvs"
    # lookups: id, digits, name, stem; unknown and unregistered ones are clear errors
    v = scene.view(93)
    assert v.name == "set_b/img1.png" and scene.view("93") is v and scene.view("set_b/img1.png") is v
    assert scene.view("set_b/img1") is v
    with pytest.raises(ViewError, match="not registered"):
        scene.view("set_a/unposed.png")
    with pytest.raises(ViewError, match="no view"):
        scene.view("nope.png")
    img = scene.load_image(scene.view("set_a/img0.png"))
    assert img.shape == (240, 320, 3) and img.dtype == np.uint8


def test_model_folder_with_images_option(tmp_path):
    ring_project(tmp_path / "proj", n_views=4)
    model = tmp_path / "proj" / "sparse" / "0"
    assert locate_model(model, tmp_path / "proj" / "images") == (model, tmp_path / "proj" / "images")
    # without --images the images/ folder two levels up is found
    assert locate_model(model)[1] == tmp_path / "proj" / "images"
    scene = load_scene(model, images=tmp_path / "proj" / "images", workspace=tmp_path / "ws")
    assert len(scene.views) == 4 and scene.workspace == tmp_path / "ws"
    with pytest.raises(ProjectError, match="inside the image folder"):
        load_scene(tmp_path / "proj", workspace=tmp_path / "proj" / "images" / "ws")


def test_bad_projects_give_project_errors(tmp_path):
    with pytest.raises(ProjectError, match="folder not found"):
        load_scene(tmp_path / "missing")
    (tmp_path / "empty" / "images").mkdir(parents=True)
    with pytest.raises(ProjectError, match="no COLMAP model"):
        load_scene(tmp_path / "empty")
    ring_project(tmp_path / "nopts", n_views=3, min_track=99)
    with pytest.raises(ProjectError, match="no 3D points"):
        load_scene(tmp_path / "nopts")
    ring_project(tmp_path / "gone", n_views=4)
    os.remove(tmp_path / "gone" / "images" / "view_02.png")
    with pytest.raises(ProjectError, match="view_02.png"):
        load_scene(tmp_path / "gone")
    ring_project(tmp_path / "part", n_views=3)
    os.remove(tmp_path / "part" / "sparse" / "0" / "points3D.bin")
    with pytest.raises(ProjectError, match="points3D"):
        load_scene(tmp_path / "part")


@pytest.mark.parametrize("model,params", [
    ("FISHEYE", [150.0, 150.0, 160.0, 120.0]),
    ("OPENCV_FISHEYE", [150.0, 150.0, 160.0, 120.0, 0.0, 0.0, 0.0, 0.0]),  # zero coefficients: copied as is
    ("EQUIRECTANGULAR", [320.0, 240.0]),
])
def test_cameras_pycolmap_cannot_make_pinhole(tmp_path, model, params):
    ring_project(tmp_path, n_views=3, camera=CameraSpec(model, 320, 240, params))
    with pytest.raises(ProjectError, match=model):
        load_scene(tmp_path, workspace=tmp_path / "ws")
    assert not (tmp_path / "ws" / "undistorted").exists()


def test_zero_distortion_is_pinhole_without_undistorting(tmp_path):
    ring_project(tmp_path, n_views=3, camera=CameraSpec("SIMPLE_RADIAL", 320, 240, [300.0, 160.0, 120.0, 0.0]))
    scene = load_scene(tmp_path)
    assert not scene.undistorted and not (tmp_path / "fastmvs").exists()
    assert scene.views[0].camera.params == [300.0, 300.0, 160.0, 120.0]  # nothing cropped


def test_distorted_camera_is_undistorted_once_and_reused(tmp_path):
    cam = CameraSpec("OPENCV", 320, 240, [280.0, 285.0, 161.0, 119.0, -0.12, 0.03, 0.001, -0.002])
    names = ["sub/view_00.png", "sub/deeper/view_01.png", "view_02.png", "view_03.png"]  # subfolders too
    ring_project(tmp_path, n_views=4, camera=cam, n_points=300, names=names)
    ws = tmp_path / "ws"
    scene = load_scene(tmp_path, workspace=ws)
    assert scene.undistorted and not scene.undistort_reused
    assert all(v.path == ws / "undistorted" / "images" / v.name and v.path.is_file() for v in scene.views)
    rec = pycolmap.Reconstruction(str(ws / "undistorted" / "sparse"))
    assert {c.model.name for c in rec.cameras.values()} == {"PINHOLE"}
    assert scene.cameras[1].model == "OPENCV"  # the report keeps the user's camera
    # undistorted observations agree with the pinhole network camera (pycolmap undistorted them)
    for v in scene.views:
        idx = np.searchsorted(scene.point_ids, v.point3D_ids)
        uv, _ = project_uv(v, scene.points_xyz[idx])
        assert np.abs(uv - v.keypoints_uv).max() < 0.05
        assert scene.load_image(v).shape == (v.camera.height, v.camera.width, 3)
    mtime = (ws / "undistorted" / "images" / "sub" / "view_00.png").stat().st_mtime_ns
    again = load_scene(tmp_path, workspace=ws)
    assert again.undistorted and again.undistort_reused
    assert (ws / "undistorted" / "images" / "sub" / "view_00.png").stat().st_mtime_ns == mtime
    # an incomplete earlier result is not trusted
    os.remove(ws / "undistorted" / "images" / "sub" / "deeper" / "view_01.png")
    third = load_scene(tmp_path, workspace=ws)
    assert not third.undistort_reused and (ws / "undistorted" / "images" / "sub" / "deeper" / "view_01.png").is_file()
    assert (ws / "logs" / "undistort.log").is_file()
    # a changed model makes the earlier result stale
    model_file = tmp_path / "sparse" / "0" / "images.bin"
    st = model_file.stat()
    os.utime(model_file, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert not load_scene(tmp_path, workspace=ws).undistort_reused


def test_read_only_project_is_not_written(tmp_path):
    cam = CameraSpec("SIMPLE_RADIAL", 320, 240, [300.0, 160.0, 120.0, -0.05])
    ring_project(tmp_path / "ro", n_views=3, camera=cam)
    os.chmod(tmp_path / "ro", 0o555)
    try:
        with pytest.raises(ProjectError, match="read-only"):
            load_scene(tmp_path / "ro")
        assert not (tmp_path / "ro" / "fastmvs").exists()
        assert load_scene(tmp_path / "ro", workspace=tmp_path / "ws").undistorted
    finally:
        os.chmod(tmp_path / "ro", 0o755)


def test_unreadable_image_is_named(tmp_path):
    ring_project(tmp_path, n_views=3)
    (tmp_path / "images" / "view_01.png").write_bytes(b"not a png at all")
    scene = load_scene(tmp_path)
    with pytest.raises(ProjectError, match="view_01.png"):
        scene.load_image(scene.view("view_01.png"))


# --- real projects -----------------------------------------------------------------------------


@need(DTU, GOLDEN_SMALL)
def test_dtu_golden_preprocessing():
    """max_size 640 reproduces the reference network's input image and K for view 000010 exactly."""
    g = np.load(GOLDEN_SMALL)
    scene = load_scene(DATA / "dtu_scan65", config=SceneConfig(max_size=640, pad="crop"))
    v = scene.view("000010.jpg")
    assert v.image_id == 12  # ids are not in name order
    img = scene.load_image(v)
    ref = g["imgs"][0].transpose(1, 2, 0)
    assert img.shape == ref.shape == (448, 640, 3)
    assert np.array_equal(img.astype(np.float32), ref)
    # the default (pad) keeps the whole resized image: the reference's crop is rows 16..464 of it
    padded = load_scene(DATA / "dtu_scan65", config=SceneConfig(max_size=640))
    vp = padded.view("000010.jpg")
    full = padded.load_image(vp)
    assert full.shape == (480, 640, 3) and np.array_equal(full[16:464].astype(np.float32), ref)
    assert np.abs(vp.camera.K[1, 2] - 16 - v.camera.K[1, 2]) < 1e-9
    K = g["intrinsics"][0].astype(np.float64)
    K[0, 1] = 0.0  # COLMAP's PINHOLE drops DTU's -2.5e-4 px skew
    assert np.abs(v.camera.K - K).max() < 1e-3  # the golden K is float32
    assert np.abs(v.cam_from_world - g["extrinsics"][0]).max() < 1e-4


@need(DTU)
def test_dtu_full_size_and_ids():
    t = time.perf_counter()
    scene = load_scene(DATA / "dtu_scan65")
    assert time.perf_counter() - t < 5.0
    assert len(scene.views) == 49 and len(scene.point_ids) == 9335
    assert [v.name for v in scene.views] == [f"{k:06d}.jpg" for k in range(49)]
    assert scene.view("000000.jpg").image_id == 2
    assert all(v.camera.size == (1280, 960) for v in scene.views)
    assert not scene.undistorted


@need(DATA / "templeSparseRing")
def test_temple_loads():
    scene = load_scene(DATA / "templeSparseRing")
    assert len(scene.views) == 16 and all(v.camera.size == (640, 480) for v in scene.views)
    v = scene.views[0]
    idx = np.searchsorted(scene.point_ids, v.point3D_ids)
    uv, z = project_uv(v, scene.points_xyz[idx])
    assert 0.3 < np.median(z) < 0.9  # metres
    assert np.median(np.linalg.norm(uv - v.keypoints_uv, axis=1)) < 1.0


@need(DATA / "lund_door")
def test_lund_door_comes_out_undistorted(tmp_path):
    scene = load_scene(DATA / "lund_door", workspace=tmp_path)
    assert scene.undistorted and not scene.undistort_reused
    assert scene.cameras[1].model == "SIMPLE_RADIAL"
    rec = pycolmap.Reconstruction(str(tmp_path / "undistorted" / "sparse"))
    assert {c.model.name for c in rec.cameras.values()} == {"PINHOLE"}
    assert len(scene.views) == 12
    v = scene.views[0]
    assert v.camera.size == (854, 1280)  # portrait, longest side 1280, nothing cropped
    assert v.image_camera.size == (rec.cameras[1].width, rec.cameras[1].height)
    img = scene.load_image(v)
    assert img.shape == (1280, 854, 3)
    idx = np.searchsorted(scene.point_ids, v.point3D_ids)
    uv, z = project_uv(v, scene.points_xyz[idx])
    assert np.all(z > 0)
    assert np.median(np.linalg.norm(uv - v.keypoints_uv, axis=1)) < 0.5
    t = time.perf_counter()
    again = load_scene(DATA / "lund_door", workspace=tmp_path)
    assert again.undistort_reused and time.perf_counter() - t < 5.0
