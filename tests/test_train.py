"""Training: data (synthetic layout, MVSNet DTU layout), loss, optimizer groups, steps, exact resume."""

from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from fastmvs_cli.geometry import quarter_turn
from fastmvs_cli.network import FastMVSNet
from fastmvs_cli.train.dataset import (MVSTrainDataset, TrainDataError, gt_at_input, load_dtu_training,
                                       load_synthetic_scene, read_pair_txt)
from fastmvs_cli.train.loss import fastmvs_loss, interval_l1, valid_mask
from fastmvs_cli.train.trainer import Trainer, model_settings, param_groups
from fastmvs_cli.views import mvsnet_score

from train_scenes import SMALL, default_poses, render, write_dtu_layout, write_synthetic

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    return write_synthetic(tmp_path_factory.mktemp("syn") / "scene_a", size=(256, 192), n=4)


def _model(seed: int = 0) -> FastMVSNet:
    torch.manual_seed(seed)
    return FastMVSNet(model_settings(SMALL))


# -- data ----------------------------------------------------------------------------------------


def test_synthetic_sample_geometry_matches_a_fresh_render(scene_dir):
    """After random resize + crop, the sample's K, image and GT depth agree with rendering at that K."""
    vs = load_synthetic_scene(scene_dir)
    # sources best first by the MVSNet score (peak at 5 degrees, wider above): here the order of
    # the score of the triangulation angle at the scene's centre
    centres = [np.linalg.inv(T)[:3, 3] for T in default_poses(4)]
    x = np.array([0.0, 0.0, 3.5])
    for r in range(4):
        ang = []
        for j in range(4):
            a, b = x - centres[r], x - centres[j]
            ang.append(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))
        expected = sorted((j for j in range(4) if j != r), key=lambda j: -mvsnet_score(np.array(ang[j])))
        assert vs.ranked_sources[r] == expected
    cfg = dataclasses.replace(SMALL, scale_jitter=0.5, exposure_jitter=0.0, noise_sigma=0.0)
    ds = MVSTrainDataset([vs], cfg)
    for k in range(3):
        s = ds[k]
        assert s["images"].shape == (3, 3, 128, 128) and s["depth_gt"].shape == (1, 128, 128)
        K = s["K"][0].double().numpy()
        T = s["cam_from_world"][0].double().numpy()
        img, depth = render(K, T, 128, 128, seed=0)
        gt = s["depth_gt"][0].numpy()
        both = (gt > 0) & (depth > 0)
        assert both.mean() > 0.9
        rel = np.abs(gt[both] - depth[both]) / depth[both]
        assert np.median(rel) < 1e-4 and np.mean(rel < 1e-3) > 0.95  # exact but at box edges
        a = s["images"][0].numpy().transpose(1, 2, 0).reshape(-1)
        b = img.astype(np.float32).reshape(-1)
        assert np.corrcoef(a, b)[0, 1] > 0.9  # same picture (resampling blur only)
        dv = s["depth_values"].numpy()
        assert dv.shape == (48,) and np.allclose(np.diff(dv), float(s["depth_interval"]), rtol=1e-4)
        assert dv[0] < 3.0 * 0.96 and dv[-1] > 4.0 * 1.04  # GT 3..4 inside the range with margins


