"""Scene adaptation (``reconstruct --adapt``, ``depth --adapt``): the chosen weights fine-tuned on
the project's own views before the depth stage, safe by construction.

Training is ``fastmvs train --colmap``'s (train.trainer.Trainer over a self-supervised
:class:`~fastmvs_cli.train.dataset.ViewSet`, the photometric loss of :mod:`fastmvs_cli.train.selfsup`),
on the depth stage's own view plans: each reference with its own sources, depth range and quarter
turns. Every k-th planned view is held out as a reference (``AdaptConfig.holdout``); its
photometric loss, on fixed samples (best sources, centre crop), is measured for the base weights
first and then every ``check_every`` steps. Training stops at the budget (``minutes``, less the
time the depth stage's extra passes of the choice will take: :func:`training_budget`; ``max_steps``)
or after ``patience`` checks without a lower held-out loss; the state with the lowest held-out
loss is kept, and a copy of it with BatchNorm statistics re-estimated on the scene is one more
candidate. The adapted weights are used only when a candidate's held-out loss is at least
``min_gain`` below the base weights'; otherwise the depth stage runs with the base weights, exactly
as without ``--adapt``, and the result says so.

Files in ``WORKSPACE/adapt/``: ``fastmvsnet_adapted.safetensors`` (+ ``.json``, the base weights'
ModelSettings), ``adapt.json`` (the record: base weights' name and sha256, the settings, the plans'
key, steps, losses, the decision) and ``train_log.jsonl`` (the trainer's lines, held-out checks). A rerun whose
base weights, settings and plans give the same key reuses the record's decision and weights
without training. Depth maps made with adapted weights name them in ``made_with.json``
(``weights``) together with the base weights (``adapted_from``).
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import torch

from fastmvs_cli.config import AdaptConfig, to_dict
from fastmvs_cli.train.config import TrainConfig

log = logging.getLogger("fastmvs")

ADAPT_DIR = "adapt"
RECORD_NAME = "adapt.json"
WEIGHTS_NAME = "fastmvsnet_adapted.safetensors"
RECORD_FORMAT = "fastmvs-adapt-v1"

#: AdaptConfig fields of the depth stage, not of the training: no part of the adaptation's key.
DEPTH_STAGE_FIELDS = ("choose", "choice_with", "choice_window", "choice_margin", "choice_max_size")
#: AdaptConfig.choice_with's values -> the choice's other candidates besides the adapted weights, in
#: order: the adapted weights run "mirrored", the "base" weights, always last (_adapted_estimator,
#: choice_passes).
CHOICE_CANDIDATES = {"base": ("base",), "mirrored": ("mirrored",), "both": ("mirrored", "base")}
CHOICES = tuple(CHOICE_CANDIDATES)
#: Seconds kept at the end of the budget for writing the weights and the record.
SAVE_SECONDS = 1.0
#: progress(stage, done, total, message), as reconstruct's.
Progress = Callable[[str, int, int, str], None]


@dataclass
class AdaptResult:
    """What :func:`adapt_estimator` decided: ``estimator`` is what the depth stage uses (the adapted
    weights, or the base estimator itself); ``record`` is adapt.json's content ({} when off)."""

    estimator: object
    adapted: bool
    reused: bool = False
    record: dict = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def message(self) -> str:
        """One line for the summary."""
        r = self.record
        if not r:
            return "off (budget 0)"
        if r.get("result") == "skipped":
            return f"not adapted: {r['reason']}"
        held = r.get("held_out", {})
        loss = f"held-out loss {held.get('base', 0):.4f} -> {held.get('adapted', held.get('best', 0)):.4f}"
        again = " (reused)" if self.reused else ""
        if self.adapted:
            alts = self.estimator.candidates
            chosen = "" if not alts else ", depth chosen per pixel with " + " and ".join(
                "the same weights mirrored" if a.mirrored else "the base weights" for a in alts)
            return f"adapted in {r['steps']} steps{again}, {loss}{chosen}"
        return f"base weights kept{again}: {r['reason']} ({loss})"


