"""Weights: the official checkpoint loads strictly with every key used; our safetensors + JSON format
round-trips exactly; missing, corrupt, foreign and code-carrying files give one-line WeightsErrors."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import pytest
import torch

from fastmvs_cli import config
from fastmvs_cli.config import OFFICIAL_SETTINGS, ModelSettings
from fastmvs_cli.errors import FastMVSError, WeightsError
from fastmvs_cli.network import FastMVSNet
from fastmvs_cli.weights import OFFICIAL_UNUSED_PREFIXES, load_model, map_official_state, save_weights
from shared_data import OFFICIAL, need


def _inputs(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    v, size = 2, 128
    images = torch.rand(1, v, 3, size, size, generator=g) * 255
    K = torch.tensor([[160.0, 0, 64], [0, 160.0, 64], [0, 0, 1]]).expand(1, v, 3, 3).clone()
    cams = torch.eye(4).expand(1, v, 4, 4).clone()
    cams[0, 1, 0, 3] = -0.5
    return images, K, cams, torch.linspace(5.0, 9.0, 16)[None]


def _random_model(settings=ModelSettings(), seed=0) -> FastMVSNet:
    torch.manual_seed(seed)
    model = FastMVSNet(settings)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.running_mean.normal_()
                m.running_var.uniform_(0.5, 2)
                m.num_batches_tracked.fill_(7)
    return model.eval()


@need(OFFICIAL)
def test_official_checkpoint_loads_strictly_with_every_key_mapped():
    path = OFFICIAL
    model, settings = load_model(path, "cpu")
    assert settings == OFFICIAL_SETTINGS
    raw = torch.load(path, map_location="cpu", weights_only=True)["model"]
    assert len(raw) == 221
    dropped = [k for k in raw if k[len("module."):].startswith(OFFICIAL_UNUSED_PREFIXES)]
    assert len(dropped) == 24                          # upnet.conv1.{0,1} and upnet.conv2.{0,1}: 4 x 6 entries
    assert sum(raw[k].numel() for k in dropped if raw[k].is_floating_point() and "running" not in k
               and "num_batches" not in k) == 20_896
    ours = model.state_dict()
    mapped = map_official_state(raw)
    assert set(mapped) == set(ours) and len(ours) == 221 - 24
    for k, v in mapped.items():
        assert torch.equal(ours[k], v), k
    assert sum(p.numel() for p in model.parameters()) == 455_472 - 20_896


@need(OFFICIAL)
def test_official_checkpoint_with_extra_or_missing_key_fails(tmp_path):
    raw = torch.load(OFFICIAL, map_location="cpu", weights_only=True)
    extra = dict(raw["model"])
    extra["module.upnet.conv4.weight"] = torch.zeros(3)
    torch.save({"model": extra}, tmp_path / "extra.pth")
    with pytest.raises(WeightsError, match="unexpected.*upnet.conv4|propagation.conv4"):
        load_model(tmp_path / "extra.pth")
    missing = dict(raw["model"])
    del missing["module.flow_img_conv.conv2.2.weight"]
    torch.save({"model": missing}, tmp_path / "missing.pth")
    with pytest.raises(WeightsError, match="missing.*flow_img_conv.conv2.2.weight"):
        load_model(tmp_path / "missing.pth")


@pytest.mark.parametrize("settings", [ModelSettings(), ModelSettings(input_norm="per_image", bn_mode="train",
                                                                     train_num_depth=96)])
def test_our_format_round_trip(tmp_path, settings):
    model = _random_model(settings)
    path = save_weights(model, settings, tmp_path / "w" / "mine")
    assert path == tmp_path / "w" / "mine.safetensors" and path.is_file()
    assert json.loads(path.with_suffix(".json").read_text())["bn_mode"] == settings.bn_mode
    loaded, got = load_model(path, "cpu")
    assert got == settings
    for k, v in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k
    with torch.inference_mode():
        a = model(*_inputs())
        b = loaded(*_inputs())
    for key in ("prob_volume", "refined_depth", "confidence"):
        assert torch.equal(a[key], b[key]), key
    # the JSON path names the same weights
    assert load_model(path.with_suffix(".json"))[1] == settings


def test_missing_files(tmp_path, monkeypatch):
    with pytest.raises(WeightsError, match="not found"):
        load_model(tmp_path / "nope.pth")
    path = save_weights(_random_model(), ModelSettings(), tmp_path / "w.safetensors")
    path.with_suffix(".json").unlink()
    with pytest.raises(WeightsError, match="settings file missing"):
        load_model(path)
    monkeypatch.setattr(config, "DEFAULT_WEIGHTS", tmp_path / "weights" / "fastmvsnet.safetensors")
    with pytest.raises(WeightsError, match="pass --weights"):
        load_model(None)


def test_default_weights_are_used_when_present(tmp_path, monkeypatch):
    default = tmp_path / "weights" / "fastmvsnet.safetensors"
    save_weights(_random_model(seed=4), ModelSettings(source="test"), default)
    monkeypatch.setattr(config, "DEFAULT_WEIGHTS", default)
    _, settings = load_model(None)
    assert settings.source == "test"


def test_corrupt_files(tmp_path):
    path = save_weights(_random_model(), ModelSettings(), tmp_path / "w.safetensors")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])                 # truncated
    with pytest.raises(WeightsError, match="not a readable safetensors"):
        load_model(path)
    path.write_bytes(b"\x00" * 100)
    with pytest.raises(WeightsError, match="not a readable safetensors"):
        load_model(path)
    path.with_suffix(".json").write_text("{not json")
    with pytest.raises(WeightsError, match="not valid JSON"):
        load_model(path)
    (tmp_path / "junk.pth").write_bytes(b"PK\x03\x04 definitely not a checkpoint" * 10)
    with pytest.raises(WeightsError, match="checkpoint"):
        load_model(tmp_path / "junk.pth")


@need(OFFICIAL)
def test_truncated_official_checkpoint(tmp_path):
    (tmp_path / "cut.pth").write_bytes(OFFICIAL.read_bytes()[:200_000])
    with pytest.raises(WeightsError, match="corrupt"):
        load_model(tmp_path / "cut.pth")


def test_wrong_architecture(tmp_path):
    from safetensors.torch import save_file

    other = {"features.0.weight": torch.zeros(8, 3, 3, 3), "classifier.weight": torch.zeros(10, 8)}
    save_file(other, str(tmp_path / "other.safetensors"))
    (tmp_path / "other.json").write_text(json.dumps({"arch": config.FASTMVSNET_ARCH}))
    with pytest.raises(WeightsError, match="not Fast-MVSNet weights"):
        load_model(tmp_path / "other.safetensors")
    (tmp_path / "other.json").write_text(json.dumps({"arch": "mvsnet-v0"}))
    with pytest.raises(WeightsError, match="architecture 'mvsnet-v0'"):
        load_model(tmp_path / "other.safetensors")
    # right names, wrong shapes
    state = {k: v.clone() for k, v in _random_model().state_dict().items()}
    state["coarse_vol_conv.conv0_1.conv.weight"] = torch.zeros(16, 32, 3, 3, 3)
    save_file(state, str(tmp_path / "shape.safetensors"))
    (tmp_path / "shape.json").write_text(json.dumps({"arch": config.FASTMVSNET_ARCH}))
    with pytest.raises(WeightsError, match="conv0_1.conv.weight has shape"):
        load_model(tmp_path / "shape.safetensors")
    # a plain state dict of some other network in a .pth
    torch.save({"model": other}, tmp_path / "other.pth")
    with pytest.raises(WeightsError, match="not Fast-MVSNet weights"):
        load_model(tmp_path / "other.pth")


class _Payload:
    """Unpickling this would run code that writes a marker file."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (exec, (f"open({str(self.marker)!r}, 'w').write('ran')",))


