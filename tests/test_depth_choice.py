"""The depth stage's per-pixel choice between two depth maps (fastmvs_cli.depth_choice) on a
rendered project with exact depth: the photometric error of the true depth is lower than that of a
wrong one, so a patch of wrong depth in one candidate is taken from the other."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import fastmvs_cli as fm
from fastmvs_cli.depth_choice import ViewPhotometry, choose_depth, photometric_cost, view_inputs


@pytest.fixture(scope="module")
def rendered(rendered_view):
    """(scene, plan, gt) of conftest's rendered_view."""
    return rendered_view[1:]


def _patched(gt: np.ndarray, factor: float) -> tuple[np.ndarray, np.ndarray]:
    """gt with a square of its object pixels scaled by ``factor``; -> (depth, the square's mask)."""
    h, w = gt.shape
    square = np.zeros_like(gt, bool)
    square[h // 2 - 16:h // 2 + 16, w // 2 - 16:w // 2 + 16] = True
    return np.where(square, gt * factor, gt).astype(np.float32), square


def test_true_depth_has_the_lower_photometric_cost(rendered):
    scene, plan, gt = rendered
    inputs = view_inputs(scene, plan, gt.shape)
    assert inputs[0].shape == (1, len(plan.views), 3, *gt.shape)
    wrong, square = _patched(gt, 1.04)
    photo = ViewPhotometry(inputs)
    true_cost, wrong_cost = photometric_cost(photo, gt, 5), photometric_cost(photo, wrong, 5)
    inner = cv2.erode(square.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    far = ~cv2.dilate(square.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    assert np.mean(true_cost[inner] < wrong_cost[inner]) > 0.9
    assert np.array_equal(true_cost[far], wrong_cost[far])  # the same depth elsewhere: the same cost

def test_a_wrong_patch_is_taken_from_the_other_map(rendered):
    scene, plan, gt = rendered
    wrong, square = _patched(gt, 1.04)
    conf_a, conf_b = np.full_like(gt, 0.25), np.full_like(gt, 0.75)
    maps = {"refined_depth": wrong, "confidence": conf_a, "propagated_depth": np.zeros((64, 80), np.float32)}
    out, share = choose_depth(scene, plan, maps, {"refined_depth": gt, "confidence": conf_b}, 5)
    took = out["refined_depth"] != wrong  # pixels taken from the other map (they differ only in the square)
    assert np.mean(took[square]) > 0.9 and not took[~square].any()
    near = cv2.dilate(square.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    assert 0.9 * square.mean() < share <= near.mean()  # the square, and equal depths beside it (the window)
    assert (out["confidence"][took] == 0.75).all()  # each pixel's confidence comes with its depth
    assert np.mean(out["confidence"] == 0.75) == pytest.approx(share) and set(np.unique(out["confidence"])) <= {0.25, 0.75}
    assert out["propagated_depth"] is maps["propagated_depth"]
    err_before = np.abs(wrong - gt)[square].mean()
    err_after = np.abs(out["refined_depth"] - gt)[square].mean()
    assert err_after < 0.1 * err_before


def test_with_more_candidates_each_pixel_takes_the_lowest_cost(rendered):
    """Three candidates (--adapt-choice-with both): where the first map is wrong and the second is
    wrong too (in the other direction, still better than a wrong first map), the exact third map
    wins the square; with a single other map given as a list, the same result as before."""
    scene, plan, gt = rendered
    wrong, square = _patched(gt, 1.04)
    wrong2, _ = _patched(gt, 0.98)
    conf = [np.full_like(gt, c) for c in (0.25, 0.5, 0.75)]
    maps = {"refined_depth": wrong, "confidence": conf[0]}
    others = [{"refined_depth": wrong2, "confidence": conf[1]}, {"refined_depth": gt, "confidence": conf[2]}]
    out, shares = choose_depth(scene, plan, maps, others, 5)
    assert isinstance(shares, list) and len(shares) == 2
    took_gt = out["confidence"] == 0.75
    assert np.mean(took_gt[square]) > 0.8 and shares[1] > shares[0]
    assert np.abs(out["refined_depth"] - gt)[square].mean() < 0.25 * np.abs(wrong - gt)[square].mean()
    for c, o in zip((0.5, 0.75), others):  # each pixel's depth comes with its confidence
        assert np.array_equal(out["refined_depth"][out["confidence"] == c], o["refined_depth"][out["confidence"] == c])
    one, share = choose_depth(scene, plan, maps, others[1], 5)
    listed, (share_listed,) = choose_depth(scene, plan, maps, others[1:], 5)
    assert share == share_listed and all(np.array_equal(one[k], listed[k]) for k in one)


def test_ray_actors_rebuild_the_alternative(rendered):
    """An estimator with an alternative (as --adapt makes it) travels to Ray actors whole: the
    actors' copy has the alternative's weights, whether it runs mirrored, the window and the
    candidates' size, so their made_with agrees."""
    import dataclasses

    import torch

    from fastmvs_cli.depth import candidate_size, made_with
    from fastmvs_cli.distributed.depth_actors import build_estimator, model_spec
    from fastmvs_cli.estimator import DepthEstimator
    from shared_data import any_weights

    base = fm.load_model(any_weights(), device="cpu", precision="float32")
    est = DepthEstimator(base.model, base.settings, base.device, "adapted:0", None, base.run.settings(),
                         adapted_from=base.weights_id, alternative=base, choice_window=7)
    copy = build_estimator(model_spec(est), torch.device("cpu"))
    assert copy.alternative is not None and copy.alternative.weights_id == base.weights_id
    assert copy.choice_window == 7 and copy.adapted_from == base.weights_id

    plan = rendered[1]
    assert made_with(plan, copy) == made_with(plan, est)
    assert made_with(plan, est)["choice"] == {"weights": base.weights_id, "window": 7, "margin": 0.05}
    assert "choice" not in made_with(plan, base)
    # the default of --adapt: the same weights mirrored as the alternative
    mirrored = dataclasses.replace(est, alternative=None, mirrored=True)
    est = dataclasses.replace(est, alternative=mirrored)
    copy = build_estimator(model_spec(est), torch.device("cpu"))
    assert copy.alternative.mirrored and not copy.mirrored and copy.alternative.weights_id == "adapted:0"
    assert made_with(plan, copy) == made_with(plan, est)
    assert made_with(plan, est)["choice"] == {"weights": "adapted:0", "mirrored": True, "window": 7, "margin": 0.05}
    # --adapt-choice-with both: the mirrored weights, then the base weights as its own alternative
    est = dataclasses.replace(est, alternative=dataclasses.replace(mirrored, alternative=base))
    copy = build_estimator(model_spec(est), torch.device("cpu"))
    assert [(e.weights_id, e.mirrored) for e in copy.candidates] == [("adapted:0", True), (base.weights_id, False)]
    assert made_with(plan, copy) == made_with(plan, est)
    assert made_with(plan, est)["choice"] == {"weights": "adapted:0", "mirrored": True, "window": 7, "margin": 0.05,
                                              "also": [{"weights": base.weights_id}]}
    # the other candidates at a smaller size (AdaptConfig.choice_max_size) where the view is larger
    W, H = plan.ref.camera.size
    est = dataclasses.replace(est, choice_max_size=max(W, H) // 2)
    copy = build_estimator(model_spec(est), torch.device("cpu"))
    assert copy.choice_max_size == max(W, H) // 2 and made_with(plan, copy) == made_with(plan, est)
    assert made_with(plan, est)["choice"]["size"] == list(candidate_size((W, H), max(W, H) // 2))
    assert "size" not in made_with(plan, dataclasses.replace(est, choice_max_size=max(W, H)))["choice"]


def test_view_inputs_from_the_feature_cache_equal_a_fresh_read(rendered):
    """The photometric steps' images come from the feature cache when the depth stage has one: the
    same values as read fresh, each view decoded once while it stays among the recent ones."""
    import torch

    from fastmvs_cli.depth import FeatureCache

    scene, plan, gt = rendered
    cache = FeatureCache(None, scene, capacity=len(plan.views))  # small_view needs no network
    fresh = view_inputs(scene, plan, gt.shape)
    for _ in range(2):
        cached = view_inputs(scene, plan, gt.shape, cache)
        assert all(torch.equal(a, b) for a, b in zip(fresh, cached))
    assert len(cache._small) == len(plan.views)
    first = cache.small_view(plan.ref, tuple(plan.ref.camera.size), gt.shape)
    assert first is cache.small_view(plan.ref, tuple(plan.ref.camera.size), gt.shape)  # kept, not decoded again
