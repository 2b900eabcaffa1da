"""`fastmvs depth`: parity with the reference network end to end through the CLI, its files, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from fastmvs_cli import depth_io
from fastmvs_cli.cli import app
from shared_data import DTU, GOLDEN_SMALL, OFFICIAL, any_weights, need

runner = CliRunner()
#: What the golden run reads from ../shared (the mark of every test that uses it).
GOLDEN_RUN = need(DTU, GOLDEN_SMALL, OFFICIAL)

# --pad crop: the golden input is the reference's 640x448 centre crop of DTU's 640x480; --gn-steps 1: the
# reference's one Gauss-Newton step and nothing after the network
GOLDEN_ARGS = ["--view", "000010.jpg", "--max-size", "640", "--pad", "crop", "--gn-steps", "1", "--no-spatial-propagation",
               "--num-depth", "48",
               "--depth-min", "425", "--depth-interval", "10.65",
               "--sources", "000012.jpg,000009.jpg,000000.jpg,000013.jpg"]


@pytest.fixture(scope="module")
def golden_run(tmp_path_factory):
    """`fastmvs depth` on DTU view 000010 with the golden settings and the official checkpoint
    (for tests marked GOLDEN_RUN)."""
    out = tmp_path_factory.mktemp("dtu_ws")
    res = runner.invoke(app, ["depth", str(DTU), *GOLDEN_ARGS, "--weights", str(OFFICIAL), "--output", str(out),
                              "--device", "cpu", "--save-stages"])
    assert res.exit_code == 0, res.output
    return out / "depth", np.load(GOLDEN_SMALL)


@GOLDEN_RUN
def test_cli_refined_depth_equals_golden(golden_run):
    depth_dir, g = golden_run
    d = depth_io.read_pfm(depth_dir / "000010.pfm")
    assert d.shape == g["refined_depth"].shape == (224, 320)
    err = np.abs(d - g["refined_depth"])
    assert (err < 0.05).mean() >= 0.99, f"only {(err < 0.05).mean():.4f} of pixels within 0.05 mm"
    assert np.median(err) < 1e-3


@GOLDEN_RUN
def test_cli_stages_match_golden(golden_run):
    depth_dir, g = golden_run
    prop = depth_io.read_pfm(depth_dir / "000010.propagated.pfm")
    coarse = depth_io.read_pfm(depth_dir / "000010.coarse.pfm")
    # The CLI path differs from the golden input only by DTU's dropped skew (-2.5e-4 px): stay close.
    assert np.abs(prop - g["propagated_depth"]).max() < 0.05
    assert np.abs(coarse - g["coarse_depth"]).max() < 0.05


@GOLDEN_RUN
def test_cli_files(golden_run):
    depth_dir, g = golden_run
    conf = depth_io.read_pfm(depth_dir / "000010.conf.pfm")
    assert conf.shape == (224, 320) and 0 <= conf.min() and conf.max() <= 1.0 + 1e-6
    cam = depth_io.read_cam_txt(depth_dir / "000010_cam.txt")
    # K at the depth map's resolution = golden K at input resolution / 2 (skew dropped).
    K = g["intrinsics"][0].astype(np.float64)
    np.testing.assert_allclose(cam.K[[0, 1, 0, 1], [0, 1, 2, 2]], K[[0, 1, 0, 1], [0, 1, 2, 2]] / 2, rtol=1e-6)
    np.testing.assert_allclose(cam.cam_from_world, g["extrinsics"][0], atol=1e-3)
    assert (cam.depth_min, cam.num_depth) == (425.0, 48)
    assert cam.depth_interval == pytest.approx(10.65) and cam.depth_max == pytest.approx(925.55)
    import cv2

    png = cv2.imread(str(depth_dir / "000010.png"))
    assert png.shape == (224, 640, 3)
    assert not [p for p in depth_dir.iterdir() if p.name.startswith(".")], "temporary files left behind"


def _one_line_error(res) -> str:
    assert res.exit_code != 0
    lines = [ln for ln in res.output.strip().splitlines() if ln.strip()]
    assert "Traceback" not in res.output
    assert lines and "error" in lines[0].lower(), res.output
    return " ".join(lines)


@pytest.mark.parametrize("args, expect", [
    (["--view", "nope.jpg"], "no view"),
    (["--view", "000001.png", "--depth-min", "5", "--depth-max", "4"], "depth"),
    (["--view", "000001.png", "--depth-min", "-5", "--depth-max", "4"], "depth"),
    (["--view", "000001.png", "--max-size", "40"], "64"),
    (["--view", "000001.png", "--num-depth", "50"], "multiple of 8"),
])
def test_bad_view_options(tmp_path, synthetic_scene, args, expect):
    res = runner.invoke(app, ["depth", str(synthetic_scene.path), *args, "--output", str(tmp_path),
                              "--weights", str(any_weights())])
    assert expect in _one_line_error(res)
    assert not (tmp_path / "depth").exists() or not any((tmp_path / "depth").iterdir())


def test_bad_weights(tmp_path, synthetic_scene):
    bad = tmp_path / "w.pth"
    bad.write_bytes(b"not a checkpoint")
    for w in (bad, tmp_path / "missing.safetensors"):
        res = runner.invoke(app, ["depth", str(synthetic_scene.path), "--view", "000001.png", "--output",
                                  str(tmp_path / "ws"), "--weights", str(w), "--max-size", "320"])
        assert str(w.name) in _one_line_error(res)
