"""Scene adaptation (``reconstruct --adapt``, fastmvs_cli.adapt) on a small synthetic project the
tests render: it lowers the held-out photometric loss and the depth error against the exact
ground truth, records its base weights in every made_with.json, a rerun reuses it, and a budget of
0 changes nothing."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import fastmvs_cli as fm
from fastmvs_cli import depth_io
from fastmvs_cli.adapt import ADAPT_DIR, RECORD_NAME, WEIGHTS_NAME
from fastmvs_cli.config import AdaptConfig, FuseConfig, SceneConfig, ViewConfig
from fastmvs_cli.synthetic import make_scene
from fastmvs_cli.weights import file_sha256, weights_id
from shared_data import any_weights

pytestmark = [pytest.mark.usefixtures("one_thread"), pytest.mark.slow]  # each 10 s or more with its runs

SCENE = SceneConfig(max_size=160)
VIEWS = ViewConfig(num_depth=32, num_src=2)
FUSE = FuseConfig(views=1)  # 6 small views, 2 sources each
#: A few steps on small crops, checked every 5 (the defaults are sized for real projects); a larger
#: learning rate than the default, so that 20 steps move the weights measurably.
ADAPT = AdaptConfig(max_steps=20, check_every=5, width=128, height=128, num_depth=32, lr=1e-4,
                    bn_recalibration_samples=8, holdout=0.2)


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("adapt") / "p1", kind="object", num_views=6, size=(160, 128), seed=1)


@pytest.fixture(scope="module")
def model():
    """The base weights without the depth stage's spatial propagation: these tests look at what the
    adaptation and the choice make (every pixel one network's depth); the propagation that runs
    after them has its own tests (test_spatial_propagation.py), and the CLI tests below run it."""
    return fm.load_model(any_weights(), device="cpu", precision="float32", spatial_propagation=False)


def _reconstruct(project, ws: Path, model, adapt=False):
    return fm.reconstruct(project.path, ws, model=model, scene_config=SCENE, view_config=VIEWS, fuse_config=FUSE,
                          adapt=adapt)


@pytest.fixture(scope="module")
def runs(project, model, tmp_path_factory):
    """The project reconstructed with the base weights and with --adapt (ADAPT)."""
    out = tmp_path_factory.mktemp("runs")
    return _reconstruct(project, out / "base", model), _reconstruct(project, out / "adapted", model, ADAPT)


def _relative_errors(project, ws: Path) -> np.ndarray:
    """Relative depth errors of the workspace's depth maps against the exact ground truth (pixels
    whose true depth lies in the view's depth range)."""
    rel = []
    for name in project.names:
        stem = depth_io.stem_of(name)
        depth = depth_io.read_pfm(ws / "depth" / f"{stem}.pfm")
        cam = depth_io.read_cam_txt(ws / "depth" / f"{stem}_cam.txt")
        h, w = depth.shape
        gt = project.depth(name)[1::2, 1::2][:h, :w]  # half resolution: the maps' pixel centres
        ok = (gt > cam.depth_min) & (gt < cam.depth_max)
        rel.append(np.abs(depth[ok] - gt[ok]) / gt[ok])
    return np.concatenate(rel)


def _depth_error(project, ws: Path) -> float:
    """Mean relative depth error against the exact ground truth (:func:`_relative_errors`)."""
    return float(np.mean(_relative_errors(project, ws)))


def test_adaptation_lowers_the_held_out_loss_and_the_depth_error(runs, project):
    base, adapted = runs
    rec = json.loads((adapted.workspace / ADAPT_DIR / RECORD_NAME).read_text())
    held = rec["held_out"]
    assert rec["result"] == "adapted" and adapted.adapt["result"] == "adapted", rec.get("reason")
    assert held["adapted"] < (1 - ADAPT.min_gain) * held["base"], held
    assert 0 < rec["best_step"] <= rec["steps"] <= ADAPT.max_steps
    assert held["views"] and not set(held["views"]) - set(project.names)
    e_base, e_adapted = _depth_error(project, base.workspace), _depth_error(project, adapted.workspace)
    assert e_adapted < 0.95 * e_base, f"mean relative depth error {e_base:.4f} -> {e_adapted:.4f}"


def test_every_depth_map_names_the_adapted_and_the_base_weights(runs):
    _, adapted = runs
    ws = adapted.workspace
    rec = json.loads((ws / ADAPT_DIR / RECORD_NAME).read_text())
    base_file = Path(any_weights())
    assert rec["base"]["name"] == base_file.name and rec["base"]["sha256"] == file_sha256(base_file)
    assert rec["settings"]["max_steps"] == ADAPT.max_steps
    tuned = ws / ADAPT_DIR / WEIGHTS_NAME
    assert rec["weights_sha256"] == file_sha256(tuned)
    made = [json.loads(p.read_text()) for p in sorted((ws / "depth").glob("*.made_with.json"))]
    assert len(made) == adapted.views == 6
    assert all(m["weights"] == weights_id(tuned) and m["adapted_from"] == weights_id(base_file) for m in made)
    settings = json.loads((ws / "settings.json").read_text())
    assert settings["adapt"]["max_steps"] == ADAPT.max_steps
    # the adapted weights load like any others (the official checkpoint's would keep its settings)
    assert fm.load_model(tuned, device="cpu").settings == fm.load_model(base_file, device="cpu").settings


def test_rerun_reuses_the_adapted_weights(runs, project, model, tmp_path):
    _, adapted = runs
    ws = adapted.workspace
    folder = ws / ADAPT_DIR
    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in folder.iterdir() if p.is_file()}
    again = _reconstruct(project, ws, model, ADAPT)
    assert again.adapt["reused"] and again.adapt["result"] == "adapted"
    assert again.computed == 0 and again.skipped == 6          # the depth maps were made with these weights
    assert again.seconds["adapt"] < 0.25 * adapted.seconds["adapt"]
    assert {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in folder.iterdir() if p.is_file()} == before
    # other settings are another adaptation: not reused (in a copy: the module's workspace stays as it is)
    copy = tmp_path / "copy"
    shutil.copytree(folder, copy / ADAPT_DIR)
    other = fm.adapt_model(fm.load_scene(project.path, workspace=copy, config=SCENE), model, copy, VIEWS,
                           replace(ADAPT, max_steps=5))
    assert not other.reused and other.record["settings"]["max_steps"] == 5


