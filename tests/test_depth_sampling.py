"""Depth hypotheses of wide ranges (issue 16.2): inverse-depth planes, the 2-bin confidence on
uneven planes, the second pass over a narrowed range, and what made_with records of them."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from fastmvs_cli.config import SceneConfig, ViewConfig
from fastmvs_cli.errors import ViewError
from fastmvs_cli.network.propagation import soft_argmax, two_bin_confidence
from fastmvs_cli.views import DepthRange, depth_range, narrowed_range, plan_view, robust_range, sampling_for
from shared_data import any_weights

pytestmark = pytest.mark.usefixtures("one_thread")


def test_inverse_planes_are_even_in_inverse_depth():
    r = DepthRange(2.0, (20.0 - 2.0) / 47, 48, 20.0, sampling="inverse")
    v = r.values()
    assert v[0] == 2.0 and v[-1] == 20.0 and np.all(np.diff(v) > 0)
    assert np.allclose(np.diff(1 / v), (1 / 20.0 - 1 / 2.0) / 47, rtol=1e-9)
    assert np.diff(v)[0] < np.diff(v)[-1] / 50  # dense near, sparse far (ratio 10 -> steps 100x apart)
    lin = DepthRange(2.0, (20.0 - 2.0) / 47, 48, 20.0)
    assert np.allclose(np.diff(lin.values()), 18.0 / 47)


def test_auto_sampling_picks_inverse_for_wide_ranges_only(synthetic_scene):
    from fastmvs_cli.scene import load_scene

    scene = load_scene(synthetic_scene.path, config=SceneConfig(max_size=320), write=False)
    view = scene.views[0]
    wide = depth_range(scene, view, ViewConfig(depth_sampling="auto", depth_min=1.0, depth_max=10.0, num_depth=48))
    narrow = depth_range(scene, view, ViewConfig(depth_sampling="auto", depth_min=4.0, depth_max=6.0, num_depth=48))
    assert wide.sampling == "inverse" and narrow.sampling == "linear"
    assert sampling_for(1.0, 2.9, ViewConfig(depth_sampling="auto")) == "linear"
    assert sampling_for(1.0, 1.1, ViewConfig(depth_sampling="inverse")) == "inverse"
    with pytest.raises(ViewError, match="--depth-sampling"):
        depth_range(scene, view, ViewConfig(depth_sampling="log"))


def _hat_volume(depth: np.ndarray, values: np.ndarray) -> torch.Tensor:
    """prob [1, D, h, w] with all mass on the two planes around each depth [h, w], split so that
    the expectation is that depth exactly (linear interpolation between the planes)."""
    k = np.clip(np.searchsorted(values, depth, side="right") - 1, 0, len(values) - 2)
    t = (depth - values[k]) / (values[k + 1] - values[k])
    prob = np.zeros((len(values),) + depth.shape)
    ii, jj = np.indices(depth.shape)
    prob[k, ii, jj] = 1 - t
    prob[k + 1, ii, jj] += t
    return torch.from_numpy(prob)[None]


def test_two_bin_confidence_finds_the_bins_of_uneven_planes(synthetic_scene):
    """On the exact GT depth of a synthetic view and inverse-depth planes spanning it: the soft
    argmax of a volume with all its mass on the two planes around the GT returns the GT, and the
    2-bin confidence finds those two planes (1 everywhere); even-spacing arithmetic would not."""
    gt = synthetic_scene.depth(synthetic_scene.names[0])[::8, ::8].astype(np.float64)
    gt = gt[gt > 0][None]  # [1, N]
    r = DepthRange(0.8 * gt.min(), 0.0, 48, 2.5 * gt.max(), sampling="inverse")
    values = r.values()
    prob = _hat_volume(gt, values)
    dv = torch.from_numpy(values)[None]
    depth = soft_argmax(prob, dv)
    assert torch.allclose(depth[0, 0], torch.from_numpy(gt), rtol=1e-9)
    conf = two_bin_confidence(prob, depth, dv)
    assert torch.all(conf > 1 - 1e-6)
    # the same volume read with evenly spaced bins (the old formula) misses most pixels' mass
    even = torch.from_numpy(np.linspace(values[0], values[-1], 48))[None]
    wrong = two_bin_confidence(prob, depth, even + 0 * dv)
    assert (wrong < 0.5).float().mean() > 0.5
    # evenly spaced planes: unchanged (floor / ceil of (d - d_min) / interval)
    lin = DepthRange(r.depth_min, (r.depth_max - r.depth_min) / 47, 48, r.depth_max).values()
    conf_lin = two_bin_confidence(_hat_volume(gt, lin), torch.from_numpy(gt)[None, None], torch.from_numpy(lin)[None])
    assert torch.all(conf_lin > 1 - 1e-6)


def test_inverse_ranges_keep_planes_beyond_a_far_wall():
    """An object at 4-6 and a far wall at 24-25 (a fifth of the points): the range is sampled in
    inverse depth and its far end leaves several of the 48 planes beyond the wall
    (inverse_end_margin); x margin_high alone left under one, where the network finds no surface.
    Narrow ranges sampled linearly are not changed by the option."""
    rng = np.random.default_rng(0)
    z = np.concatenate([rng.uniform(4.0, 6.0, 800), rng.uniform(24.0, 25.0, 200)])
    cfg = ViewConfig()

    def planes_beyond(config):
        near, far = robust_range(z, config)
        r = DepthRange(near, (far - near) / 47, 48, far, sampling=sampling_for(near, far, config))
        return r.sampling, int((r.values() > np.percentile(z, cfg.percentile_high)).sum()), near

    sampling, beyond, near = planes_beyond(cfg)
    assert sampling == "inverse" and beyond >= 4
    assert near == pytest.approx(np.percentile(z, 1) * cfg.margin_low)  # the near end had room already
    assert planes_beyond(replace(cfg, inverse_end_margin=0.0))[1] <= 1
    narrow = rng.uniform(4.0, 7.0, 500)
    assert robust_range(narrow, cfg) == robust_range(narrow, replace(cfg, inverse_end_margin=0.0))
    with pytest.raises(ViewError, match="inverse_end_margin"):
        depth_range(None, None, replace(cfg, inverse_end_margin=-0.1))


def test_fastmvs_depth_finds_a_far_wall_in_an_inverse_range(tmp_path):
    """The installed CLI on a rendered object with a textured wall 4 camera distances behind it
    (5 views, 320x256): view 000002's sparse points span 3.4-25, so its planes are even in inverse
    depth and its range reaches past the wall; the network finds the wall. Measured: 27 % of the
    wall's pixels within 5 % of the exact depth (ours), 0 % with the far end at x 1.1
    (inverse_end_margin 0), where the wall sat on the volume's last plane."""
    from fastmvs_cli.depth_io import read_pfm
    from fastmvs_cli.synthetic import make_scene
    from test_bad_inputs import fastmvs

    proj, ws = tmp_path / "proj", tmp_path / "ws"
    make_scene(proj, kind="object", num_views=5, size=(320, 256), seed=9_100_003, dense_points=False,
               backdrop=4.0, elevation_deg=(5.0, 15.0), texture_size=256)
    res = fastmvs("depth", proj, "--view", "000002.png", "-o", ws, "--max-size", "320", "--device", "cpu",
                  "--weights", any_weights(), timeout=300)
    assert res.returncode == 0, (res.stdout[-2000:], res.stderr[-2000:])
    made = json.loads((ws / "depth" / "000002.made_with.json").read_text())
    assert made["sampling"] == "inverse", made
    pred = read_pfm(ws / "depth" / "000002.pfm")  # [128, 160]: half the network's 320x256
    gt = read_pfm(proj / "gt" / "depth" / "000002.pfm")[1::2, 1::2]
    wall, obj = gt >= 12.0, (gt > 0) & (gt < 12.0)
    assert wall.mean() > 0.15  # the wall is a good part of the picture
    rel = np.abs(pred - gt) / np.maximum(gt, 1e-6)
    assert np.mean(rel[wall] < 0.05) > 0.12, np.median(rel[wall])
    assert np.median(rel[obj]) < 0.04  # and the object in front is not lost to it


