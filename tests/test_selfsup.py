"""Self-supervised fine-tuning on a COLMAP project (train.selfsup): the photometric error is lowest
at the true depth (exact renders), a few steps reduce it, and `fastmvs train --colmap` writes
weights that `depth` loads."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch

from fastmvs_cli.network import FastMVSNet
from fastmvs_cli.train.dataset import MVSTrainDataset, load_synthetic_scene
from fastmvs_cli.photometric import photometric_error
from fastmvs_cli.train.selfsup import load_colmap_project, self_supervised_loss
from fastmvs_cli.train.trainer import Trainer, model_settings

from train_scenes import SMALL, write_synthetic

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("selfsup") / "scene_a", size=(256, 192), n=4)


def test_photometric_error_is_lowest_at_the_true_depth(scene_dir):
    """Exact renders: warping the sources through the GT depth (at the input size) matches the
    reference best, and the error grows steadily with a depth 1 and 2 % off either way (a pixel
    centre or pose convention off would move the minimum away from the truth)."""
    ds = MVSTrainDataset([load_synthetic_scene(scene_dir)], SMALL, augment=False)
    factors = (0.98, 0.99, 1.0, 1.01, 1.02)
    for k in range(3):
        s = ds[k]
        images, K, T = s["images"][None], s["K"][None], s["cam_from_world"][None]
        gt = s["depth_gt"][None]  # [1, 1, 128, 128]
        runs = [photometric_error(images, K, T, torch.where(gt > 0, gt * f, gt), 0.85) for f in factors]
        both = gt > 0
        for _, ok in runs:
            both &= ok
        assert both.float().mean() > 0.5
        e = [float(err[both].mean()) for err, _ in runs]
        assert e[0] > e[1] > e[2] < e[3] < e[4], e
        assert e[2] < 0.7 * min(e[0], e[4]), e


def test_colmap_project_loads_as_self_supervised_samples(scene_dir, tmp_path):
    vs = load_colmap_project(scene_dir, tmp_path / "ws", SMALL)
    assert vs.self_supervised and vs.num_views == 4 and vs.image_size == (256, 192)
    assert all(len(r) >= 2 for r in vs.ranked_sources)
    ds = MVSTrainDataset([vs], SMALL)
    s = ds[0]
    assert bool(s["self_supervised"]) and s["images"].shape == (3, 3, 128, 128) and float(s["depth_gt"].max()) == 0
    dmin, interval = vs.fixed_range[ds.item_of(0)[1]]
    assert np.allclose(s["depth_values"].numpy(), dmin + interval * np.arange(48), rtol=1e-5)


def test_self_supervised_steps_reduce_the_photometric_loss(scene_dir, tmp_path):
    cfg = dataclasses.replace(SMALL, stage1_epochs=0.0, max_steps=12, lr=5e-4)
    ds = MVSTrainDataset([load_colmap_project(scene_dir, tmp_path / "ws", cfg)], cfg, augment=False)
    batch = {k: torch.stack([ds[i][k] for i in range(4)]) for k in ds[0]}

    def loss(model):
        m = copy.deepcopy(model)
        m.train()  # batch statistics, as the supervised test (a fresh model's running ones are not yet estimated)
        with torch.no_grad():
            out = m(batch["images"], batch["K"], batch["cam_from_world"], batch["depth_values"])
            return self_supervised_loss(out, batch["images"], batch["K"], batch["cam_from_world"], cfg)[1]["loss"]

    torch.manual_seed(1)
    model = FastMVSNet(model_settings(cfg))
    before = loss(model)
    trainer = Trainer(model, ds, cfg, tmp_path / "run")
    trainer.run()
    after = loss(trainer.model)
    assert after < 0.8 * before, (before, after)


def test_train_colmap_command_writes_weights_that_load(scene_dir, tmp_path):
    from typer.testing import CliRunner

    from fastmvs_cli.cli import app
    from fastmvs_cli.weights import load_model

    out = tmp_path / "run"
    res = CliRunner().invoke(app, ["train", "--colmap", str(scene_dir), "--out", str(out), "--size", "128x128",
                                   "--max-steps", "2", "--threads", "1", "--bn-samples", "2", "--stage1-epochs", "0"])
    assert res.exit_code == 0, res.output
    model, _ = load_model(out / "fastmvsnet.safetensors", "cpu")
    assert isinstance(model, FastMVSNet)
    log = (out / "train_log.jsonl").read_text()
    assert "photo_refined" in log
    # no --init and only --colmap data: fine-tuned from the default weights, not from a random start
    default, _ = load_model(None, "cpu")
    a, b = model.state_dict(), default.state_dict()
    convs = [k for k in a if k.endswith(".weight") and a[k].dim() == 4]
    rel = np.mean([float((a[k] - b[k]).norm() / b[k].norm()) for k in convs])
    assert rel < 0.2, rel


def test_a_batch_mixing_both_kinds_gets_both_losses(scene_dir, tmp_path):
    """batch_loss on [a GT sample, a self-supervised sample]: the mean of each one's own loss."""
    from fastmvs_cli.train.trainer import batch_loss

    cfg = dataclasses.replace(SMALL, num_views=3)
    sup = MVSTrainDataset([load_synthetic_scene(scene_dir)], cfg, augment=False)[0]
    selfsup = MVSTrainDataset([load_colmap_project(scene_dir, tmp_path / "ws", cfg)], cfg, augment=False)[0]
    batch = {k: torch.stack([sup[k], selfsup[k]]) for k in sup}
    torch.manual_seed(2)
    model = FastMVSNet(model_settings(cfg)).train()
    with torch.no_grad():
        out = model(batch["images"], batch["K"], batch["cam_from_world"], batch["depth_values"])
        mixed, parts = batch_loss(out, batch, cfg, stage=2)
        alone = []
        for i in range(2):
            sub = {k: v[i:i + 1] for k, v in batch.items()}
            alone.append(float(batch_loss({k: v[i:i + 1] for k, v in out.items()}, sub, cfg, stage=2)[0]))
    assert float(mixed) == pytest.approx(0.5 * (alone[0] + alone[1]), rel=1e-5)
    assert {"prop", "refined", "photo_prop", "photo_refined"} <= set(parts) and parts["loss"] == pytest.approx(float(mixed))