def test_each_depth_is_the_adapted_or_the_second_networks_chosen_by_the_sources(runs, project, model, tmp_path):
    """AdaptConfig.choose (the default): every pixel of an adapted workspace's depth maps is the
    adapted weights' depth there or another network's: the same weights run mirrored and the base
    weights (``choice_with`` "both", the default: three candidates), or one of them ("mirrored",
    "base"); each is used, and made_with records the choice. The same adapted weights
    without it (``choose=False``, reused, not trained again) give the adapted weights' maps alone;
    the chosen maps are as close to the exact depth as those (on real scenes closer:
    docs/measurements.md) and much closer than the base weights'."""
    import dataclasses

    base, adapted = runs
    assert ADAPT.choice_with == "both"  # the default: the runs' adapted workspace
    ws = {k: tmp_path / k for k in ("alone", "mirrored", "with_mirrored", "with_base")}
    for w in ws.values():
        shutil.copytree(adapted.workspace / ADAPT_DIR, w / ADAPT_DIR)
    alone = _reconstruct(project, ws["alone"], model, replace(ADAPT, choose=False))
    assert alone.adapt["reused"] and alone.adapt["result"] == "adapted" and alone.computed == 6
    for key, choice in (("with_mirrored", "mirrored"), ("with_base", "base")):
        run = _reconstruct(project, ws[key], model, replace(ADAPT, choice_with=choice))
        assert run.adapt["reused"] and run.computed == 6
    # the adapted weights' maps of the mirrored views alone
    scene = fm.load_scene(project.path, workspace=ws["mirrored"], config=SCENE)
    own = fm.adapt_model(scene, model, ws["mirrored"], VIEWS, replace(ADAPT, choose=False))
    assert own.reused and own.estimator.alternative is None
    fm.compute_depth_maps(scene, dataclasses.replace(own.estimator, mirrored=True), ws["mirrored"], VIEWS)
    tuned = weights_id(adapted.workspace / ADAPT_DIR / WEIGHTS_NAME)
    mirrored, plain = {"weights": tuned, "mirrored": True}, {"weights": model.weights_id}
    cases = {"chosen_base": (ws["with_base"], [base.workspace], plain),
             "chosen_mirrored": (ws["with_mirrored"], [ws["mirrored"]], mirrored),
             "chosen_both": (adapted.workspace, [ws["mirrored"], base.workspace], {**mirrored, "also": [plain]})}
    for key, (chosen_ws, other_ws, who) in cases.items():
        from_other = []  # [views, candidates]: share of each view's pixels from each other map
        for name in project.names:
            stem = depth_io.stem_of(name)
            chosen, mine = (depth_io.read_pfm(w / "depth" / f"{stem}.pfm") for w in (chosen_ws, ws["alone"]))
            others = [depth_io.read_pfm(w / "depth" / f"{stem}.pfm") for w in other_ws]
            assert np.all((chosen == mine) | np.any([chosen == o for o in others], axis=0)), (key, name)
            from_other.append([np.mean((chosen == o) & (chosen != mine)) for o in others])
            made = json.loads((chosen_ws / "depth" / f"{stem}.made_with.json").read_text())
            assert made["choice"] == {**who, "window": ADAPT.choice_window, "margin": ADAPT.choice_margin}
            assert "choice" not in json.loads((ws["alone"] / "depth" / f"{stem}.made_with.json").read_text())
        shares = np.mean(from_other, axis=0)
        assert np.all(shares > 0.02) and shares.sum() < 0.98, (key, shares)
    errors = {k: _relative_errors(project, w) for k, w in
              (("base", base.workspace), ("alone", ws["alone"]), ("chosen_base", ws["with_base"]),
               ("chosen_mirrored", ws["with_mirrored"]), ("chosen_both", adapted.workspace))}
    within = {k: float(np.mean(e < 0.01)) for k, e in errors.items()}
    # measured (6 views 160x128, 20 steps): within 1 % of the exact depth base 54.3, alone 60.8,
    # chosen with the base weights 60.9, with the mirrored views 63.7, with both 63.6 %
    for key in ("chosen_base", "chosen_mirrored", "chosen_both"):
        assert within[key] > within["base"] + 0.03 and within[key] >= within["alone"] - 0.002, within
        assert errors[key].mean() < 0.9 * errors["base"].mean(), {k: e.mean() for k, e in errors.items()}


