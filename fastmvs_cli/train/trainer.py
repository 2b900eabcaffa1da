"""Training loop: RMSprop with the paper's schedule, two stages, accumulation, exact resume.

- Optimizer: RMSprop (lr 5e-4, alpha 0.9); weight decay 1e-3 on convolution weights only.
- Schedule: lr x 0.9 every 2 epochs (an epoch is ``epoch_samples`` samples, default one pass over
  the training views), evaluated per optimizer step from the number of samples seen.
- Stages: while ``epoch < stage1_epochs`` the loss is the propagated-depth term only (cost volume
  and propagation learn first); then propagated + lambda * refined (end to end).
- Checkpoint ``OUT/checkpoint.pt`` (model, optimizer, scheduler, step, samples seen, RNG states,
  wall time), written atomically at least every ``checkpoint_minutes`` and at the end (also on
  SIGTERM / Ctrl-C). Because sample k's data depends only on (seed, k) (dataset.py), resuming from
  a checkpoint reproduces the run exactly.
- Log ``OUT/train_log.jsonl``: one JSON object per ``log_every`` steps (averages over them) plus
  ``event`` lines (start, resume, checkpoint, stage, export).
"""

from __future__ import annotations

import json
import logging
import math
import signal
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import torch
import torch.nn as nn
from torch.utils.data import DataLoader

from fastmvs_cli.config import ModelSettings, to_dict
from fastmvs_cli.depth_io import atomic_file
from fastmvs_cli.devices import resolve_precision
from fastmvs_cli.network.fastmvsnet import NetworkRun
from fastmvs_cli.train.config import TrainConfig
from fastmvs_cli.train.dataset import StreamSampler
from fastmvs_cli.train.loss import fastmvs_loss

log = logging.getLogger("fastmvs")

CHECKPOINT_FORMAT = "fastmvs-train-v1"
CHECKPOINT_NAME = "checkpoint.pt"
LOG_NAME = "train_log.jsonl"
WEIGHTS_NAME = "fastmvsnet.safetensors"

_CONV = (nn.Conv1d, nn.Conv2d, nn.Conv3d, nn.ConvTranspose1d, nn.ConvTranspose2d, nn.ConvTranspose3d)


def param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """Two optimizer groups: convolution weights (with weight decay) and everything else (none)."""
    decay, other, seen = [], [], set()
    for m in model.modules():
        for name, p in m.named_parameters(recurse=False):
            if id(p) in seen or not p.requires_grad:
                continue
            seen.add(id(p))
            (decay if isinstance(m, _CONV) and name == "weight" else other).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": other, "weight_decay": 0.0}]


def model_settings(config: TrainConfig) -> ModelSettings:
    """The ModelSettings that weights trained with ``config`` must run with."""
    return ModelSettings(input_norm=config.input_norm, bn_mode="eval", train_num_depth=config.num_depth,
                         source="fastmvs")


def batch_loss(out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], config: TrainConfig,
               stage: int) -> tuple[torch.Tensor, dict[str, float]]:
    """The paper's loss for samples with ground truth, the photometric one (train.selfsup) for
    self-supervised samples; a batch holding both gets the sample-weighted sum."""
    selfsup = batch.get("self_supervised")
    if selfsup is None or not bool(selfsup.any()):
        return fastmvs_loss(out, batch["depth_gt"], batch["depth_values"], stage, config.loss_lambda)
    from fastmvs_cli.train.selfsup import self_supervised_loss

    if bool(selfsup.all()):
        return self_supervised_loss(out, batch["images"], batch["K"], batch["cam_from_world"], config, stage)
    total, parts, B = 0.0, {}, len(selfsup)
    for flag in (False, True):
        idx = torch.nonzero(selfsup == flag).flatten()
        sub_out = {k: v[idx] for k, v in out.items() if isinstance(v, torch.Tensor) and len(v) == B}
        sub = {k: v[idx] for k, v in batch.items()}
        loss, p = batch_loss(sub_out, sub, config, stage)
        total = total + loss * (len(idx) / B)
        parts.update({k: v for k, v in p.items() if k != "loss"})
    parts["loss"] = float(total.detach())
    return total, parts