@pytest.mark.parametrize("legacy", [False, True])
def test_pickled_code_is_refused_without_running(tmp_path, legacy):
    marker = tmp_path / "marker"
    path = tmp_path / "evil.pth"
    state = {"module.coarse_img_conv.conv0.0.conv.weight": torch.zeros(8, 3, 3, 3)}
    torch.save({"model": state, "extra": _Payload(marker)}, path, _use_new_zipfile_serialization=not legacy)
    with pytest.raises(WeightsError, match="refused.*exec"):
        load_model(path)
    assert not marker.exists()
    # the payload really does run when unpickled without protection
    if not legacy:
        raw = tmp_path / "raw.pkl"
        raw.write_bytes(pickle.dumps(_Payload(marker), protocol=2))
        with pytest.raises(WeightsError):
            load_model(raw)
        assert not marker.exists()
        pickle.loads(raw.read_bytes())
        assert marker.exists()


def test_load_estimator_sets_the_precision_per_source(tmp_path):
    """--precision auto: bfloat16 for ours on a CPU with bfloat16 units (the official checkpoint:
    the next test); a bad value fails before any file is read. The precision is the estimator's
    (its NetworkRun), not an attribute of the network module."""
    from fastmvs_cli.devices import cpu_has_bf16_units
    from fastmvs_cli.estimator import load_estimator
    from fastmvs_cli.weights import weights_id

    ours = tmp_path / "w.safetensors"
    save_weights(FastMVSNet(ModelSettings()), ModelSettings(), ours)
    est = load_estimator(ours, "cpu", precision="auto")
    assert est.precision == (torch.bfloat16 if cpu_has_bf16_units() else torch.float32)
    assert est.weights_id == weights_id(ours) and est.weights_file == ours
    assert not hasattr(est.model, "precision") and not hasattr(est.model, "scratch")
    assert load_estimator(ours, "cpu", precision="float32").precision == torch.float32
    with pytest.raises(FastMVSError, match="--precision 'fp8'"):
        load_estimator(tmp_path / "missing.safetensors", "cpu", precision="fp8")


@need(OFFICIAL)
def test_official_checkpoint_runs_in_float32_by_default():
    """--precision auto keeps the official checkpoint in float32 (its golden outputs are float32)."""
    from fastmvs_cli.estimator import load_estimator

    official = load_estimator(OFFICIAL, "cpu", precision="auto")
    assert official.settings.source == "official" and official.precision == torch.float32
