"""Fast-MVSNet network: stage-by-stage parity with the reference (golden files), geometry of the
cost volume and the Gauss-Newton step on an exact synthetic plane, propagation taps, feature reuse,
differentiability, BN/normalisation settings and input checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fastmvs_cli.config import ModelSettings, NetworkTuning
from fastmvs_cli.errors import ViewError
from fastmvs_cli.geometry import pad_hwc, sample, sample_hwc
from fastmvs_cli.network import FastMVSNet, FeatureSet, NetworkRun
from fastmvs_cli.network.cost_volume import variance_cost_volume
from fastmvs_cli.network.gauss_newton import gauss_newton_step, jacobian_taps
from fastmvs_cli.network.parallel import map_chunks
from fastmvs_cli.network.propagation import propagate, soft_argmax, two_bin_confidence
from shared_data import GOLDEN_SMALL, OFFICIAL, need

FEATURES_SMALL = GOLDEN_SMALL.with_name(GOLDEN_SMALL.stem + "_features.npz")


def golden_inputs(g) -> tuple[torch.Tensor, ...]:
    """The golden input tensors as FastMVSNet.forward takes them (batch of one)."""
    d = int(g["num_depth"])
    depth_values = float(g["depth_start"]) + torch.arange(d, dtype=torch.float32) * float(g["depth_interval"])
    return (torch.from_numpy(g["imgs"])[None], torch.from_numpy(g["intrinsics"])[None],
            torch.from_numpy(g["extrinsics"])[None], depth_values[None])


@pytest.fixture(scope="module")
def golden_run():
    """(golden arrays, official model, its outputs on the golden small input); for tests marked
    ``need(GOLDEN_SMALL, OFFICIAL)``."""
    from fastmvs_cli.weights import load_model

    g = dict(np.load(GOLDEN_SMALL))
    model, _ = load_model(OFFICIAL, "cpu")
    with torch.inference_mode():
        out = model(*golden_inputs(g))
    return g, model, {k: v[0].numpy() for k, v in out.items()}


@need(GOLDEN_SMALL, OFFICIAL, FEATURES_SMALL)
def test_golden_features(golden_run):
    g, model, _ = golden_run
    f = np.load(FEATURES_SMALL)
    with torch.inference_mode():
        fs = model.extract_features(golden_inputs(g)[0])
    for key, ours in (("coarse_feat_conv2", fs.coarse), ("gn_feat_conv1", fs.gn_conv1), ("gn_feat_conv2", fs.gn_conv2)):
        ref = f[key]
        err = np.abs(ours[0].numpy() - ref).max()
        assert err <= 1e-4 * np.abs(ref).max(), f"{key}: max |diff| {err:.3g} vs scale {np.abs(ref).max():.3g}"


@need(GOLDEN_SMALL, OFFICIAL)
def test_golden_stages(golden_run):
    """README tolerances: prob_volume 1e-4; every depth stage up to propagated_depth within 0.01 mm
    (here: 99.5 % within 0.005 mm, max 0.02 mm, see below); refined_depth >= 99.5 % within 0.01 mm
    and median diff < 1e-3 mm."""
    g, _, out = golden_run
    assert out["prob_volume"].shape == g["prob_volume"].shape
    assert np.abs(out["prob_volume"] - g["prob_volume"]).max() < 1e-4
    # The README's max |diff| < 0.01 mm holds on the Xeon (AMX) it was made on; on an AMD EPYC the
    # convolutions round differently (prob_volume still within 4.4e-5 of 1e-4), and the soft argmax
    # over 559-907 mm turns that into up to 0.0106 mm on 10 of 4,480 coarse pixels. So: 99.5 % of
    # pixels within 0.005 mm and none beyond 0.02 mm (a wrong plane or warp is off by > 1 mm).
    for key in ("coarse_depth", "coarse_depth_up", "propagated_depth"):
        diff = np.abs(out[key][0] - g[key])
        assert diff.max() < 0.02 and (diff < 0.005).mean() >= 0.995, (
            f"{key}: max |diff| {diff.max():.4f} mm, {(diff < 0.005).mean():.4%} within 0.005 mm")
    for key in ("coarse_prob_lowres", "coarse_prob", "prop_weights"):
        ours = out[key][0] if out[key].shape[0] == 1 else out[key]
        assert np.abs(ours - g[key]).max() < 1e-4, key
    assert np.abs(out["prop_logits"] - g["prop_logits"]).max() < 1e-3
    diff = np.abs(out["refined_depth"][0] - g["refined_depth"])
    assert (diff < 0.01).mean() >= 0.995, f"{(diff < 0.01).mean():.4%} within 0.01 mm"
    assert np.median(diff) < 1e-3
    # confidence: coarse_prob bilinearly upsampled to the refined resolution
    conf = out["confidence"][0]
    assert conf.shape == g["refined_depth"].shape
    up = torch.nn.functional.interpolate(torch.from_numpy(g["coarse_prob"])[None, None], scale_factor=2,
                                         mode="bilinear", align_corners=False)[0, 0].numpy()
    assert np.abs(conf - up).max() < 1e-4


# ---------------------------------------------------------------------------------------------
# Exact synthetic geometry: a textured fronto-parallel plane z = Z0 seen by a few cameras.

Z0 = 10.0


def _look_cameras(offsets) -> torch.Tensor:
    """cam_from_world for cameras at the given x/y offsets, looking at the plane centre."""
    mats = []
    target = np.array([0.0, 0.0, Z0])
    for ox, oy in offsets:
        c = np.array([ox, oy, 0.0])
        z = (target - c) / np.linalg.norm(target - c)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = -R @ c
        mats.append(T)
    return torch.tensor(np.stack(mats), dtype=torch.float32)[None]


def _render_plane_features(K: torch.Tensor, cams: torch.Tensor, h: int, w: int, channels: int = 6,
                           max_freq: float = 1.2) -> torch.Tensor:
    """Smooth features of the world point seen at each pixel centre: f_c = sin(a_c X + b_c Y + phi_c).

    K: [1, V, 3, 3]; cams: [1, V, 4, 4] -> [1, V, C, h, w] (channels-last memory is not needed)."""
    rng = np.random.default_rng(0)
    freq = torch.tensor(rng.uniform(-max_freq, max_freq, size=(channels, 2)), dtype=torch.float64)
    phase = torch.tensor(rng.uniform(0, 2 * math.pi, size=channels), dtype=torch.float64)
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64) + 0.5, torch.arange(w, dtype=torch.float64) + 0.5,
                          indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)]).reshape(3, -1)
    maps = []
    for i in range(cams.shape[1]):
        T = cams[0, i].double()
        R, t = T[:3, :3], T[:3, 3]
        ray = R.T @ (torch.linalg.inv(K[0, i].double()) @ pix)          # world direction
        centre = -R.T @ t
        s = (Z0 - centre[2]) / ray[2]
        xyz = centre[:, None] + ray * s
        f = torch.sin(freq @ xyz[:2] + phase[:, None])                    # [C, h*w]
        maps.append(f.reshape(channels, h, w))
    return torch.stack(maps)[None].float()


def _plane_setup(h: int, w: int, f: float):
    K = torch.tensor([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]], dtype=torch.float32).expand(1, 4, 3, 3).clone()
    cams = _look_cameras([(0.0, 0.0), (1.0, 0.0), (-0.8, 0.3), (0.2, -0.9)])
    return K, cams


def test_cost_volume_minimum_at_true_depth():
    h4, w4 = 32, 48
    K, cams = _plane_setup(h4, w4, f=40.0)
    feats = _render_plane_features(K, cams, h4, w4)
    k0 = 11
    depth_values = (Z0 + (torch.arange(24, dtype=torch.float32) - k0) * 0.15)[None]
    cost = variance_cost_volume(feats[:, 0], feats[:, 1:], K, cams, depth_values, chunk_points=500)
    assert cost.shape == (1, 6, 24, h4 // 2, w4 // 2)
    total = cost.sum(1)[0]                                                # [D, h8, w8]
    argmin = total.argmin(0)
    inner = argmin[2:-2, 2:-2]                                            # samples every view sees
    assert (inner == k0).float().mean() >= 0.95
    assert total[k0, 2:-2, 2:-2].median() < 0.02 * total[:, 2:-2, 2:-2].median()


def test_gauss_newton_step_moves_towards_true_depth():
    h, w = 48, 64
    K, cams = _plane_setup(h, w, f=60.0)
    feats = _render_plane_features(K, cams, h, w, max_freq=0.4).permute(0, 1, 3, 4, 2)   # [1, V, h, w, C]
    true = torch.full((1, 1, h, w), Z0)
    start = true + 0.04 * torch.sign(torch.randn(1, 1, h, w, generator=torch.Generator().manual_seed(0)))
    refined = gauss_newton_step(start, feats[:, 0], feats[:, 1:], K, cams, chunk_points=700)
    err0 = (start - true).abs()[0, 0, 4:-4, 4:-4]
    err1 = (refined - true).abs()[0, 0, 4:-4, 4:-4]
    assert (err1 < err0).float().mean() >= 0.9
    assert err1.median() < 0.1 * err0.median()
    # started at the truth it stays there (up to the bilinear interpolation error of the features)
    tables = [pad_hwc(f) for f in feats[:, 1:].unbind(1)]          # the other accepted form
    again = gauss_newton_step(true, feats[:, 0], tables, K, cams)
    assert ((again - true).abs()[0, 0, 4:-4, 4:-4] < 0.01).float().mean() >= 0.99


def test_more_gauss_newton_steps_go_on_from_where_the_last_stopped():
    """steps=k is the step applied k times with the same features, and a start too far for one
    step (0.2 off a plane at depth 10) gets there with more (measured: median error 0.0036 after
    one step, 0.00095 after three)."""
    h, w = 48, 64
    K, cams = _plane_setup(h, w, f=60.0)
    feats = _render_plane_features(K, cams, h, w, max_freq=0.4).permute(0, 1, 3, 4, 2)   # [1, V, h, w, C]
    true = torch.full((1, 1, h, w), Z0)
    start = true + 0.2 * torch.sign(torch.randn(1, 1, h, w, generator=torch.Generator().manual_seed(0)))
    one = gauss_newton_step(start, feats[:, 0], feats[:, 1:], K, cams)
    two = gauss_newton_step(one, feats[:, 0], feats[:, 1:], K, cams)
    assert torch.equal(gauss_newton_step(start, feats[:, 0], feats[:, 1:], K, cams, steps=2), two)
    three = gauss_newton_step(start, feats[:, 0], feats[:, 1:], K, cams, steps=3)
    err1, err3 = ((d - true).abs()[0, 0, 4:-4, 4:-4] for d in (one, three))
    assert err3.median() < 0.4 * err1.median()
    assert (err3 < 0.002).float().mean() > 0.7 > 0.2 > (err1 < 0.002).float().mean()   # measured 0.76, 0.13


def test_sample_hwc_matches_grid_sample():
    g = torch.Generator().manual_seed(1)
    img = torch.randn(2, 16, 9, 13, generator=g, dtype=torch.float64)
    uv = torch.rand(2, 2, 3000, generator=g, dtype=torch.float64) * torch.tensor([19.0, 15.0]).view(1, 2, 1) - 3
    uv[0, :, :4] = torch.tensor([[1e9, -1e9, float("nan"), float("inf")], [0.5, 0.5, 0.5, 0.5]], dtype=torch.float64)
    ref = sample(img, uv.unsqueeze(-1))[..., 0].transpose(1, 2)
    ours = sample_hwc(img.permute(0, 2, 3, 1).contiguous(), uv)
    assert torch.allclose(ours, torch.nan_to_num(ref, nan=0.0), atol=1e-12)


def test_jacobian_taps_are_central_differences_of_bilinear_samples():
    g = torch.Generator().manual_seed(2)
    h, w, c = 11, 14, 8
    img = torch.randn(2, h, w, c, generator=g, dtype=torch.float64)
    uv = torch.rand(2, 2, 500, generator=g, dtype=torch.float64) * torch.tensor([w + 4.0, h + 4.0]).view(1, 2, 1) - 2
    duv = torch.randn(2, 2, 500, generator=g, dtype=torch.float64)
    index, weight = jacobian_taps(uv, duv, h, w)
    jac = torch.nn.functional.embedding_bag(index, pad_hwc(img).reshape(-1, c), per_sample_weights=weight,
                                            mode="sum").view(2, 500, c)
    ex, ey = torch.tensor([1.0, 0.0]).view(1, 2, 1), torch.tensor([0.0, 1.0]).view(1, 2, 1)
    du = (sample_hwc(img, uv + ex) - sample_hwc(img, uv - ex)) / 2
    dv = (sample_hwc(img, uv + ey) - sample_hwc(img, uv - ey)) / 2
    expect = du * duv[:, 0, :, None] + dv * duv[:, 1, :, None]
    assert torch.allclose(jac, expect, atol=1e-12)


def test_map_chunks_keeps_order_and_inference_mode():
    def work(i):
        t = torch.full((3,), float(i))
        return i, torch.is_inference_mode_enabled(), t.is_inference(), torch.get_num_threads()

    with torch.inference_mode():
        out = map_chunks(work, list(range(7)), workers=2)
    assert [o[0] for o in out] == list(range(7))
    assert all(o[1] and o[2] for o in out)
    assert all(o[3] == 1 for o in out)                   # workers run their ops single-threaded
    with torch.enable_grad():                            # recording gradients: sequential, in this thread
        assert [o[0] for o in map_chunks(work, [0, 1], workers=2)] == [0, 1]
    before = torch.get_num_threads()
    with torch.inference_mode():                         # nested calls run inline (no deadlock)
        nested = map_chunks(lambda i: map_chunks(lambda j: i * 10 + j, [0, 1, 2], workers=2), [1, 2, 3], workers=2)
    assert nested == [[10, 11, 12], [20, 21, 22], [30, 31, 32]]
    assert torch.get_num_threads() == before


def test_propagation_taps_and_soft_argmax():
    depth = torch.arange(12, dtype=torch.float32).view(1, 1, 3, 4)
    for c in range(9):
        weights = torch.zeros(1, 9, 3, 4)
        weights[:, c] = 1
        dy, dx = c // 3 - 1, c % 3 - 1
        rows = (torch.arange(3) + dy).clamp(0, 2)
        cols = (torch.arange(4) + dx).clamp(0, 3)
        expect = depth[0, 0][rows][:, cols]
        assert torch.equal(propagate(depth, weights)[0, 0], expect), c
    dv = torch.tensor([[1.0, 2.0, 3.0, 4.0]])
    prob = torch.zeros(1, 4, 1, 2)
    prob[0, 1:3, 0, 0] = 0.5                      # between bins 1 and 2
    prob[0, 3, 0, 1] = 1.0                        # exactly bin 3
    depth = soft_argmax(prob, dv)
    assert torch.allclose(depth[0, 0, 0], torch.tensor([2.5, 4.0]))
    conf = two_bin_confidence(prob, depth, dv)
    assert torch.allclose(conf[0, 0, 0], torch.tensor([1.0, 2.0]))  # an integer index counts its bin twice


def _tiny_inputs(seed: int = 0, v: int = 3, size: int = 128, d: int = 8):
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(1, v, 3, size, size, generator=g) * 255
    K = torch.tensor([[100.0, 0, size / 2], [0, 100.0, size / 2], [0, 0, 1]]).expand(1, v, 3, 3).clone()
    cams = _look_cameras([(0.4 * i, 0.1 * i) for i in range(v)])
    depth_values = torch.linspace(8.0, 12.0, d)[None]
    return images, K, cams, depth_values


def _random_model(settings: ModelSettings = ModelSettings(), seed: int = 0) -> FastMVSNet:
    torch.manual_seed(seed)
    model = FastMVSNet(settings)
    with torch.no_grad():  # non-trivial running statistics
        for m in model.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    return model.eval()


def test_features_computed_once_and_reused():
    model = _random_model()
    images, K, cams, dv = _tiny_inputs()
    with torch.inference_mode():
        full = model(images, K, cams, dv)
        per_image = [model.extract_features(images[:, i:i + 1]) for i in range(images.shape[1])]
        # a different view order in the cache, then selected back into ref-first order
        cached = FeatureSet.cat(per_image[::-1]).select([2, 1, 0])
        again = model.forward_from_features(images[:, 0], cached, K, cams, dv)
    for key in ("prob_volume", "propagated_depth", "refined_depth", "confidence"):
        assert torch.equal(full[key], again[key]), key
    assert full["refined_depth"].shape == (1, 1, 64, 64)
    assert full["confidence"].shape == (1, 1, 64, 64)
    assert full["coarse_depth"].shape == (1, 1, 16, 16)


def test_differentiable_end_to_end_in_train_mode():
    model = _random_model().train()
    images, K, cams, dv = _tiny_inputs(seed=3)
    out = model(images, K, cams, dv)
    loss = out["refined_depth"].mean() + out["propagated_depth"].mean() + out["coarse_depth"].mean()
    loss.backward()
    for name in ("coarse_img_conv", "coarse_vol_conv", "propagation", "flow_img_conv"):
        grads = [p.grad for n, p in model.named_parameters() if n.startswith(name)]
        assert all(gr is not None and torch.isfinite(gr).all() for gr in grads), name
        assert sum(float(gr.abs().sum()) for gr in grads) > 0, f"no gradient reaches {name}"


def test_bn_train_mode_and_per_image_normalisation():
    settings = ModelSettings(input_norm="per_image", bn_mode="train")
    model = _random_model(settings)
    images, K, cams, dv = _tiny_inputs(seed=5)
    with torch.inference_mode():
        a = model(images, K, cams, dv)["refined_depth"]
        for m in model.modules():  # batch statistics: the running statistics do not matter
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.running_mean.add_(3.0)
        b = model(images * 0.5 + 20, K, cams, dv)["refined_depth"]   # per-image normalisation undoes gain/offset
    assert torch.allclose(a, b, atol=1e-3 * float(dv.max()))
    raw = _random_model()
    with torch.inference_mode():
        c = raw(images, K, cams, dv)["refined_depth"]
        d = raw(images * 0.5 + 20, K, cams, dv)["refined_depth"]
    assert not torch.allclose(c, d)     # raw input with running statistics is not invariant


def test_input_checks():
    model = _random_model()
    images, K, cams, dv = _tiny_inputs()
    with pytest.raises(ViewError, match="multiples of 64"):
        model(images[..., :96], K, cams, dv)
    with pytest.raises(ViewError, match="multiple of 8"):
        model(images, K, cams, dv[:, :6])
    with pytest.raises(ViewError, match="increase"):
        model(images, K, cams, dv.flip(1))
    with pytest.raises(ValueError, match="K must be"):
        model(images, K[:, :2], cams, dv)
    with pytest.raises(ViewError, match="source view"):
        model(images[:, :1], K[:, :1], cams[:, :1], dv)


#: Refined depth on CUDA vs the golden float32 CPU output (mm): (median |diff| below, share within 1 mm
#: above). float32 convolutions on CUDA may run in TF32 (torch's default for cuDNN), so no precision
#: is bitwise the reference there; each must match it as closely as bfloat16 does on the CPU.
CUDA_PARITY = {"float32": (0.05, 0.98), "bfloat16": (0.05, 0.97), "float16": (0.05, 0.98)}


@pytest.mark.skipif(not torch.cuda.is_available(), reason="a CUDA check; no CUDA device here")
@pytest.mark.parametrize("precision", list(CUDA_PARITY))
@need(GOLDEN_SMALL, OFFICIAL)
def test_precisions_on_cuda_match_golden(golden_run, precision):
    g, model, out = golden_run
    model = model.cuda()
    try:
        with torch.inference_mode():
            res = model(*(t.cuda() for t in golden_inputs(g)), run=NetworkRun(precision=getattr(torch, precision)))
    finally:
        model.cpu()
    diff = np.abs(res["refined_depth"][0, 0].float().cpu().numpy() - g["refined_depth"])
    median, within = CUDA_PARITY[precision]
    assert np.median(diff) < median and (diff < 1.0).mean() > within, (np.median(diff), (diff < 1.0).mean())


def test_tuning_does_not_change_results():
    model = _random_model()
    images, K, cams, dv = _tiny_inputs(seed=7)
    small_chunks = NetworkRun(tuning=NetworkTuning(cost_chunk_points=100, gn_chunk_points=200))
    with torch.inference_mode():
        a, b = model(images, K, cams, dv), model(images, K, cams, dv, run=small_chunks)
    assert torch.allclose(a["refined_depth"], b["refined_depth"], atol=1e-4)
    assert torch.allclose(a["prob_volume"], b["prob_volume"], atol=1e-6)


# -- the fused CPU kernels (network/kernels.c) against the pure-torch code ------------------------

def _torch_path(monkeypatch):
    monkeypatch.setenv("FASTMVS_KERNELS", "0")


def test_fused_kernels_build_and_load(tmp_path, monkeypatch):
    import shutil

    from fastmvs_cli.network import kernels

    cc = shutil.which("cc") or shutil.which("gcc")
    if not cc:
        pytest.skip("no C compiler on PATH: fastmvs runs its pure-torch code here")
    monkeypatch.setenv("FASTMVS_CACHE", str(tmp_path))       # a build from nothing
    path = kernels.build()
    assert path.parent == tmp_path and path.is_file()
    assert kernels.build() == path                            # cached: not rebuilt
    assert kernels.library() is not None


@pytest.mark.parametrize("seed", [0, 1])
def test_fused_cost_volume_matches_torch(monkeypatch, seed):
    g = torch.Generator().manual_seed(seed)
    h4, w4 = 24, 40
    K, cams = _plane_setup(h4, w4, f=30.0)
    feats = torch.randn(1, 4, 32, h4, w4, generator=g)
    feats = feats.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3)      # channels-last memory
    depth_values = (Z0 + torch.linspace(-3.0, 3.0, 16))[None]    # far enough to leave the images
    with torch.inference_mode():
        fused = variance_cost_volume(feats[:, 0], feats[:, 1:], K, cams, depth_values)
        _torch_path(monkeypatch)
        ref = variance_cost_volume(feats[:, 0], feats[:, 1:], K, cams, depth_values)
    assert fused.shape == ref.shape == (1, 32, 16, h4 // 2, w4 // 2)
    assert torch.allclose(fused, ref, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("steps", [1, 3])
def test_fused_gauss_newton_matches_torch(monkeypatch, steps):
    from fastmvs_cli.network.gauss_newton import gauss_newton_fused, gn_feature_map

    g = torch.Generator().manual_seed(3)
    h, w = 32, 48
    K, cams = _plane_setup(h, w, f=45.0)
    conv1 = torch.randn(1, 4, 16, h, w, generator=g)
    conv2 = torch.randn(1, 4, 32, h // 2, w // 2, generator=g)
    depth = Z0 + 0.3 * torch.randn(1, 1, h, w, generator=g)
    with torch.inference_mode():
        fused = gauss_newton_fused(depth, conv1, conv2, K, cams, steps=steps)
        maps = [gn_feature_map(conv1[:, i], conv2[:, i]) for i in range(4)]      # [1, h, w, 48] each
        _torch_path(monkeypatch)
        ref = gauss_newton_step(depth, maps[0], torch.stack(maps[1:], 1), K, cams, steps=steps)
    moved = (ref - depth).abs() > 1e-4
    assert moved.float().mean() > 0.3                  # the step really changes the depth
    close = (fused - ref).abs() < 1e-3 * (ref - depth).abs().clamp(min=1e-3)
    assert close.float().mean() > 0.995                # the rest: accept/reject near-ties


def test_fused_and_torch_network_agree(monkeypatch):
    model = _random_model()
    images, K, cams, dv = _tiny_inputs(seed=11)
    three = NetworkRun(gn_steps=3)
    with torch.inference_mode():
        fused, fused3 = model(images, K, cams, dv), model(images, K, cams, dv, run=three)
        _torch_path(monkeypatch)
        ref, ref3 = model(images, K, cams, dv), model(images, K, cams, dv, run=three)
    assert torch.allclose(fused["prob_volume"], ref["prob_volume"], atol=1e-5)
    for a, b in ((fused, ref), (fused3, ref3)):
        diff = (a["refined_depth"] - b["refined_depth"]).abs()
        assert (diff < 1e-3).float().mean() > 0.995
    # the run's steps reach the refinement (and only it)
    assert torch.equal(fused3["propagated_depth"], fused["propagated_depth"])
    assert ((fused3["refined_depth"] - fused["refined_depth"]).abs() > 1e-4).float().mean() > 0.05


def test_precision_choice():
    from fastmvs_cli.devices import cpu_has_bf16_units, resolve_precision
    from fastmvs_cli.errors import FastMVSError

    cpu = torch.device("cpu")
    assert resolve_precision("float32", cpu) == torch.float32
    assert resolve_precision("bfloat16", cpu) == torch.bfloat16
    assert resolve_precision("auto", cpu, "official") == torch.float32      # parity with the golden outputs
    assert resolve_precision("auto", cpu) == (torch.bfloat16 if cpu_has_bf16_units() else torch.float32)
    with pytest.raises(FastMVSError, match="float16 needs a CUDA"):
        resolve_precision("float16", cpu)
    with pytest.raises(FastMVSError, match="unknown"):
        resolve_precision("fp8", cpu)


@pytest.mark.slow
@need(GOLDEN_SMALL, OFFICIAL)
def test_bfloat16_keeps_accuracy_on_golden(golden_run):
    """bfloat16 convolutions on the CPU: not bitwise the reference, but the same depth to well
    under a millimetre almost everywhere (measured on all 49 DTU views: median error vs the
    triangulated points 0.4216 vs 0.4209 mm in float32)."""
    g, model, out = golden_run
    with torch.inference_mode():
        bf = model(*golden_inputs(g), run=NetworkRun(precision=torch.bfloat16))
    diff = np.abs(bf["refined_depth"][0, 0].float().numpy() - g["refined_depth"])
    assert np.median(diff) < 0.05 and (diff < 1.0).mean() > 0.97


def test_scratch_buffers_change_no_result():
    from fastmvs_cli.network.fastmvsnet import Scratch

    model = _random_model()
    images, K, cams, dv = _tiny_inputs(seed=5)
    other_images, _, _, _ = _tiny_inputs(seed=6)
    with torch.inference_mode():
        plain = model(images, K, cams, dv)
        run = NetworkRun(scratch=Scratch())
        model(other_images, K, cams, dv, run=run)     # fills the buffers with another view's data
        again = model(images, K, cams, dv, run=run)
    for k in ("prob_volume", "refined_depth", "confidence"):
        assert torch.equal(plain[k], again[k]), k


@pytest.mark.parametrize("shape, cout, bias, channels_last, sliced", [
    ((1, 8, 16, 8, 10), 1, False, True, True),     # the regulariser's last layer (one output channel)
    ((1, 16, 8, 6, 10), 16, True, True, True),     # a volume PyTorch gives its native kernel
    ((2, 4, 5, 7, 9), 3, True, False, True),       # batch 2, odd sizes, plain NCDHW memory
    ((1, 32, 48, 16, 20), 8, False, True, False),  # large enough for oneDNN: F.conv3d itself
])
def test_conv3d_as_depth_slices_equals_conv3d_values_and_gradients(shape, cout, bias, channels_last, sliced):
    from fastmvs_cli.network.layers import conv3d, takes_depth_slices
    import torch.nn.functional as F

    g = torch.Generator().manual_seed(3)
    x = torch.randn(*shape, generator=g)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last_3d)
    w = torch.randn(cout, shape[1], 3, 3, 3, generator=g) * 0.2
    b = torch.randn(cout, generator=g) if bias else None
    assert takes_depth_slices(x, w) is sliced
    results = []
    for fn in (F.conv3d, conv3d):
        xx, ww = x.clone().requires_grad_(), w.clone().requires_grad_()
        bb = b.clone().requires_grad_() if bias else None
        y = fn(xx, ww, bb, 1, 1)
        (y * torch.linspace(-1, 1, y.numel()).view(y.shape)).sum().backward()
        results.append([y.detach(), xx.grad, ww.grad] + ([bb.grad] if bias else []))
    assert results[1][0].shape == (shape[0], cout) + shape[2:]
    for want, got in zip(*results):  # float32 sums in another order: tolerance on the tensor's scale
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5 * max(1.0, float(want.abs().max())))