def test_the_other_candidates_run_smaller_where_the_views_are_larger(runs, project, model, tmp_path):
    """AdaptConfig.choice_max_size: where the views' network images are larger, the other
    candidates run on the views resized to that longest side and their maps are resized back to
    the adapted maps' size for the choice: every pixel is the adapted weights' depth or the
    smaller base pass's, resized (depth.resized_map), and made_with records that size."""
    from fastmvs_cli.depth import FeatureCache, candidate_size, infer_one_network, resized_map
    from fastmvs_cli.views import plan_views

    size = candidate_size((160, 128), 96)
    assert size == (96, 78) and candidate_size((160, 128), 160) is None and candidate_size((160, 128), 0) is None
    ws = {k: tmp_path / k for k in ("alone", "small")}
    for w in ws.values():
        shutil.copytree(runs[1].workspace / ADAPT_DIR, w / ADAPT_DIR)
    _reconstruct(project, ws["alone"], model, replace(ADAPT, choose=False))
    run = _reconstruct(project, ws["small"], model, replace(ADAPT, choice_with="base", choice_max_size=96))
    assert run.adapt["reused"] and run.computed == 6
    scene = fm.load_scene(project.path, config=SCENE)
    cache = FeatureCache(model, scene)
    shares = []
    for plan in plan_views(scene, VIEWS):
        stem = depth_io.stem_of(plan.ref.name)
        mine, chosen = (depth_io.read_pfm(ws[k] / "depth" / f"{stem}.pfm") for k in ("alone", "small"))
        small = infer_one_network(model, scene, plan, cache, size)[0]["refined_depth"]
        assert small.shape == (39, 48)  # half the candidates' network size
        other = resized_map(small, mine.shape)
        from_other = np.isclose(chosen, other, rtol=1e-5, atol=0) & (chosen != mine)
        assert np.all((chosen == mine) | from_other), plan.ref.name
        shares.append(from_other.mean())
        made = json.loads((ws["small"] / "depth" / f"{stem}.made_with.json").read_text())
        assert made["choice"]["size"] == [96, 78] and made["choice"]["weights"] == model.weights_id
    assert 0.02 < np.mean(shares) < 0.98, shares
    # the views no larger than choice_max_size (the default, 640): the candidates at the views' size
    stem = depth_io.stem_of(project.names[0])
    made = json.loads((runs[1].workspace / "depth" / f"{stem}.made_with.json").read_text())
    assert "size" not in made["choice"]


