"""The depth stage's spatial propagation (fastmvs_cli.spatial_propagation) on a rendered project
with exact depth: its grey photometric error is photometric.photometric_error's on grey images (the
choice's colour one on the colour images), a patch of wrong depth inside right depth is repaired
from its surroundings, the right depth stays, and the depth stage records it in made_with (and
leaves it out with --no-spatial-propagation)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from fastmvs_cli.config import SpatialPropagationConfig
from fastmvs_cli.depth_choice import GREY, SSIM_WEIGHT, ViewPhotometry, view_inputs
from fastmvs_cli.photometric import photometric_error
from fastmvs_cli.spatial_propagation import propagate, shifted
from fastmvs_cli.depth_io import read_pfm

FASTMVS = Path(sys.executable).parent / "fastmvs"


@pytest.fixture(scope="module")
def rendered(rendered_view):
    """conftest's rendered_view: (project, scene, plan, gt)."""
    return rendered_view


def test_shifted_moves_and_repeats_the_border():
    a = torch.arange(12.0).view(1, 1, 3, 4)
    assert shifted(a, 0, 1)[0, 0].tolist() == [[0, 0, 1, 2], [4, 4, 5, 6], [8, 8, 9, 10]]  # out[y, x] = a[y, x - 1]
    assert shifted(a, -1, 0)[0, 0].tolist() == [[4, 5, 6, 7], [8, 9, 10, 11], [8, 9, 10, 11]]
    assert shifted(a, 2, -2)[0, 0].tolist() == [[2, 3, 3, 3], [2, 3, 3, 3], [2, 3, 3, 3]]


@pytest.mark.parametrize("grey", [True, False])
def test_view_photometry_is_the_photometric_error(rendered, grey):
    """depth_choice.ViewPhotometry (the propagation's grey error, the choice's colour one) is
    photometric_error's of the grey or colour images."""
    _, scene, plan, gt = rendered
    inputs = view_inputs(scene, plan, gt.shape)
    images, K, T = inputs
    if grey:  # three equal channels: the grey error
        images = (images * torch.tensor(GREY)[None, None, :, None, None]).sum(2, keepdim=True).expand_as(images)
    d = torch.from_numpy(gt)[None, None]
    for depth in (d, d * 1.03):
        ref, seen = photometric_error(images, K, T, depth, SSIM_WEIGHT)
        ours = ViewPhotometry(inputs, grey=grey).error(depth)
        assert seen.any()
        np.testing.assert_allclose(ours[seen[0, 0]].numpy(), ref[seen].numpy(), atol=2e-4)  # float rounding of the warp
        assert (ours[~seen[0, 0]] == 1.0).all()


def test_a_wrong_patch_is_repaired_from_its_surroundings(rendered):
    _, scene, plan, gt = rendered
    h, w = gt.shape
    square = np.zeros_like(gt, bool)
    square[h // 2 - 10:h // 2 + 10, w // 2 - 10:w // 2 + 10] = True  # 20 px: 8 + 4 + 2 reach its centre
    assert (gt[square] > 0).all()
    wrong = np.where(square, gt * 1.05, gt).astype(np.float32)
    conf = np.where(square, 0.2, 0.9).astype(np.float32)
    maps = {"refined_depth": wrong, "confidence": conf, "coarse_depth": np.zeros((16, 20), np.float32)}
    out, share = propagate(view_inputs(scene, plan, gt.shape), maps, SpatialPropagationConfig())
    rel = np.abs(out["refined_depth"] - gt) / np.maximum(gt, 1e-6)
    obj = gt > 0
    assert np.mean(rel[square] < 0.01) > 0.9  # repaired: before, none within 1 %
    # the right depth mostly stays (where the sources see it badly, occluded in both, a neighbour's may win)
    assert np.mean(rel[obj & ~square] < 0.01) > 0.93  # 94.7 % when written
    fixed = square & (rel < 0.01)
    assert np.mean(out["confidence"][fixed] == 0.9) > 0.9  # a depth brings its confidence
    assert 0 < share < 1 and out["coarse_depth"] is maps["coarse_depth"]


def test_the_depth_stage_records_it_and_can_leave_it_out(rendered, tmp_path):
    project, _, _, _ = rendered
    view = "000001.png"
    runs = {}
    for flag in ("--spatial-propagation", "--no-spatial-propagation"):
        ws = tmp_path / flag
        subprocess.run([FASTMVS, "depth", str(project.path), "--view", view, "-o", str(ws), "--max-size", "320",
                        "--num-depth", "32", "--device", "cpu", flag], check=True, capture_output=True)
        runs[flag] = (json.loads((ws / "depth" / "000001.made_with.json").read_text()),
                      read_pfm(ws / "depth" / "000001.pfm"))
    made, depth = runs["--spatial-propagation"]
    made_off, depth_off = runs["--no-spatial-propagation"]
    sp = SpatialPropagationConfig()
    assert made["spatial_propagation"] == {"sweeps": [list(s) for s in sp.sweeps], "window": sp.window,
                                           "margin": sp.margin}
    assert "spatial_propagation" not in made_off
    gt = project.depth(view)[1::2, 1::2]
    ok = gt > 0
    within = {k: np.mean(np.abs(d[ok] - gt[ok]) < 0.01 * gt[ok]) for k, d in (("on", depth), ("off", depth_off))}
    assert within["on"] > within["off"], within


@pytest.mark.parametrize("bad", [{"window": 4}, {"window": 0}, {"margin": 1.0}, {"sweeps": ((0,),)}, {"sweeps": ((),)},
                                 {"sweeps": ((2.5,),)}])
def test_bad_settings_are_refused_by_name(rendered, bad):
    from fastmvs_cli.errors import ConfigError

    _, scene, plan, gt = rendered
    field = next(iter(bad))
    maps = {"refined_depth": gt, "confidence": np.ones_like(gt)}
    with pytest.raises(ConfigError, match=f"spatial propagation {field}"):
        propagate(view_inputs(scene, plan, gt.shape), maps, SpatialPropagationConfig(**bad))