def test_turned_samples_match_a_render_with_the_rolled_camera(scene_dir):
    """rotate_fraction: images, GT and every view's camera turned by quarters stay one exact scene."""
    vs = load_synthetic_scene(scene_dir)
    cfg = dataclasses.replace(SMALL, width=192, height=128, scale_jitter=0.5, exposure_jitter=0.0, noise_sigma=0.0,
                              rotate_fraction=1.0)
    ds = MVSTrainDataset([vs], cfg)
    rolls = set()
    for k in range(8):
        s = ds[k]
        assert s["images"].shape == (3, 3, 128, 192) and s["depth_gt"].shape == (1, 128, 192)
        for v in (0, 2):  # the reference and a source
            K = s["K"][v].double().numpy()
            T = s["cam_from_world"][v].double().numpy()
            img, depth = render(K, T, 128, 192, seed=0)
            a = s["images"][v].numpy().transpose(1, 2, 0).reshape(-1)
            assert np.corrcoef(a, img.astype(np.float32).reshape(-1))[0, 1] > 0.9
            if v == 0:
                gt = s["depth_gt"][0].numpy()
                both = (gt > 0) & (depth > 0)
                assert both.mean() > 0.9
                assert np.median(np.abs(gt[both] - depth[both]) / depth[both]) < 1e-4
        # which way the image's x axis points in the world: the roll of the reference camera
        rolls.add(tuple(np.round(s["cam_from_world"][0, 0, :3].numpy() @ vs.cam_from_world[ds.item_of(k)[1]][:3, :3].T, 3)))
    assert len(rolls) >= 2  # turned by different quarters
    K0 = np.array([[100.0, 0.0, 90.0], [0.0, 110.0, 60.0], [0.0, 0.0, 1.0]])
    K, T = K0, np.eye(4)
    for q in range(4):  # a 200 x 120 image turned four times: the same camera again
        K, T = quarter_turn(K, T, (120, 200)[q % 2])
        assert K[1, 0] == 0 and K[0, 1] == 0 and K[2, 2] == 1
    assert np.allclose(K, K0) and np.allclose(T, np.eye(4))


def test_upsampled_training_crops_are_warned_about(scene_dir, caplog):
    vs = load_synthetic_scene(scene_dir)  # 256x192 images
    native = dataclasses.replace(SMALL, width=256, height=192, rotate_fraction=0.0)
    with caplog.at_level("WARNING", logger="fastmvs"):
        MVSTrainDataset([vs], native)
        MVSTrainDataset([vs], SMALL)  # 128x128, turned or not: downsampled
    assert not caplog.records
    with caplog.at_level("WARNING", logger="fastmvs"):
        MVSTrainDataset([vs], dataclasses.replace(native, rotate_fraction=0.5))  # turned crop 192x256: 1.33x
    assert len(caplog.records) == 1 and "upsampled 1.33x" in caplog.records[0].getMessage()


def test_gt_at_input_picks_the_pixel_under_each_centre():
    d = np.arange(16, dtype=np.float32).reshape(4, 4)
    # GT at 1/4 of the native size, input = native resized x0.5, cropped by (1, 0)
    out = gt_at_input(d, 0.25, 0.5, 0.5, 1, 0, 2, 2)
    # input pixel (0, 0): centre (1.5, 0.5) -> native (3, 1) -> GT (0.75, 0.25) -> d[0, 0]
    # input pixel (1, 1): centre (2.5, 1.5) -> native (5, 3) -> GT (1.25, 0.75) -> d[0, 1]
    assert out.tolist() == [[0.0, 1.0], [0.0, 1.0]]


def test_stream_is_deterministic_and_visits_every_view(scene_dir):
    vs = load_synthetic_scene(scene_dir)
    ds = MVSTrainDataset([vs], SMALL)
    assert sorted(ds.item_of(k)[1] for k in range(4)) == [0, 1, 2, 3]  # one epoch = each reference once
    a, b = ds[5], ds[5]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(ds[4]["images"], ds[8]["images"])


def test_dtu_layout_loader(tmp_path):
    root, K, poses = write_dtu_layout(tmp_path / "dtu", scans=(1, 65), n=4, size=(256, 192),
                                      depth_min=2.0, interval=0.025)
    assert read_pair_txt(root / "Cameras" / "pair.txt")[0] == [1, 2, 3]
    cfg = dataclasses.replace(SMALL, scale_jitter=0.0, exposure_jitter=0.0, noise_sigma=0.0)
    scans = load_dtu_training(root, cfg)
    assert [s.name for s in scans] == ["scan1_train"]  # scan65 is never trained on
    vs = scans[0]
    assert np.allclose(vs.K[0], K) and vs.depth_scale == 0.25  # train cams are at 1/4: scaled to the images
    ds = MVSTrainDataset(scans, cfg, lights=cfg.dtu_lights[:2])
    assert len(ds) == 4 * 2  # views x lights
    s = ds[0]
    dv = s["depth_values"].numpy()
    assert dv[0] == pytest.approx(2.0) and dv[1] - dv[0] == pytest.approx(0.025 * 4.24, rel=1e-5)
    # GT (rendered at 1/4 size) nearest-upsampled to the input agrees with the plane depths
    Ks = s["K"][0].double().numpy()
    _, depth = render(Ks, s["cam_from_world"][0].double().numpy(), 128, 128, seed=1)
    gt = s["depth_gt"][0].numpy()
    both = (gt > 0) & (depth > 0)
    assert both.mean() > 0.9 and np.mean(np.abs(gt[both] - depth[both]) < 0.01) > 0.9
    with pytest.raises(TrainDataError, match="pair.txt"):
        load_dtu_training(tmp_path / "nothing_here", cfg)