def check_config(config: AdaptConfig) -> None:
    """Refuse settings that cannot work, before any work (one line each)."""
    from fastmvs_cli.errors import AdaptError

    if not config.minutes >= 0:
        raise AdaptError(f"--adapt-minutes {config.minutes}: give 0 (off) or more minutes")
    if not config.min_train_minutes >= 0:
        raise AdaptError(f"adapt min_train_minutes {config.min_train_minutes}: give 0 or more minutes")
    if config.width % 64 or config.height % 64 or config.width <= 0 or config.height <= 0:
        raise AdaptError(f"adapt size {config.width}x{config.height}: both sides must be positive multiples of 64")
    if config.num_depth % 8 or config.num_depth <= 0:
        raise AdaptError(f"adapt num_depth {config.num_depth}: must be a positive multiple of 8")
    if config.num_views < 2:
        raise AdaptError(f"adapt num_views {config.num_views}: a sample needs the reference and a source")
    if not config.prior_weight >= 0:
        raise AdaptError(f"adapt prior_weight {config.prior_weight}: give 0 (none) or more")
    if not (isinstance(config.choice_window, int) and config.choice_window >= 1 and config.choice_window % 2):
        raise AdaptError(f"adapt choice_window {config.choice_window}: give an odd whole number of pixels (1, 3, 5, ...)")
    if config.choice_with not in CHOICES:
        raise AdaptError(f"--adapt-choice-with {config.choice_with!r}: give {', '.join(CHOICES[:-1])} or {CHOICES[-1]}")
    if not (isinstance(config.choice_max_size, int) and config.choice_max_size >= 0):
        raise AdaptError(f"adapt choice_max_size {config.choice_max_size}: give a whole number of pixels, or 0")
    if not 0 <= config.choice_margin < 1:
        raise AdaptError(f"adapt choice_margin {config.choice_margin}: give a share in [0, 1)")
    if not 0 < config.holdout < 1 or config.max_holdout < 1 or config.check_every < 1 or config.patience < 1:
        raise AdaptError("adapt holdout must be in (0, 1), max_holdout, check_every and patience at least 1")