def _to(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


@dataclass
class StepResult:
    """What one optimizer step did (floats; averaged over the accumulated passes)."""

    step: int
    epoch: float
    stage: int
    lr: float
    parts: dict[str, float]
    seconds: float
    samples: int
    skipped: bool = False


@dataclass
class TrainState:
    step: int = 0
    """Optimizer steps done."""
    samples: int = 0
    """Stream index of the next sample (samples consumed so far)."""
    wall_s: float = 0.0
    """Training wall time over all sessions (seconds)."""
    history: list = field(default_factory=list)


class Trainer:
    """Trains ``model`` on ``dataset`` (stream-addressed, see dataset.py) into ``out_dir``."""

    def __init__(self, model: nn.Module, dataset, config: TrainConfig, out_dir: Path,
                 device: torch.device | str = "cpu"):
        self.model = model
        self.dataset = dataset
        self.config = config
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.device = torch.device(device)
        self.model.to(self.device)
        self.network_run = NetworkRun(precision=resolve_precision(config.precision, self.device))  # autocast dtype
        self.optimizer = torch.optim.RMSprop(param_groups(model, config.weight_decay), lr=config.lr,
                                             alpha=config.rmsprop_alpha)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, self.lr_factor)
        self.state = TrainState()
        self._batches = None
        self._stop = False
        self._last_ckpt = time.monotonic()
        #: Optional term added to every pass's loss: extra_loss(outputs, batch) -> (loss, parts).
        self.extra_loss = None

    # -- schedule ----------------------------------------------------------------------------------
    @property
    def samples_per_step(self) -> int:
        return self.config.batch_size * self.config.accumulate

    @property
    def epoch_samples(self) -> int:
        return self.config.epoch_samples or len(self.dataset)

    def epoch_at(self, step: int) -> float:
        """Epochs completed (fractional) after ``step`` optimizer steps."""
        return step * self.samples_per_step / self.epoch_samples

    def lr_factor(self, step: int) -> float:
        """LambdaLR factor: lr_decay ** floor(epoch / lr_decay_epochs)."""
        return self.config.lr_decay ** math.floor(self.epoch_at(step) / self.config.lr_decay_epochs)

    def stage_at(self, step: int) -> int:
        return 1 if self.epoch_at(step) < self.config.stage1_epochs else 2

    @property
    def total_steps(self) -> int:
        by_epochs = math.ceil(self.config.epochs * self.epoch_samples / self.samples_per_step)
        return min(by_epochs, self.config.max_steps) if self.config.max_steps is not None else by_epochs

    # -- data --------------------------------------------------------------------------------------
    def _next_batch(self) -> dict[str, torch.Tensor]:
        if self._batches is None:
            loader = DataLoader(self.dataset, batch_size=self.config.batch_size,
                                sampler=StreamSampler(self.state.samples, 2 ** 62),
                                num_workers=self.config.workers, pin_memory=self.device.type == "cuda",
                                persistent_workers=False)
            self._batches = iter(loader)
        batch = next(self._batches)
        self.state.samples += self.config.batch_size
        return batch

    # -- one step ----------------------------------------------------------------------------------
    def train_step(self) -> StepResult:
        """One optimizer step over ``accumulate`` batches."""
        cfg = self.config
        t0 = time.perf_counter()
        stage = self.stage_at(self.state.step)
        epoch = self.epoch_at(self.state.step)
        lr = self.optimizer.param_groups[0]["lr"]
        self.model.train()
        self.optimizer.zero_grad(set_to_none=True)
        sums: dict[str, float] = {}
        finite = True
        for _ in range(cfg.accumulate):
            batch = _to(self._next_batch(), self.device)
            out = self.model(batch["images"], batch["K"], batch["cam_from_world"], batch["depth_values"],
                             run=self.network_run)
            loss, parts = batch_loss(out, batch, cfg, stage)
            if self.extra_loss is not None:
                extra, extra_parts = self.extra_loss(out, batch)
                loss = loss + extra
                parts = {**parts, **extra_parts, "loss": float(loss.detach())}
            if not torch.isfinite(loss):
                finite = False
                continue
            (loss / cfg.accumulate).backward()
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + v / cfg.accumulate
        grads_ok = finite and all(p.grad is None or bool(torch.isfinite(p.grad).all())
                                  for g in self.optimizer.param_groups for p in g["params"])
        if grads_ok:
            self.optimizer.step()
        else:
            log.warning("step %d: non-finite loss or gradient; update skipped", self.state.step)
            self.optimizer.zero_grad(set_to_none=True)
        self.state.step += 1
        self.scheduler.step()
        return StepResult(self.state.step, epoch, stage, lr, sums, time.perf_counter() - t0,
                          self.samples_per_step, skipped=not grads_ok)

    # -- checkpoints -------------------------------------------------------------------------------
    @property
    def checkpoint_path(self) -> Path:
        return self.out_dir / CHECKPOINT_NAME

    def save_checkpoint(self, path: Path | None = None) -> Path:
        path = Path(path or self.checkpoint_path)
        ckpt = {
            "format": CHECKPOINT_FORMAT,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "step": self.state.step,
            "samples": self.state.samples,
            "wall_s": self.state.wall_s,
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
            "config": json.dumps(to_dict(self.config)),
        }
        with atomic_file(path) as tmp:
            torch.save(ckpt, tmp)
        self._last_ckpt = time.monotonic()
        self.log_event("checkpoint", path=str(path))
        return path

    def load_checkpoint(self, path: Path | None = None) -> None:
        from fastmvs_cli.train.dataset import TrainDataError

        path = Path(path or self.checkpoint_path)
        try:
            ckpt = torch.load(path, map_location=self.device, weights_only=True)
        except Exception as exc:  # corrupt or foreign file
            raise TrainDataError(f"{path}: not a readable training checkpoint ({exc}); delete it or "
                                 "start without --resume") from None
        if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
            raise TrainDataError(f"{path}: not a fastmvs training checkpoint; delete it or start without --resume")
        self.model.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        self.state = TrainState(step=int(ckpt["step"]), samples=int(ckpt["samples"]), wall_s=float(ckpt["wall_s"]))
        torch.set_rng_state(ckpt["torch_rng"].cpu())
        if torch.cuda.is_available() and ckpt.get("cuda_rng"):
            torch.cuda.set_rng_state_all([s.cpu() for s in ckpt["cuda_rng"]])
        old = json.loads(ckpt.get("config", "{}"))
        # settings the checkpoint predates count as changed too (their old value shows as None)
        changed = {k: (old.get(k), v) for k, v in to_dict(self.config).items()
                   if old and json.dumps(old.get(k)) != json.dumps(v)}
        if changed:
            log.warning("resuming with changed settings: %s", ", ".join(f"{k}: {a} -> {b}" for k, (a, b) in changed.items()))
        self._batches = None
        self.log_event("resume", path=str(path), step=self.state.step, changed=sorted(changed))

    # -- log ---------------------------------------------------------------------------------------
    def log_line(self, record: dict) -> None:
        record = {"time": datetime.now(timezone.utc).isoformat(timespec="seconds"), **record}
        with open(self.out_dir / LOG_NAME, "a") as f:
            f.write(json.dumps(record) + "\n")

    def log_event(self, event: str, **info) -> None:
        self.log_line({"event": event, "step": self.state.step, **info})

    # -- loop --------------------------------------------------------------------------------------
    def request_stop(self) -> None:
        """Finish the current step, checkpoint and return from :meth:`run`."""
        self._stop = True

    def run(self, on_step: Callable[[StepResult, "Trainer"], None] | None = None) -> TrainState:
        """Train until ``total_steps`` (or a stop request), checkpointing as configured."""
        cfg = self.config
        handlers = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                handlers[sig] = signal.signal(sig, lambda *_: self.request_stop())
        self.log_event("start", total_steps=self.total_steps, config=to_dict(cfg), device=str(self.device),
                       threads=torch.get_num_threads(), train_views=len(self.dataset))
        window: list[StepResult] = []
        stage = self.stage_at(self.state.step)
        try:
            while self.state.step < self.total_steps and not self._stop:
                t0 = time.perf_counter()
                res = self.train_step()
                self.state.wall_s += time.perf_counter() - t0
                window.append(res)
                if res.stage != stage:
                    stage = res.stage
                    self.log_event("stage", stage=stage)
                if len(window) >= cfg.log_every or self.state.step >= self.total_steps:
                    self.log_line(summarise(window, self.state))
                    window = []
                if on_step is not None:
                    on_step(res, self)
                if time.monotonic() - self._last_ckpt >= cfg.checkpoint_minutes * 60:
                    self.save_checkpoint()
        finally:
            if window:
                self.log_line(summarise(window, self.state))
            self.save_checkpoint()
            for sig, h in handlers.items():
                signal.signal(sig, h)
        return self.state

    # -- weights -----------------------------------------------------------------------------------
    def export_model(self) -> nn.Module:
        """A copy of the model for export, its BatchNorm statistics re-estimated (see
        :func:`recalibrate_bn`) on the training samples that follow the current step."""
        import copy

        model = copy.deepcopy(self.model)
        n = self.config.bn_recalibration_samples
        if n > 0:
            recalibrate_bn(model, self.dataset, range(self.state.samples, self.state.samples + n), self.device,
                           self.network_run)
        return model.eval()

    def export(self, path: Path | None = None, model: nn.Module | None = None) -> Path:
        """Save the model as project weights (safetensors + JSON settings, fastmvs_cli.weights)."""
        from fastmvs_cli.weights import save_weights

        path = Path(path or self.out_dir / WEIGHTS_NAME)
        model = model if model is not None else self.export_model()
        saved = save_weights(model, model_settings(self.config), path)
        self.log_event("export", path=str(path), bn_recalibration_samples=self.config.bn_recalibration_samples)
        return Path(saved) if saved is not None else path