# -- loss and optimizer --------------------------------------------------------------------------


def test_loss_in_intervals_on_valid_gt_only():
    dv = torch.arange(8, dtype=torch.float32)[None] * 0.5 + 1.0  # d_min 1, interval 0.5, D 8 -> valid (1.5, 4.0]
    gt = torch.tensor([[[[1.4, 2.0], [4.0, 4.2]]]])
    assert valid_mask(gt, dv).tolist() == [[[[False, True], [True, False]]]]
    pred = torch.tensor([[[[9.0, 2.5], [3.0, 9.0]]]])
    loss, n = interval_l1(pred, gt, dv)
    assert n == 2 and float(loss) == pytest.approx((0.5 / 0.5 + 1.0 / 0.5) / 2)
    # GT at full size is resized (nearest, pixel under the centre) to each output
    gt_full = torch.full((1, 1, 8, 8), 2.0)
    out = {"propagated_depth": torch.full((1, 1, 2, 2), 2.5), "refined_depth": torch.full((1, 1, 4, 4), 2.25)}
    l1, p1 = fastmvs_loss(out, gt_full, dv, stage=1)
    l2, p2 = fastmvs_loss(out, gt_full, dv, stage=2)
    assert float(l1) == pytest.approx(1.0) and float(l2) == pytest.approx(1.5) and "refined" not in p1


def test_weight_decay_on_conv_weights_only():
    model = _model()
    decay, other = param_groups(model, 1e-3)
    n_decay = sum(p.numel() for p in decay["params"])
    names = {id(p): n for n, p in model.named_parameters()}
    assert all(names[id(p)].endswith("conv.weight") or ".conv" in names[id(p)] for p in decay["params"])
    assert all("bn." in names[id(p)] or names[id(p)].endswith("bias") for p in other["params"])
    assert n_decay + sum(p.numel() for p in other["params"]) == sum(p.numel() for p in model.parameters())
    assert decay["weight_decay"] == 1e-3 and other["weight_decay"] == 0.0


# -- training ------------------------------------------------------------------------------------


def _batch_loss(model, batch, stage=2) -> float:
    m = copy.deepcopy(model)
    m.train()
    with torch.no_grad():
        out = m(batch["images"], batch["K"], batch["cam_from_world"], batch["depth_values"])
        return float(fastmvs_loss(out, batch["depth_gt"], batch["depth_values"], stage)[0])


def test_training_steps_reduce_the_loss(scene_dir, tmp_path):
    cfg = dataclasses.replace(SMALL, stage1_epochs=0.0, max_steps=12)
    ds = MVSTrainDataset([load_synthetic_scene(scene_dir)], cfg, augment=False)
    batch = {k: torch.stack([ds[i][k] for i in range(4)]) for k in ds[0]}
    model = _model(1)
    before = _batch_loss(model, batch)
    trainer = Trainer(model, ds, cfg, tmp_path / "run")
    trainer.run()
    after = _batch_loss(trainer.model, batch)
    assert after < 0.7 * before, (before, after)
    lines = [json.loads(x) for x in (tmp_path / "run" / "train_log.jsonl").read_text().splitlines()]
    steps = [x for x in lines if "loss" in x]
    assert steps[-1]["step"] == 12 and steps[-1]["samples_per_s"] > 0 and steps[-1]["stage"] == 2
    assert any(x.get("event") == "checkpoint" for x in lines)