def test_fastmvs_reconstruct_keeps_a_far_wall_that_few_points_see(tmp_path):
    """The installed CLI on an 8-view rendered object with a textured wall behind it (320x256):
    in views 000000, 000001 and 000007 the wall holds only 5-9 % of the sparse points, a separated
    far tail, but in a seventh of the picture or more no other point falls, so the range keeps it. Measured (ours):
    view 000001's wall 0 -> 27 % of its pixels within 5 %; the cloud's points 12+ units from the
    cameras 293 -> 1,101, within 2 % of their distance 46 -> 71 % (with every tail trimmed, the rule
    before)."""
    import pycolmap

    from fastmvs_cli.depth_io import read_pfm
    from fastmvs_cli.eval import cloud
    from fastmvs_cli.synthetic import make_scene
    from test_bad_inputs import fastmvs

    proj, ws = tmp_path / "proj", tmp_path / "ws"
    make_scene(proj, kind="object", num_views=8, size=(320, 256), seed=9_100_003, dense_points=False,
               backdrop=4.0, elevation_deg=(5.0, 15.0), texture_size=256)
    res = fastmvs("reconstruct", proj, "-o", ws, "--max-size", "320", "--device", "cpu", "--weights", any_weights(),
                  timeout=300)
    assert res.returncode == 0, (res.stdout[-2000:], res.stderr[-2000:])
    made = json.loads((ws / "depth" / "000001.made_with.json").read_text())
    assert made["sampling"] == "inverse", made
    ranges = json.loads((ws / "reconstruct.json").read_text())["ranges"]
    assert ranges["kept_views"] == 3 and ranges["left_out_views"] == 0, ranges  # 000000, 000001, 000007
    assert "3 keep" in res.stdout, res.stdout[-3000:]  # said in the summary
    pred = read_pfm(ws / "depth" / "000001.pfm")  # [128, 160]
    gt = read_pfm(proj / "gt" / "depth" / "000001.pfm")[1::2, 1::2]
    wall, obj = gt >= 12.0, (gt > 0) & (gt < 12.0)
    rel = np.abs(pred - gt) / np.maximum(gt, 1e-6)
    assert np.mean(rel[wall] < 0.05) > 0.12, np.median(rel[wall])
    assert np.median(rel[obj]) < 0.04
    rec = pycolmap.Reconstruction(str(proj / "sparse" / "0"))
    centres = np.array([im.projection_center() for im in rec.images.values()])  # [8, 3]
    pts = cloud.read_points(ws / "fused.ply")
    dist = cloud.camera_distances(pts, centres)
    far = dist >= 12.0
    off = cloud.mesh_distances(pts[far], *cloud.read_mesh(proj / "gt" / "mesh.ply")) / dist[far]
    assert far.sum() > 600 and np.mean(off <= 0.02) > 0.6, (far.sum(), np.mean(off <= 0.02))