def test_the_training_leaves_time_for_the_extra_depth_passes(runs, project, model):
    """AdaptConfig.minutes is what --adapt adds: the training gets it less what the choice adds
    (choice_passes per view, the view's photometry and a photometric cost of each candidate, timed
    on the second view), at least min_train_minutes; without the choice, all of it. The runs'
    record says what it got."""
    import time

    from fastmvs_cli.adapt import choice_passes, training_budget
    from fastmvs_cli.views import plan_views

    rec = json.loads((runs[1].workspace / ADAPT_DIR / RECORD_NAME).read_text())["budget"]
    assert rec["extra_passes"] == 2 * 6 and rec["costs"] == 3 * 6
    assert rec["pass_seconds"] > 0 and rec["cost_seconds"] > 0 and rec["cost_setup_seconds"] >= 0
    assert rec["training_seconds"] <= (60 * ADAPT.minutes - rec["extra_passes"] * rec["pass_seconds"]
                                       - 6 * rec["cost_setup_seconds"] - rec["costs"] * rec["cost_seconds"])
    assert [choice_passes(replace(ADAPT, choice_with=c)) for c in ("both", "mirrored", "base")] == [2, 1, 1]
    assert choice_passes(replace(ADAPT, choose=False)) == 0
    scene = fm.load_scene(project.path, config=SCENE)
    plans = plan_views(scene, VIEWS)
    cfg = replace(ADAPT, minutes=2.0, min_train_minutes=0.5)
    t0, record = time.perf_counter(), {}
    budget = training_budget(scene, plans, model, cfg, 6, record, t0)
    rec = record["budget"]
    assert budget == pytest.approx(120.0 - 12 * rec["pass_seconds"] - 6 * rec["cost_setup_seconds"]
                                   - 18 * rec["cost_seconds"], abs=0.03)  # ms
    assert training_budget(scene, plans, model, cfg, 10 ** 6, {}, t0) == 30.0  # the floor
    assert training_budget(scene, plans, model, replace(cfg, choose=False), 10 ** 6, {}, t0) == 120.0


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fastmvs_cli", *args], capture_output=True, text=True, timeout=600)


def _options(ws: Path) -> list[str]:
    """The depth command's options for the small project (reconstruct adds --views 1)."""
    return ["--output", str(ws), "--max-size", "160", "--num-depth", "32", "--num-src", "2", "--device", "cpu",
            "--weights", str(any_weights())]


def test_budget_zero_changes_nothing(project, tmp_path):
    """`fastmvs reconstruct --adapt --adapt-minutes 0` on a finished workspace finds every view done
    (the same weights in every made_with.json), writes no adapt/ folder and the same cloud."""
    ws = tmp_path / "ws"
    first = _cli("reconstruct", str(project.path), *_options(ws), "--views", "1")
    assert first.returncode == 0, first.stderr
    ply = (ws / "fused.ply").read_bytes()
    made = {p.name: p.read_bytes() for p in (ws / "depth").glob("*.made_with.json")}
    again = _cli("reconstruct", str(project.path), *_options(ws), "--views", "1", "--adapt", "--adapt-minutes", "0")
    assert again.returncode == 0, again.stderr
    assert "6 already done" in again.stdout, again.stdout
    assert not (ws / ADAPT_DIR).exists()
    assert (ws / "fused.ply").read_bytes() == ply
    assert {p.name: p.read_bytes() for p in (ws / "depth").glob("*.made_with.json")} == made