def test_resume_gives_the_same_next_step(scene_dir, tmp_path):
    """Train 3 steps, checkpoint; step 4 from the live trainer == step 4 from a fresh one resumed."""
    cfg = dataclasses.replace(SMALL, accumulate=2, stage1_epochs=0.5, max_steps=3, epoch_samples=4)
    ds = MVSTrainDataset([load_synthetic_scene(scene_dir)], cfg)
    a = Trainer(_model(5), ds, cfg, tmp_path / "run")
    a.run()  # ends with a checkpoint at step 3 (stage 2 from step 1 on: stage1 = 2 samples)
    ra = a.train_step()
    b = Trainer(_model(99), ds, cfg, tmp_path / "run")
    b.load_checkpoint()
    assert b.state.step == 3 and b.state.samples == 6
    rb = b.train_step()
    assert ra.parts["loss"] == rb.parts["loss"] and ra.stage == rb.stage == 2
    pa, pb = a.model.state_dict(), b.model.state_dict()
    assert all(torch.equal(pa[k], pb[k]) for k in pa)
    assert a.optimizer.param_groups[0]["lr"] == b.optimizer.param_groups[0]["lr"]


def test_lr_schedule_and_stages():
    cfg = dataclasses.replace(SMALL, epoch_samples=10, accumulate=2, stage1_epochs=4)
    t = Trainer.__new__(Trainer)
    t.config, t.dataset = cfg, range(10)
    assert t.lr_factor(9) == 1.0 and t.lr_factor(10) == pytest.approx(0.9) and t.lr_factor(20) == pytest.approx(0.81)
    assert t.stage_at(19) == 1 and t.stage_at(20) == 2


def test_train_command_writes_weights_that_depth_loads(scene_dir, tmp_path):
    from typer.testing import CliRunner

    from fastmvs_cli.cli import app
    from fastmvs_cli.weights import load_model

    data = tmp_path / "scenes"
    data.mkdir()
    (data / "scene_a").symlink_to(scene_dir, target_is_directory=True)
    out = tmp_path / "run"
    runner = CliRunner()
    args = ["train", "--synthetic", str(data), "--out", str(out), "--size", "128x128", "--max-steps", "2",
            "--threads", "1", "--device", "cpu", "--stage1-epochs", "0", "--bn-samples", "0"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    weights = out / "fastmvsnet.safetensors"
    assert weights.is_file() and (out / "fastmvsnet.json").is_file() and (out / "checkpoint.pt").is_file()
    model, settings = load_model(weights, "cpu")
    assert settings.input_norm == "per_image" and settings.source == "fastmvs" and settings.train_num_depth == 48
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)
    assert all(torch.equal(model.state_dict()[k], v) for k, v in ckpt["model"].items())
    # a second call resumes (2 steps done of 2: nothing more to do) and keeps the step count
    res = runner.invoke(app, args)
    assert res.exit_code == 0 and "resumed at step 2" in res.output, res.output
    # and `fastmvs depth` runs with them
    res = runner.invoke(app, ["depth", str(scene_dir), "--view", "view_01.png", "--weights", str(weights),
                              "--output", str(tmp_path / "ws"), "--num-src", "2", "--device", "cpu",
                              "--depth-min", "2.5", "--depth-max", "4.5", "--num-depth", "48"])
    assert res.exit_code == 0, res.output
    d = depth_io_read(tmp_path / "ws" / "depth" / "view_01.pfm")
    assert d.shape == (96, 128) and np.isfinite(d).all()