@torch.no_grad()
def recalibrate_bn(model: nn.Module, dataset, indices, device: torch.device, run: NetworkRun | None = None) -> None:
    """Re-estimate every BatchNorm's running mean/var as the plain average over the batches of
    ``dataset[indices]`` (training-mode forward, one sample at a time, no gradients; ``run``: the
    training's NetworkRun, its precision).

    Training leaves momentum averages dominated by the last few samples; test time uses the
    running statistics (bn_mode 'eval'), so an average over many samples is steadier.
    """
    bns = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    saved = [m.momentum for m in bns]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative average
    model.train()
    try:
        for k in indices:
            b = _to({key: v[None] for key, v in dataset[k].items()}, device)
            model(b["images"], b["K"], b["cam_from_world"], b["depth_values"], run=run)
    finally:
        for m, mom in zip(bns, saved):
            m.momentum = mom
        model.eval()


def summarise(window: list[StepResult], state: TrainState) -> dict:
    """One JSONL record: averages of the steps in ``window``."""
    keys = sorted({k for r in window for k in r.parts})
    parts = {k: sum(r.parts.get(k, 0.0) for r in window) / max(1, sum(k in r.parts for r in window)) for k in keys}
    secs = sum(r.seconds for r in window)
    return {"step": state.step, "epoch": round(window[-1].epoch, 4), "stage": window[-1].stage,
            "lr": window[-1].lr, **{k: round(v, 5) for k, v in parts.items()},
            "step_s": round(secs / len(window), 4), "samples_per_s": round(sum(r.samples for r in window) / secs, 4),
            "skipped": sum(r.skipped for r in window), "samples": state.samples, "wall_s": round(state.wall_s, 1)}