def train_config(config: AdaptConfig, base, image_size: tuple[int, int], side_turns: bool = False) -> TrainConfig:
    """TrainConfig of an adaptation: TrainConfig's recipe with AdaptConfig's fields, end to end
    from the first step (no stage 1), a constant learning rate, no random turns (each view is
    turned as the depth stage turns it), the base weights' input normalisation. The crop is made
    no larger than the images (W, H) (multiples of 64; with ``side_turns``, views turned by a
    quarter, both sides within the shorter one), so samples are never upsampled."""
    W, H = image_size
    if side_turns:
        W = H = min(W, H)
    width, height = (max(64, min(c, s // 64 * 64)) for c, s in ((config.width, W), (config.height, H)))
    return replace(TrainConfig(), width=width, height=height, num_views=config.num_views,
                   num_depth=config.num_depth, lr=config.lr, lr_decay=1.0, stage1_epochs=0.0,
                   max_steps=config.max_steps, rotate_fraction=0.0, seed=config.seed,
                   input_norm=base.settings.input_norm, bn_recalibration_samples=config.bn_recalibration_samples,
                   log_every=config.check_every)


def split_plans(plans: list, config: AdaptConfig) -> tuple[list, list]:
    """(training references, held-out references): every k-th plan with enough sources is held
    out (k = round(1 / holdout), at most ``max_holdout``, at least one); ([], []) with fewer than
    two such plans."""
    usable = [p for p in plans if len(p.sources) >= config.num_views - 1]
    if len(usable) < 2:
        return [], []
    k = max(2, round(1 / config.holdout))
    held = usable[k // 2::k][:config.max_holdout] or usable[:1]
    ids = {p.ref.image_id for p in held}
    return [p for p in usable if p.ref.image_id not in ids], held


def adapt_key(base, config: AdaptConfig, plans: list) -> str:
    """sha256 (hex) of everything an adaptation depends on besides the image files: the base
    weights (their id), the settings, and each plan's view, sources, depth range and turns."""
    views = [[p.ref.name, [v.name for v, _ in p.sources], float(p.depth.depth_min), float(p.depth.depth_max),
              p.view_quarters, list(p.ref.camera.size)] for p in plans]
    settings = {k: v for k, v in to_dict(config).items() if k not in DEPTH_STAGE_FIELDS}
    text = json.dumps({"base": base.weights_id, "settings": settings, "views": views}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _read_record(folder: Path) -> dict:
    try:
        rec = json.loads((folder / RECORD_NAME).read_text())
    except (OSError, ValueError):
        return {}
    return rec if isinstance(rec, dict) and rec.get("format") == RECORD_FORMAT else {}


def _adapted_estimator(base, path: Path, config: AdaptConfig):
    """A DepthEstimator of the adapted weights at ``path``, run as ``base`` is (device, precision,
    tuning, Gauss-Newton steps, spatial propagation), naming the base weights (``adapted_from``); with
    ``config.choose``, its alternative (each pixel's depth chosen between the two:
    fastmvs_cli.depth_choice) is the same network run mirrored (``choice_with`` "mirrored") or ``base``,
    or, "both", the mirrored one with ``base`` as its own alternative (three candidates)."""
    from fastmvs_cli.estimator import DepthEstimator
    from fastmvs_cli.weights import load_model, weights_id

    model, settings = load_model(path, base.device)

    def estimator(**kw):
        return DepthEstimator(model, settings, base.device, weights_id(path), path, base.run.settings(),
                              adapted_from=base.weights_id, spatial=base.spatial, **kw)

    alt = None  # the candidates chained from the last: each the alternative of the one before
    for name in reversed(CHOICE_CANDIDATES[config.choice_with] if config.choose else ()):
        alt = base if name == "base" else estimator(mirrored=True, alternative=alt)
    return estimator(alternative=alt, choice_window=config.choice_window, choice_margin=config.choice_margin,
                     choice_max_size=config.choice_max_size)


def _batches(dataset, device: torch.device):
    """Every sample of ``dataset`` as a batch of one on ``device``: images [1, V, 3, H, W], K
    [1, V, 3, 3], cam_from_world [1, V, 4, 4], depth_values [1, D]."""
    for k in range(len(dataset)):
        yield {key: v[None].to(device) for key, v in dataset[k].items()}


@torch.no_grad()
def held_out_loss(model, samples: list, run, config: TrainConfig) -> float:
    """Mean photometric loss (train.selfsup.self_supervised_loss, both stages) of ``model`` in eval
    mode (running BatchNorm statistics, as the depth stage runs it) over fixed ``samples``."""
    from fastmvs_cli.train.selfsup import self_supervised_loss

    model.eval()
    total = 0.0
    for b in samples:
        out = model(b["images"], b["K"], b["cam_from_world"], b["depth_values"], run=run)
        loss, _ = self_supervised_loss(out, b["images"], b["K"], b["cam_from_world"], config, stage=2)
        total += float(loss)
    return total / max(1, len(samples))


def adapt_estimator(scene, plans: list, base, workspace: Path, config: AdaptConfig = AdaptConfig(),
                    progress: Progress | None = None, depth_views: int | None = None) -> AdaptResult:
    """Fine-tune ``base`` (a DepthEstimator) on ``scene``'s views as ``plans`` (views.ViewPlan, the
    depth stage's) use them, within ``config``'s budget; see the module docstring. -> the
    estimator for the depth stage and the record. Budget 0 (minutes or max_steps): ``base``, nothing
    written. ``depth_views``: how many views the depth stage will run with the result (default
    every plan), for the share of the budget its extra passes take (:func:`training_budget`)."""
    t_start = time.perf_counter()
    tell = progress or (lambda *a: None)
    if config.minutes <= 0 or config.max_steps <= 0:
        return AdaptResult(base, adapted=False)
    check_config(config)
    folder = Path(workspace) / ADAPT_DIR
    key = adapt_key(base, config, plans)
    rec = _read_record(folder)
    if rec.get("key") == key:
        reused = _reuse(rec, base, folder, config)
        if reused is not None:
            reused.seconds = time.perf_counter() - t_start
            return reused
    train, held = split_plans(plans, config)
    record = {"format": RECORD_FORMAT, "key": key, "base": _base_record(base), "settings": to_dict(config)}
    if not train:
        record.update(result="skipped", reason="fewer than two views with enough sources")
        _write_record(folder, record)
        return AdaptResult(base, adapted=False, record=record, seconds=time.perf_counter() - t_start)
    budget = training_budget(scene, plans, base, config, len(plans) if depth_views is None else depth_views,
                             record, t_start)  # with the depth stage's threads
    threads = torch.get_num_threads()
    if config.cpu_threads > 0 and base.device.type == "cpu":
        torch.set_num_threads(config.cpu_threads)
    try:
        record, path = _train(scene, plans, train, held, base, folder, config, record, t_start, budget, tell)
    finally:
        torch.set_num_threads(threads)
    _write_record(folder, record)
    adapted = record["result"] == "adapted"
    est = _adapted_estimator(base, path, config) if adapted else base
    where = f"{path}" if adapted else "the base weights"
    log.info("adaptation: %s; depth with %s", record["reason"], where)
    return AdaptResult(est, adapted, record=record, seconds=time.perf_counter() - t_start)


def choice_passes(config: AdaptConfig) -> int:
    """Network passes per view the depth stage adds with adapted weights: one per candidate of the
    per-pixel choice besides the adapted weights themselves (none without ``choose``)."""
    return len(CHOICE_CANDIDATES[config.choice_with]) if config.choose else 0


def training_budget(scene, plans: list, base, config: AdaptConfig, depth_views: int, record: dict,
                    t_start: float) -> float:
    """Seconds the training may take from ``t_start``: ``config.minutes`` less what the choice will
    add to the depth stage, at least ``config.min_train_minutes``. Noted in ``record``. Per view the
    choice adds :func:`choice_passes` passes of ``base``, the view's depth_choice.ViewPhotometry
    and a photometric cost of each candidate (depth_choice.photometric_cost at the depth map's size;
    the views at that size are read for the spatial propagation anyway), all timed here, times
    ``depth_views``.

    The pass timed is the second of two (the first two plans at the candidates' size,
    ``choice_max_size``, through a feature cache as the depth stage runs them), and the cost the
    second of two: the first pays one-time costs (allocation, thread pools, a GPU's start-up): on
    dtu_scan65 on 2 CPU cores the first pass took about twice as long as each extra pass of the
    depth stage, at 640 px and at 1280. Without the costs, DTU's 49 views at 1280 px added 5.0
    minutes with a 4.5-minute budget (the costs of its three 640x480 maps: then 0.8 s a view)."""
    from fastmvs_cli.depth import FeatureCache, candidate_size, infer_one_network, map_shape, resized_map
    from fastmvs_cli.depth_choice import ViewPhotometry, photometric_cost, view_inputs

    per_view = choice_passes(config)
    total = 60.0 * config.minutes
    if per_view == 0:
        return total
    timed = plans[:2]
    cache = FeatureCache(base, scene) if base.caches_features else None
    if cache is not None:
        cache.expect(timed)
    with torch.inference_mode():
        for plan in timed:
            t = time.perf_counter()
            maps = infer_one_network(base, scene, plan, cache, candidate_size(plan.ref.camera.size,
                                                                             config.choice_max_size))[0]
            pass_s = time.perf_counter() - t
        depth = resized_map(maps["refined_depth"], map_shape(plan.ref.camera.size))  # the adapted maps' size
        inputs = view_inputs(scene, plan, depth.shape, cache)
        t = time.perf_counter()
        photo = ViewPhotometry(inputs)
        setup_s = time.perf_counter() - t
        photometric_cost(photo, depth, config.choice_window)  # the first pays one-time costs too
        t = time.perf_counter()
        photometric_cost(photo, depth, config.choice_window)
        cost_s = time.perf_counter() - t
    extra = depth_views * (per_view * pass_s + setup_s + (per_view + 1) * cost_s)
    budget = max(total - extra, 60.0 * min(config.min_train_minutes, config.minutes))
    record["budget"] = {"minutes": config.minutes, "pass_seconds": round(pass_s, 3),
                        "extra_passes": per_view * depth_views, "cost_seconds": round(cost_s, 3),
                        "cost_setup_seconds": round(setup_s, 3),
                        "costs": (per_view + 1) * depth_views,
                        "training_seconds": round(budget - (time.perf_counter() - t_start), 2)}
    log.info("adaptation: %d extra network passes of about %.2f s each and %d photometric costs of %.2f s in the "
             "depth stage; training gets %.0f s", per_view * depth_views, pass_s, (per_view + 1) * depth_views,
             cost_s, budget - (time.perf_counter() - t_start))
    return budget


def _base_record(base) -> dict:
    from fastmvs_cli.weights import file_sha256

    path = base.weights_file
    return {"name": path.name if path else None, "sha256": file_sha256(path) if path else None, "id": base.weights_id}


def _reuse(rec: dict, base, folder: Path, config: AdaptConfig) -> AdaptResult | None:
    """The recorded decision again (None when its weights file is missing or changed)."""
    from fastmvs_cli.weights import file_sha256

    if rec.get("result") != "adapted":
        return AdaptResult(base, adapted=False, reused=True, record=rec)
    path = folder / WEIGHTS_NAME
    if not path.is_file() or file_sha256(path) != rec.get("weights_sha256"):
        log.warning("%s: the adapted weights are missing or changed; adapting again", path)
        return None
    return AdaptResult(_adapted_estimator(base, path, config), adapted=True, reused=True, record=rec)


def _prior_term(base, weight: float, config: TrainConfig, run):
    """Trainer.extra_loss: ``weight`` x train.selfsup.prior_loss of both depth stages against a
    frozen copy of the base weights (eval mode, as the depth stage runs them) on the same batch."""
    from fastmvs_cli.train.selfsup import prior_loss

    frozen = copy.deepcopy(base.model).float().eval()
    for p in frozen.parameters():
        p.requires_grad_(False)

    def term(out: dict, batch: dict):
        with torch.no_grad():
            ref = frozen(batch["images"], batch["K"], batch["cam_from_world"], batch["depth_values"], run=run)
        image = batch["images"][:, 0]
        loss = prior_loss(out["propagated_depth"], ref["propagated_depth"], image)
        if "refined_depth" in out and "refined_depth" in ref:
            loss = loss + config.loss_lambda * prior_loss(out["refined_depth"], ref["refined_depth"], image)
        return weight * loss, {"prior": float(loss.detach())}

    return term


def _write_record(folder: Path, record: dict) -> None:
    from fastmvs_cli.json_io import write_json

    folder.mkdir(parents=True, exist_ok=True)
    write_json(folder / RECORD_NAME, record)


def _train(scene, plans, train, held, base, folder: Path, config: AdaptConfig, record: dict, t_start: float,
           budget: float, tell: Progress) -> tuple[dict, Path]:
    from fastmvs_cli.train.dataset import MVSTrainDataset
    from fastmvs_cli.train.selfsup import plans_view_set
    from fastmvs_cli.train.trainer import LOG_NAME, Trainer, recalibrate_bn, summarise
    from fastmvs_cli.weights import file_sha256, save_weights

    train_views = plans_view_set(scene, plans, config.num_depth, scene.model_path.name, train, True)
    held_views = plans_view_set(scene, plans, config.num_depth, scene.model_path.name, held, True)
    tcfg = train_config(config, base, train_views.image_size, any(q % 2 for q in train_views.quarters))
    train_set = MVSTrainDataset([train_views], tcfg)
    held_set = MVSTrainDataset([held_views], tcfg, augment=False)
    model = copy.deepcopy(base.model).float()
    (folder / LOG_NAME).unlink(missing_ok=True)  # one adaptation per log
    trainer = Trainer(model, train_set, tcfg, folder, base.device)
    if config.prior_weight > 0:
        trainer.extra_loss = _prior_term(base, config.prior_weight, tcfg, trainer.network_run)
    trainer.log_event("start", train_views=len(train), held_out_views=len(held), config=to_dict(tcfg))
    run = trainer.network_run
    samples = list(_batches(held_set, base.device))
    t = time.perf_counter()
    base_loss = held_out_loss(model, samples, run, tcfg)
    check_s = time.perf_counter() - t
    per_forward = check_s / max(1, len(samples))

    def left() -> float:
        return budget - (time.perf_counter() - t_start)

    best_loss, best_step, best_state, losses = base_loss, 0, None, [[0, round(base_loss, 6)]]
    since_best, window, step_s = 0, [], 0.0
    tell("adapt", 0, config.max_steps, f"held-out loss {base_loss:.4f}")
    while trainer.state.step < config.max_steps and since_best < config.patience:
        if left() < step_s + check_s + SAVE_SECONDS:  # one more step and the check after it
            break
        res = trainer.train_step()
        trainer.state.wall_s += res.seconds
        window.append(res)
        step_s = trainer.state.wall_s / trainer.state.step
        step = trainer.state.step
        last = step == config.max_steps or left() < 2 * step_s + check_s + SAVE_SECONDS
        if step % config.check_every and not last:
            continue
        trainer.log_line(summarise(window, trainer.state))
        window = []
        loss = held_out_loss(model, samples, run, tcfg)
        losses.append([step, round(loss, 6)])
        trainer.log_event("held_out", loss=loss)
        if loss < best_loss:
            best_loss, best_step, best_state, since_best = loss, step, copy.deepcopy(model.state_dict()), 0
        else:
            since_best += 1
        tell("adapt", step, config.max_steps, f"held-out loss {loss:.4f} (best {best_loss:.4f})")
    steps = trainer.state.step
    candidates = {"base": base_loss}
    if best_state is not None:
        model.load_state_dict(best_state)
        candidates["adapted"] = best_loss
        n_bn = config.bn_recalibration_samples
        if n_bn > 0 and left() >= per_forward * (n_bn + len(samples)) + SAVE_SECONDS:
            recal = copy.deepcopy(model)
            recalibrate_bn(recal, train_set, range(trainer.state.samples, trainer.state.samples + n_bn), base.device,
                           run)
            candidates["adapted_bn"] = held_out_loss(recal, samples, run, tcfg)
            if candidates["adapted_bn"] < best_loss:
                model, best_loss = recal, candidates["adapted_bn"]
    choice = min(candidates, key=candidates.get)
    gain = 1.0 - best_loss / base_loss if base_loss > 0 else 0.0
    record.update(steps=steps, best_step=best_step, seconds=round(time.perf_counter() - t_start, 2),
                  held_out={"views": [p.ref.name for p in held], "base": base_loss, "best": best_loss,
                            "candidates": candidates, "losses": losses},
                  train_views=len(train))
    path = folder / WEIGHTS_NAME
    if choice == "base" or gain < config.min_gain:
        record.update(result="base", reason=f"the held-out loss did not fall by {config.min_gain:.1%} "
                                            f"(best {gain:+.1%} after {steps} steps)")
        path.unlink(missing_ok=True)
        return record, path
    save_weights(model.eval(), base.settings, path)
    record["held_out"]["adapted"] = best_loss
    record.update(result="adapted", reason=f"held-out loss {gain:.1%} lower ({choice}, step {best_step})",
                  weights=str(path.name), weights_sha256=file_sha256(path))
    return record, path