def test_init_starts_a_new_run_from_our_weights_only(scene_dir, tmp_path):
    from typer.testing import CliRunner

    from fastmvs_cli.cli import app
    from fastmvs_cli.weights import load_model

    data = tmp_path / "scenes"
    data.mkdir()
    (data / "scene_a").symlink_to(scene_dir, target_is_directory=True)
    base = ["train", "--synthetic", str(data), "--size", "128x128", "--threads", "1", "--device", "cpu",
            "--stage1-epochs", "0", "--bn-samples", "0"]
    runner = CliRunner()
    res = runner.invoke(app, base + ["--out", str(tmp_path / "a"), "--max-steps", "2"])
    assert res.exit_code == 0, res.output
    src = tmp_path / "a" / "fastmvsnet.safetensors"
    # zero steps from --init: the new run's weights are the source's, at step 0 of a fresh schedule
    res = runner.invoke(app, base + ["--out", str(tmp_path / "b"), "--max-steps", "0", "--init", str(src)])
    assert res.exit_code == 0, res.output
    a, _ = load_model(src, "cpu")
    b, _ = load_model(tmp_path / "b" / "fastmvsnet.safetensors", "cpu")
    assert all(torch.equal(v, b.state_dict()[k]) for k, v in a.state_dict().items())
    assert torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)["step"] == 0
    fresh = runner.invoke(app, base + ["--out", str(tmp_path / "c"), "--max-steps", "0"])
    assert fresh.exit_code == 0
    c, _ = load_model(tmp_path / "c" / "fastmvsnet.safetensors", "cpu")
    assert not all(torch.equal(v, c.state_dict()[k]) for k, v in a.state_dict().items())
    # the official checkpoint (or any non-safetensors file) is refused with one line, nothing written
    fake = tmp_path / "pretrained.pth"
    fake.write_bytes(b"not used")
    res = runner.invoke(app, base + ["--out", str(tmp_path / "d"), "--max-steps", "1", "--init", str(fake)])
    assert res.exit_code != 0 and not (tmp_path / "d" / "fastmvsnet.safetensors").exists()


def test_train_precision_is_resolved_like_inference(scene_dir, tmp_path):
    from fastmvs_cli.devices import cpu_has_bf16_units
    from fastmvs_cli.errors import FastMVSError

    ds = MVSTrainDataset([load_synthetic_scene(scene_dir)], SMALL)
    auto = Trainer(_model(), ds, SMALL, tmp_path / "a", "cpu")
    assert auto.network_run.precision == (torch.bfloat16 if cpu_has_bf16_units() else torch.float32)
    fp32 = Trainer(_model(), ds, dataclasses.replace(SMALL, precision="float32"), tmp_path / "b", "cpu")
    assert fp32.network_run.precision == torch.float32
    with pytest.raises(FastMVSError, match="float16 needs a CUDA"):
        Trainer(_model(), ds, dataclasses.replace(SMALL, precision="float16"), tmp_path / "c", "cpu")


def depth_io_read(path):
    from fastmvs_cli.depth_io import read_pfm

    return read_pfm(path)


def test_synthetic_scenes_are_generated_on_first_use_and_cached(tmp_path):
    from fastmvs_cli.train.dataset import SyntheticScenes

    made = []

    def maker(out_dir, seed):
        made.append(seed)
        write_synthetic(out_dir, size=(256, 192), n=4, seed=seed)

    lazy = SyntheticScenes(tmp_path / "cache", [7, 8], num_views=4, maker=maker)
    ds = MVSTrainDataset([], SMALL, lazy=lazy)
    assert len(ds) == 8 and made == []  # nothing rendered before it is needed
    for k in range(8):
        assert ds[k]["images"].shape == (3, 3, 128, 128)
    assert sorted(made) == [7, 8]  # each scene rendered once, then read from the cache
    assert sorted(p.name for p in (tmp_path / "cache").iterdir()) == ["scene_000007", "scene_000008"]
    again = MVSTrainDataset([], SMALL, lazy=SyntheticScenes(tmp_path / "cache", [7, 8], 4, maker=maker))
    assert torch.equal(again[3]["images"], ds[3]["images"]) and sorted(made) == [7, 8]


def test_bn_recalibration_averages_the_batch_statistics(scene_dir):
    from fastmvs_cli.train.trainer import recalibrate_bn

    ds = MVSTrainDataset([load_synthetic_scene(scene_dir)], SMALL)
    model = _model(2)
    block = next(m for m in model.modules() if hasattr(m, "bn") and isinstance(m.bn, torch.nn.BatchNorm2d))
    means = []
    hook = block.bn.register_forward_hook(lambda m, i, o: means.append(i[0].mean(dim=(0, 2, 3))))
    recalibrate_bn(model, ds, range(3), torch.device("cpu"))
    hook.remove()
    # the first block runs once per forward (the 3 views as one batch): its running mean is the
    # plain average of the 3 batch means
    assert len(means) == 3
    assert torch.allclose(block.bn.running_mean, torch.stack(means).mean(0), atol=1e-5)
    assert block.bn.momentum == 0.1 and not model.training