# ------------------------------------------------------------------------------------------------
# The whole command


@dataclass
class TrainSources:
    """Where the training samples come from (any combination)."""

    synthetic: Path | None = None
    """Folder of synthetic scenes (scene_<seed>/ as written by make_scene); with ``generate`` also the cache."""
    generate: int = 0
    """Training scenes (seeds TRAIN_SEED_START, ...) to render into ``synthetic`` on first use."""
    dtu: Path | None = None
    """MVSNet-format DTU training folder (Cameras/, Rectified/, Depths/)."""
    colmap: tuple[Path, ...] = ()
    """COLMAP projects of the user's own scenes: self-supervised samples (train.selfsup), no GT needed."""
    scene_views: int = 10
    """Views per generated synthetic scene."""
    scene_size: tuple[int, int] = (640, 512)
    """Size (W, H) of generated synthetic scenes."""


def build_dataset(sources: TrainSources, config: TrainConfig, work_dir: Path | None = None):
    """The training dataset (:class:`~fastmvs_cli.train.dataset.MVSTrainDataset`) of ``sources``.

    With ``generate`` N, the training seeds TRAIN_SEED_START .. + N - 1 are read from (or rendered
    into, on first use) ``synthetic``/scene_<seed>; any other scene folders there are used as well.
    ``work_dir``: where COLMAP projects with distorted cameras are undistorted (work_dir/colmap/<name>).
    """
    from functools import partial

    from fastmvs_cli.train.dataset import (MVSTrainDataset, SyntheticScenes, TrainDataError, load_dtu_training,
                                           load_synthetic_scene, synthetic_scene_dirs)
    from fastmvs_cli.train.variety import TRAIN_SEED_START, scene_dir

    scenes, lazy = [], None
    if sources.synthetic is not None:
        root = Path(sources.synthetic)
        lazy_dirs: set[Path] = set()
        if sources.generate > 0:
            seeds = list(range(TRAIN_SEED_START, TRAIN_SEED_START + sources.generate))
            maker = partial(_make_scene, views=sources.scene_views, size=sources.scene_size)
            lazy = SyntheticScenes(root, seeds, sources.scene_views, maker)
            lazy_dirs = {scene_dir(root, s).name for s in seeds}
            root.mkdir(parents=True, exist_ok=True)
            others = [d for d in root.iterdir() if d.name not in lazy_dirs and (d / "gt" / "depth").is_dir()
                      and (d / "sparse").is_dir() and not d.name.endswith(".partial")]
        else:
            others = synthetic_scene_dirs(root)
        scenes += [load_synthetic_scene(d) for d in sorted(others)]
    if sources.dtu is not None:
        scenes += load_dtu_training(sources.dtu, config)
    if sources.colmap:
        from fastmvs_cli.train.selfsup import load_colmap_project

        work = Path(work_dir) if work_dir is not None else Path("runs") / "train"
        for k, project in enumerate(sources.colmap):
            scenes.append(load_colmap_project(Path(project), work / "colmap" / f"{k}_{Path(project).resolve().name}",
                                              config))
    if not scenes and lazy is None:
        raise TrainDataError("no training data: give --synthetic DIR (with --generate N to render scenes), --dtu DIR "
                             "and/or --colmap PROJECT")
    return MVSTrainDataset(scenes, config, lazy=lazy, lights=config.dtu_lights)