def test_depth_adapt_records_its_decision(project, tmp_path):
    """`fastmvs depth --adapt` with a short budget: it adapts or keeps the base weights (either is
    safe), says which, and records the base weights; a bad budget is one line, exit 2."""
    ws = tmp_path / "ws"
    res = _cli("depth", str(project.path), "--view", project.names[0], *_options(ws), "--adapt",
               "--adapt-minutes", "0.3")
    assert res.returncode == 0, res.stderr
    rec = json.loads((ws / ADAPT_DIR / RECORD_NAME).read_text())
    assert rec["base"]["sha256"] == file_sha256(Path(any_weights())) and rec["result"] in ("adapted", "base")
    assert "adapt: " in res.stdout and ("adapted" in res.stdout or "base weights kept" in res.stdout), res.stdout
    made = json.loads(next((ws / "depth").glob("*.made_with.json")).read_text())
    assert ("adapted_from" in made) == (rec["result"] == "adapted")
    assert rec["budget"]["extra_passes"] == 2  # one view's: its mirrored and base passes
    bad = _cli("depth", str(project.path), "--view", project.names[0], "--output", str(tmp_path / "bad"),
               "--adapt", "--adapt-minutes", "-1")
    assert bad.returncode == 2 and "--adapt-minutes" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    bad = _cli("depth", str(project.path), "--view", project.names[0], "--output", str(tmp_path / "bad"),
               "--adapt", "--adapt-choice-with", "mirror")
    assert bad.returncode == 2 and "base, mirrored or both" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "bad").exists()


def test_prior_keeps_flat_regions_near_the_base_depth(runs, project, model, tmp_path):
    """AdaptConfig.prior_weight: the adapted depth of the flat pixels (selfsup.texture_weight > 0.5)
    moves less from the base weights' depth with a strong prior than without (the same 20 steps
    otherwise)."""
    import torch

    from fastmvs_cli.images import imread
    from fastmvs_cli.train.selfsup import prior_loss, texture_weight

    d = torch.rand(1, 1, 8, 8) + 1.0
    img = torch.zeros(1, 3, 16, 16)
    img[..., 8:] = 255.0                              # flat left and right halves, one edge between
    assert float(prior_loss(d, d, img)) == 0.0 and float(prior_loss(1.1 * d, d, img)) == pytest.approx(0.1, rel=1e-5)
    base, adapted = runs
    ws = tmp_path / "prior"
    scene = fm.load_scene(project.path, workspace=ws, config=SCENE)
    res = fm.adapt_model(scene, model, ws, view_config=VIEWS, config=replace(ADAPT, prior_weight=50.0, min_gain=0.0))
    assert res.adapted, res.message
    fm.compute_depth_maps(scene, res.estimator, ws, view_config=VIEWS)

    stems = [depth_io.stem_of(name) for name in project.names]
    base_depth = [depth_io.read_pfm(base.workspace / "depth" / f"{stem}.pfm") for stem in stems]
    flat = []  # per view: [h, w] bool, the flat pixels at the depth's size
    for name, b in zip(project.names, base_depth):
        image = torch.from_numpy(imread(project.path / "images" / name)[..., ::-1].copy())
        flat.append(texture_weight(image.permute(2, 0, 1)[None].float(), b.shape)[0, 0].numpy() > 0.5)

    def change(other: Path) -> float:
        rel = [(np.abs(depth_io.read_pfm(other / "depth" / f"{stem}.pfm") - b) / b)[f]
               for stem, b, f in zip(stems, base_depth, flat)]
        return float(np.mean(np.concatenate(rel)))

    with_prior, without = change(ws), change(adapted.workspace)
    assert with_prior < without, (with_prior, without)
