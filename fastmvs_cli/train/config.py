"""Training settings of Fast-MVSNet (``fastmvs train``): one frozen dataclass, one documented field each."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class TrainConfig:
    """Training of Fast-MVSNet (``fastmvs train``): data, loss, schedule, checkpoints."""

    width: int = 320
    """Training input width (multiple of 64; the paper used 640)."""
    height: int = 256
    """Training input height (multiple of 64; the paper used 512)."""
    num_views: int = 3
    """Views per sample: the reference and num_views - 1 sources (paper: 3)."""
    num_depth: int = 48
    """Depth hypotheses D for training (paper: 48; multiple of 8)."""
    batch_size: int = 1
    """Samples per forward pass."""
    accumulate: int = 1
    """Forward passes whose gradients are summed before one optimizer step (effective batch)."""
    lr: float = 5e-4
    """RMSprop learning rate (paper: 5e-4)."""
    rmsprop_alpha: float = 0.9
    """RMSprop smoothing constant (paper: 0.9)."""
    weight_decay: float = 1e-3
    """L2 weight decay, applied to convolution weights only (not BatchNorm, not biases)."""
    lr_decay: float = 0.9
    """Learning rate factor applied every ``lr_decay_epochs`` epochs (paper: 0.9)."""
    lr_decay_epochs: int = 2
    """Epochs between learning-rate decays (paper: 2)."""
    epoch_samples: int | None = None
    """Samples per epoch (the schedule's unit); None: one pass over the training views."""
    epochs: int = 16
    """Training length in epochs, unless ``max_steps`` ends it first."""
    stage1_epochs: float = 4.0
    """First stage: cost volume + propagation only (loss on the propagated depth), then end to end."""
    max_steps: int | None = None
    """Stop after this many optimizer steps (None: after ``epochs``)."""
    loss_lambda: float = 1.0
    """Weight of the refined-depth term against the propagated-depth term (paper: 1)."""
    checkpoint_minutes: float = 5.0
    """Write a resumable checkpoint at least this often (wall-clock minutes), and at the end."""
    log_every: int = 10
    """Optimizer steps between lines of the JSONL log (averages over those steps)."""
    seed: int = 0
    """Seed of the data order, the augmentations and the initial weights."""
    device: str = "auto"
    """'auto' (CUDA when present), 'cpu' or 'cuda[:k]'."""
    workers: int = 0
    """DataLoader worker processes (0: load in the training process)."""
    threads: int | None = None
    """CPU threads for torch (None: torch's default)."""
    input_norm: str = "per_image"
    """Input normalisation the weights are trained with (ModelSettings.input_norm)."""
    precision: str = "auto"
    """Autocast dtype of the convolutional parts in training (devices.resolve_precision): 'auto' =
    bfloat16 on a CPU with bfloat16 units, float32 elsewhere."""
    source_pool: int = 4
    """Sources are drawn at random among this many best-scored views (1: always the best)."""
    range_low: tuple[float, float] = (0.80, 0.95)
    """Near depth = a low percentile of the GT depth times a factor drawn in this range."""
    range_high: tuple[float, float] = (1.05, 1.25)
    """Far depth = a high percentile of the GT depth times a factor drawn in this range."""
    range_percentiles: tuple[float, float] = (1.0, 99.0)
    """GT-depth percentiles the depth range is built on (as COLMAP/views do for sparse points)."""
    scale_jitter: float = 0.25
    """Images are resized by up to (1 + this) times the smallest covering scale, then randomly cropped."""
    rotate_fraction: float = 0.5
    """Share of samples turned by 90, 180 or 270 degrees (cameras rolled to match, exact): the
    epipolar lines of rings of views then run vertically or backwards too (Middlebury's temple is
    photographed with the camera on its side; 0: upright only)."""
    exposure_jitter: float = 0.3
    """Per-view photometric augmentation: gain = exp(U(-a, a)) and gamma = exp(U(-a/2, a/2))."""
    noise_sigma: float = 2.0
    """Per-view Gaussian noise std (8-bit levels) drawn in 0 .. this."""
    min_valid_fraction: float = 0.05
    """Samples whose valid GT covers less than this share of the 1/4 grid are replaced."""
    dtu_interval_scale: float = 4.24
    """MVSNet DTU layout: the cameras' interval (2.5 mm for 192 planes) times this for D=48 (MVSNet: 4.24)."""
    dtu_exclude_scans: tuple[int, ...] = (65,)
    """DTU scans never trained on (scan65 is this project's real test scene)."""
    dtu_lights: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6)
    """DTU light indices used (one light for all views of a sample, as MVSNet)."""
    self_ssim: float = 0.85
    """Self-supervised samples (``--colmap``): weight of (1 - SSIM) / 2 against the L1 colour error."""
    self_smooth: float = 0.05
    """Self-supervised samples: weight of the edge-aware smoothness of the mean-normalised depth."""
    bn_recalibration_samples: int = 64
    """Before export, BatchNorm running statistics are re-estimated as plain averages over this many
    training samples (forward only; 0 keeps the momentum averages of the last steps)."""


__all__ = ["TrainConfig"]