def _make_scene(out_dir: Path, seed: int, views: int, size: tuple[int, int]):
    from fastmvs_cli.train.variety import make_training_scene

    return make_training_scene(out_dir, seed, views, size)


def run_train(config: TrainConfig, sources: TrainSources, out_dir: Path, resume: bool = True,
              export: Path | None = None, on_start: Callable[["Trainer"], None] | None = None,
              on_step: Callable[[StepResult, "Trainer"], None] | None = None,
              init: Path | None = None) -> tuple[Trainer, Path]:
    """Train (resuming from ``out_dir/checkpoint.pt`` when present and ``resume``), then write the
    weights to ``out_dir/fastmvsnet.safetensors`` (and to ``export`` too when given).

    init: start a new run (step 0, fresh optimizer and schedule) from these weights of ours
    (``fastmvs train`` output, safetensors); ignored when resuming. The official checkpoint is
    refused: the project's weights are trained by the project only. With COLMAP projects as the
    only data (self-supervised), a new run without ``init`` starts from the default weights.
    -> (trainer, weights path).
    """
    from fastmvs_cli.depth import resolve_device
    from fastmvs_cli.network import FastMVSNet
    from fastmvs_cli.train.dataset import TrainDataError

    if config.input_norm not in ("raw", "per_image"):
        raise TrainDataError(f"input_norm {config.input_norm!r}: use raw or per_image")
    if config.num_views < 2:
        raise TrainDataError(f"--views {config.num_views}: training needs the reference and at least one source")
    if config.threads:
        torch.set_num_threads(config.threads)
    device = resolve_device(config.device)
    dataset = build_dataset(sources, config, out_dir)
    torch.manual_seed(config.seed)
    model = FastMVSNet(model_settings(config))
    out_dir = Path(out_dir)
    trainer = Trainer(model, dataset, config, out_dir, device)
    if resume and trainer.checkpoint_path.is_file():
        trainer.load_checkpoint()
        log.info("resumed from %s at step %d", trainer.checkpoint_path, trainer.state.step)
    elif init is not None:
        _init_from(trainer.model, Path(init), config)
    elif sources.colmap and sources.synthetic is None and sources.dtu is None:
        from fastmvs_cli.config import DEFAULT_WEIGHTS

        log.warning("self-supervised training only (--colmap): fine-tuning the default weights %s "
                    "(give --init to start from others)", DEFAULT_WEIGHTS)
        _init_from(trainer.model, DEFAULT_WEIGHTS, config)
    if on_start is not None:
        on_start(trainer)
    trainer.run(on_step)
    final = trainer.export_model()
    path = trainer.export(model=final)
    if export is not None:
        trainer.export(export, model=final)
    return trainer, path