def test_narrowed_range_brackets_the_confident_depths():
    r = DepthRange(1.0, 9.0 / 47, 48, 10.0, second_pass=(2.0, 98.0, 0.1, 0.3))
    depth = np.full((20, 20), 4.0)
    depth[:10] = 5.0
    conf = np.ones_like(depth)
    conf[0, 0], depth[0, 0] = 0.0, 9.5  # unconfident: ignored
    n = narrowed_range(r, depth, conf)
    assert n is not None and n.second_pass is None and n.num_depth == 48
    assert n.depth_min == pytest.approx(3.6) and n.depth_max == pytest.approx(5.5)
    assert narrowed_range(DepthRange(1.0, 9.0 / 47, 48, 10.0), depth, conf) is None  # no second pass asked
    assert narrowed_range(r, depth, np.zeros_like(conf)) is None  # nothing confident: keep the first


def test_made_with_records_the_sampling_and_second_pass(synthetic_scene, tmp_path):
    """A view run with inverse planes (and with a second pass) says so in made_with.json: a rerun
    with linear planes does not take its files for its own. The second pass writes its narrowed
    range, inside the first, into the cam.txt, and its depth is within 2 % of the exact GT."""
    from fastmvs_cli import depth_io
    from fastmvs_cli.depth import made_with, outputs_valid, run_depth
    from fastmvs_cli.scene import load_scene
    from fastmvs_cli.estimator import load_estimator

    scene = load_scene(synthetic_scene.path, workspace=tmp_path, config=SceneConfig(max_size=320))
    model = load_estimator(any_weights(), "cpu", "float32")
    name = synthetic_scene.names[2]
    linear = plan_view(scene, name, ViewConfig(num_depth=48, num_src=3))
    inverse = plan_view(scene, name, ViewConfig(num_depth=48, num_src=3, depth_sampling="inverse"))
    assert inverse.depth.sampling == "inverse" and "sampling" not in made_with(linear, model)
    res = run_depth(scene, inverse, model, tmp_path)
    made = json.loads(res.paths["made_with"].read_text())
    assert made["sampling"] == "inverse"
    assert outputs_valid(tmp_path / "depth", name, made_with(inverse, model))
    assert not outputs_valid(tmp_path / "depth", name, made_with(linear, model))

    lo, hi = linear.depth.depth_min, 3 * linear.depth.depth_max  # far background: a wide range
    two = plan_view(scene, name, ViewConfig(num_depth=48, num_src=3, depth_min=lo, depth_max=hi, second_pass_ratio=2.0))
    res = run_depth(scene, two, model, tmp_path)
    made = json.loads(res.paths["made_with"].read_text())
    assert made["second_pass"] == list(ViewConfig().second_pass_percentiles) + [0.1, 0.3]
    cam = depth_io.read_cam_txt(res.paths["cam"])
    first = two.depth
    assert first.depth_min - 1e-6 <= cam.depth_min < cam.depth_max <= first.depth_max + 1e-6
    assert cam.depth_max - cam.depth_min < first.depth_max - first.depth_min
    pred = depth_io.read_pfm(res.paths["depth"])
    gt_full = synthetic_scene.depth(name)
    sy, sx = gt_full.shape[0] // pred.shape[0], gt_full.shape[1] // pred.shape[1]
    gt = gt_full[sy // 2::sy, sx // 2::sx][: pred.shape[0], : pred.shape[1]]
    ok = (gt > cam.depth_min) & (gt < cam.depth_max)
    assert np.median(np.abs(pred[ok] - gt[ok]) / gt[ok]) < 0.02