def checkpoint_model(path: Path) -> nn.Module:
    """The network of a training checkpoint (``checkpoint.pt``) on the CPU in eval mode, its
    BatchNorm running statistics as the last steps left them (``export`` recalibrates them)."""
    from fastmvs_cli.network import FastMVSNet

    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    cfg = json.loads(ckpt["config"])
    model = FastMVSNet(ModelSettings(input_norm=cfg["input_norm"], bn_mode="eval"))
    model.load_state_dict(ckpt["model"])
    return model.eval()


def _init_from(model: nn.Module, path: Path, config: TrainConfig) -> None:
    """Copy the weights of ``path`` (ours, safetensors) into ``model`` (fine-tuning start)."""
    from fastmvs_cli.train.dataset import TrainDataError
    from fastmvs_cli.weights import load_model

    if path.suffix not in (".safetensors", ".json"):
        raise TrainDataError(f"{path}: --init takes weights written by fastmvs train (.safetensors); "
                             "the official checkpoint may only be evaluated, not trained from")
    src, settings = load_model(path, "cpu")
    if settings.input_norm != config.input_norm:
        raise TrainDataError(f"{path}: weights use input_norm {settings.input_norm!r}, training uses "
                             f"{config.input_norm!r}; pick weights trained the same way")
    model.load_state_dict(src.state_dict(), strict=True)
    log.info("initialised from %s", path)
