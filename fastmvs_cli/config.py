"""The runtime defaults users see: frozen dataclasses, one documented field each.

The CLI takes its defaults from these classes and never repeats a number. The recipes of
training and of the synthetic engine live beside what uses them (:mod:`fastmvs_cli.train.config`,
:mod:`fastmvs_cli.synthetic.config`); :func:`replace_some` and :func:`from_dict` serve those too. Resolved settings
are saved as JSON beside the outputs (``asdict``), so a result always says how it was made.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from fastmvs_cli.errors import ConfigError

#: Name of the default workspace folder, created inside the project folder (never in images/).
DEFAULT_WORKSPACE_NAME = "fastmvs"


@dataclass(frozen=True)
class SceneConfig:
    """How a COLMAP project becomes network-ready pinhole views."""

    max_size: int = 1280
    """Longest image side after resizing (1600x1200 DTU -> 1280x960, as in the paper)."""
    multiple: int = 64
    """The network input is a multiple of this on each side (three stride-2 3D stages on 1/8)."""
    upscale: bool = False
    """Allow images smaller than ``max_size`` to be upscaled (never done unless asked)."""
    pad: str = "edge"
    """How the resized image becomes a multiple of ``multiple``: ``"edge"`` (pad by replicating the
    border pixels) or ``"reflect"`` (pad by mirroring them); the depth and confidence maps are
    cropped back, so every pixel of the resized image has depth (maps are ceil(W1/2) x ceil(H1/2)).
    ``"crop"``: the reference's centre crop to a multiple, dropping up to ``multiple - 1`` columns
    and rows (docs/measurements.md, "Whole frame (issue 16.4)")."""


@dataclass(frozen=True)
class ViewConfig:
    """Source-view selection and depth hypotheses per reference view."""

    num_src: int = 4
    """Number of source views per reference view (MVSNet score, best first)."""
    num_depth: int | None = None
    """Number D of depth hypotheses (a multiple of 8); None: ``planes_per_640`` per 640 pixels of the
    view's longest side (48 at 640, 96 at 1280: the official network's training and test settings),
    at least ``min_planes``. At a fixed D, finer planes on smaller images made every real scene
    worse (docs/measurements.md, "Depth planes by image size")."""
    planes_per_640: int = 48
    """Depth hypotheses per 640 pixels of the network image's longest side when num_depth is None."""
    min_planes: int = 32
    """Fewest depth hypotheses of the automatic D (images under 374 pixels: at 320 pixels the real
    scenes were as good with 32 planes as with 24, a synthetic object ring much better with 48)."""
    depth_min: float | None = None
    """Fixed near depth (scene units); None: from the view's sparse points."""
    depth_max: float | None = None
    """Fixed far depth (scene units); None: from the view's sparse points."""
    depth_interval: float | None = None
    """Fixed spacing of the hypotheses; then depth_max = depth_min + (D - 1) * interval."""
    percentile_low: float = 1.0
    """Low percentile of the view's sparse point depths (COLMAP uses 1)."""
    percentile_high: float = 99.0
    """High percentile of the view's sparse point depths (COLMAP uses 99)."""
    margin_low: float = 0.9
    """The near depth is percentile_low * margin_low (COLMAP: 0.75)."""
    margin_high: float = 1.1
    """The far depth is percentile_high * margin_high (COLMAP: 1.25)."""
    tail_fraction: float = 0.1
    """Before the percentiles, a near or far tail of at most this share of a view's points is dropped
    when a gap in log-depth separates it from the rest (see tail_gap): a few far background points
    seen by a view must not stretch its fixed D planes."""
    tail_gap: float = 1.0
    """A tail is separated when the log-depth gap exceeds this times the log-depth span of the
    central 80 % of the view's points (scale-free: wide scenes tolerate wider gaps) ..."""
    tail_min_ratio: float = 1.2
    """... and the far/near depth ratio across the gap exceeds this."""
    tail_keep_area: float = 0.075
    """A separated tail is kept when the cells of a tail_grid x tail_grid grid over the image that
    hold no other point of the view and two or more of its own at like depths (tail_cell_agree) make
    up at least this share of the picture (5 of 64 cells): trimmed, that part of the picture would
    get no surface in range. A far wall behind the object: 6-15 cells; DTU's stray background
    points: at most 4; 2 % far outliers (random pixels, 3-10x the median depth) on the real scenes: at
    most 3. Above 1: trim every separated tail."""
    tail_cell_agree: float = 1.2
    """Depth ratio within which two of a tail's points in one cell count as a surface there."""
    tail_grid: int = 8
    """Cells per image side for tail_keep_area."""
    min_points: int = 10
    """Views observing fewer sparse points get their range from their neighbours (with a warning)."""
    depth_sampling: str = "auto"
    """Spacing of the D hypotheses (views.DepthRange.values): 'linear' (even in depth, Fast-MVSNet's
    own), 'inverse' (even in 1/depth: dense near, sparse far), or 'auto' (inverse only where
    depth_max / depth_min is at least inverse_ratio, linear elsewhere): inverse planes help ranges
    stretched by far background and not narrow ones (docs/measurements.md, "Wide depth ranges (issue 16.2)")."""
    inverse_ratio: float = 4.0
    """'auto' sampling: a view's range is sampled in inverse depth when far/near reaches this."""
    inverse_end_margin: float = 0.1
    """A range sampled in inverse depth reaches at least this share of its inverse-depth span
    beyond the sparse points' percentiles at each end (about 5 of 48 planes; the margins above give
    a far wall less than one): a surface on the volume's last planes gets no depth. 0: off."""
    second_pass_ratio: float | None = None
    """Second pass for wide ranges: views whose far/near is at least this are run twice, the second
    time over the range narrowed to their confident first-pass depths (see the second_pass_*
    fields; views.narrowed_range). None: off."""
    second_pass_percentiles: tuple[float, float] = (2.0, 98.0)
    """Second pass: low and high percentiles of the confident first-pass depths ..."""
    second_pass_margin: float = 0.1
    """... widened by this share (near * (1 - m), far * (1 + m)) and kept within the first range ..."""
    second_pass_min_confidence: float = 0.3
    """... where the first pass's confidence is at least this (fewer than 5 % of the pixels: no second pass)."""
    theta0: float = 5.0
    """MVSNet view-selection score: preferred triangulation angle in degrees."""
    sigma_low: float = 1.0
    """Score width (degrees) below theta0."""
    sigma_high: float = 10.0
    """Score width (degrees) above theta0."""
    min_score: float = 1.0
    """Sources need at least this score (about one shared point seen at theta0): a view at the same
    position (theta = 0, e.g. templeSparseRing's first and eleventh) scores ~0 and adds nothing.
    Views scoring 0 are never chosen; if no view reaches min_score, any with a score > 0 are used."""
    min_score_ratio: float = 0.05
    """Sources after the second need at least this share of the best source's score: a view at the
    end of a walk shares most with one or two neighbours, and sources scoring 0.3-3 % of the best
    (entry-P10's last two views) made its depth worse (docs/measurements.md, "Weak sources"); the
    second is kept whatever its score (templeSparseRing's view 14: 96.1 % within 1 % with one
    source, 97.4 % with a second at 1 %). Views that fall short are filled by view geometry like
    those of a thin model (fill_min_overlap)."""
    score_pair_budget: int = 4_000_000
    """MVSNet score: observation pairs evaluated at most. The score sums over the pairs of each
    point's observations, t(t-1)/2 for a track of t views, so long tracks make it quadratic. Models
    with more pairs than this score a sample of their long-track points, each with probability
    min(1, c / pairs) and weighted by its inverse (an unbiased estimate of every score; c from the
    budget), so the cost stays linear in the observations; models within the budget are scored exactly."""
    score_exact_track: int = 16
    """... points observed by at most this many views are always scored exactly."""
    fill_min_overlap: float = 0.3
    """Views short of ``num_src`` sources by shared points are filled by view geometry with views that
    see at least this share of what they see (``views.geometric_scores``) ..."""
    fill_angles: tuple[float, float] = (1.0, 30.0)
    """... at triangulation angles (degrees) in this range. Wider sources make the depth maps worse,
    so a capture without closer views keeps fewer sources."""
    upright: bool = True
    """Turn views a quarter at a time so that up (from a ring of cameras, see
    fastmvs_cli.orientation) is at the top of the image before the network; depth maps are turned
    back. Scenes whose camera layout does not tell up are left as they are."""
    ring_spread: float = 0.2
    """Ring test: the second spread of the camera centres at least this times the first (not a line)."""
    ring_flatness: float = 0.2
    """Ring test: the third spread at most this times the second (a thin plane)."""
    ring_max_look: float = 0.9
    """Ring test: the mean |cos| between the optical axes and the ring's axis at most this (not a
    plane of cameras all facing along its normal, like a room's wall or a facade)."""
    ring_min_look: float = 0.05
    """... and at least this: the cameras look down along the axis clearly enough to give up its sign
    (used only when the images' tops do not give it, see ring_min_top)."""
    ring_min_top: float = 0.5
    """Up's sign from the images themselves: when the mean cosine between the images' tops (camera -y)
    and the ring's axis is at least this in size, they point to one side (upright photos) ..."""
    ring_clear_look: float = 0.5
    """... and where that side disagrees with the side the cameras look down from, the look wins only
    when the cameras clearly look down (mean cosine with the axis at least this: 30 degrees), as an
    object ring shot upside down; upright photos looking up less than that are never turned."""
    ring_min_in_plane: float = 0.3
    """A view is turned only when up's component in its image plane is at least this long (up is a
    unit vector): a camera looking nearly along up has no reliable roll."""


@dataclass(frozen=True)
class SpatialPropagationConfig:
    """Spatial propagation of the depth stage after the network (fastmvs_cli.spatial_propagation):
    each pixel tries its neighbours' depths and keeps one its sources confirm better. Figures behind
    the defaults: docs/measurements.md, "Spatial propagation after the network"."""

    sweeps: tuple[tuple[int, ...], ...] = ((8,), (4,), (2,))
    """Shifts (pixels of the depth map) tried in each sweep, one sweep after another; each shift
    proposes the depths of the four pixels that far left, right, above and below. (): off."""
    window: int = 3
    """Pixels on a side of the square over which a proposal's photometric error is averaged."""
    margin: float = 0.05
    """A proposal replaces a pixel's depth only where its error is at least this share lower."""


@dataclass(frozen=True)
class NetworkConfig:
    """Inference settings of Fast-MVSNet."""

    device: str = "auto"
    """'auto' (CUDA when present), 'cpu' or 'cuda[:k]'."""
    precision: str = "auto"
    """Arithmetic of the feature nets, the regulariser and the propagation net (devices.resolve_precision):
    'float32'; 'bfloat16' (fast on CPUs with AMX / AVX512-BF16 and on CUDA); 'float16' (CUDA only);
    'auto': bfloat16 on a CPU with bfloat16 units, except for the official checkpoint (float32, the
    arithmetic of its golden reference outputs), else float32. The cost volume, softmax, soft argmax and Gauss-Newton
    step always run in float32."""
    weights: str | None = None
    """Weights file; None: the project's own default weights in weights/."""
    gn_steps: int = 5
    """Gauss-Newton steps of the refinement (the paper: one, as the weights were trained). Each
    further step starts from the depth the last one left, with the same features and the same test
    (an update is kept only where it lowers the feature residual): 1 -> 5 steps took the real
    scenes' sparse points within 1 % up by 0.2-4.3 points (ours) and 0.0-2.0 (official), the
    synthetic scenes' exact-GT pixels by 0.5-1.6; 8 steps add at most 0.3 more. About 0.12 s a
    step per 1280x960 view on 2 CPU cores ("Gauss-Newton steps" in docs/measurements.md)."""
    spatial_propagation: bool = True
    """After the network (and the choice of --adapt), the depth stage's spatial propagation with
    SpatialPropagationConfig's defaults (fastmvs_cli.spatial_propagation); False: the network's depth."""


#: Architecture tag written into our weights' JSON; a file with another tag is refused.
FASTMVSNET_ARCH = "fastmvsnet-v1"


def _default_weights() -> Path:
    """The project's default weights (safetensors + JSON of ModelSettings beside it): the copy an
    installed wheel carries as package data (``fastmvs_cli/default_weights/``, setup.py), else
    ``weights/`` at the top of the checkout this package runs from (a clone or an editable install)."""
    packaged = Path(__file__).resolve().parent / "default_weights" / "fastmvsnet.safetensors"
    if packaged.is_file():
        return packaged
    return Path(__file__).resolve().parents[1] / "weights" / "fastmvsnet.safetensors"


#: The project's default weights (see _default_weights).
DEFAULT_WEIGHTS = _default_weights()


@dataclass(frozen=True)
class ModelSettings:
    """What a set of Fast-MVSNet weights needs to run as trained (saved as JSON beside them)."""

    arch: str = FASTMVSNET_ARCH
    """Architecture tag; must equal FASTMVSNET_ARCH."""
    input_norm: str = "raw"
    """'raw': BGR 0-255 floats as they are; 'per_image': each image and channel to zero mean, unit std."""
    bn_mode: str = "eval"
    """BatchNorm at test time: 'eval' (running statistics) or 'train' (statistics of the batch)."""
    train_num_depth: int = 48
    """Number of depth hypotheses the weights were trained with (informative)."""
    source: str = "fastmvs"
    """Where the weights came from ('official' for the authors' checkpoint)."""


#: Best settings for the authors' checkpoint (shared/golden/README.md): eval-mode BN, raw 0-255 BGR.
OFFICIAL_SETTINGS = ModelSettings(input_norm="raw", bn_mode="eval", train_num_depth=48, source="official")


@dataclass(frozen=True)
class NetworkTuning:
    """Memory/speed knobs of the network's implementation (results do not depend on them)."""

    cost_chunk_points: int = 160_000
    """Samples (source views x 1/8-grid pixels x depths) fetched at once while accumulating the
    cost-volume variance; small enough for the running sums to stay in cache."""
    gn_chunk_points: int = 10_240
    """Pixels of the 1/2-resolution map handled at once (per source view) in the Gauss-Newton step."""
    trim_memory: bool = True
    """On CPU, return memory freed by the previous stage to the system before each stage
    (glibc malloc_trim), which lowers the peak RSS."""
    bn_eps: float = 1e-5
    """BatchNorm epsilon (PyTorch's default, as in the official checkpoint)."""
    gn_eps: float = 1e-6
    """Added to J^T J in the Gauss-Newton step."""


@dataclass(frozen=True)
class FuseConfig:
    """Depth-map fusion (photometric and geometric filters of the paper)."""

    prob: float = 0.1
    """Photometric filter: drop pixels whose confidence is below this."""
    rel_depth: float = 0.01
    """Geometric filter (default rule): a neighbour is consistent when its depth at the projection of
    the pixel's point differs from the point's depth in that neighbour by less than this share
    (|D_j(p') - z_j| / z_j): the same test at any baseline-to-depth ratio."""
    eta: float | None = None
    """Geometric filter, the paper's rule instead: max reprojected inverse-depth discrepancy in
    pixels, f * baseline * |1/D - 1/D'| < eta, with ``views`` counted absolutely (None: the default rule)."""
    views: int = 2
    """Geometric filter: consistent neighbours needed per pixel. Default rule: counted among the
    neighbours that can see the point (in their frame and not hidden behind a nearer surface), so a
    pixel near the edge of the overlap needs min(views, those); at least one always. Paper's rule: absolute."""
    check_views: int | None = None
    """Neighbours checked per view; None: the view's selected sources."""
    cache_maps: int = 16
    """Depth maps kept in memory at once (LRU; about 5 MB each at 640x480); raised to the
    neighbour count + 1 when smaller."""
    cpu_threads: int = 1
    """CPU threads while fusing (the fusion kernel's and torch's; 0: torch's setting). Fusion is
    memory-bound work on a few 100k pixels at a time, which gains little from threads and loses a
    lot when the cores are shared (OpenMP threads wait for a busy core)."""


@dataclass(frozen=True)
class EvalConfig:
    """Scores of depth maps and clouds against ground truth (``fastmvs eval``)."""

    rel_thresholds: tuple[float, ...] = (0.005, 0.01, 0.02)
    """Relative depth errors |d - d_true| / d_true counted as 'within' (0.5 %, 1 %, 2 %)."""
    thresholds: tuple[float, ...] | None = None
    """Absolute thresholds in scene units (depth errors, cloud precision/recall/F-score);
    None: auto_threshold_fractions of the median true depth, rounded to the 1-2-5 series."""
    auto_threshold_fractions: tuple[float, ...] = (0.0015, 0.003, 0.015)
    """Fractions of the median true depth used when ``thresholds`` is None (DTU, ~650 mm: 1, 2, 10 mm)."""
    min_track: int = 3
    """Sparse-point metric: only points observed in at least this many images."""
    min_confidence: float | None = None
    """Only depth pixels whose confidence is at least this (None: every valid pixel)."""
    edge_tolerance: float = 0.05
    """Bilinear depth samples are trusted only where the four neighbours' depths agree within this
    relative spread; ground truth beyond it (depth edges) is left out, estimates fall back to nearest."""
    mesh_samples: int = 1_000_000
    """Points sampled uniformly on a ground-truth mesh for completeness when no GT cloud is given."""
    gt_folder: str = "gt"
    """Ground-truth folder looked for in the project: depth/<stem>.pfm, mesh.ply, points.ply."""
    mask_folder: str = "masks"
    """Object-mask folder looked for in the project (one image per view; non-zero = object)."""
    mask_point_ids_file: str = "points3D_ids_inside_all_masks.txt"
    """Optional file (project or mask folder's parent) listing the sparse point ids on the object."""
    mask_vote: float = 0.9
    """Clouds and sparse points: a point is on the object when it falls in the masks of at least this
    share of the views that see it in frame (1: the exact visual hull, which masks drawn a little
    tight shrink)."""


@dataclass(frozen=True)
class AdaptConfig:
    """Scene adaptation (``reconstruct --adapt``, fastmvs_cli.adapt): the weights fine-tuned on the
    project's own views with the photometric loss (train.selfsup) before the depth stage. The
    training recipe is train.config.TrainConfig's, with the fields below; docs/measurements.md,
    "Scene adaptation (issue 20)", has the figures behind the defaults."""

    minutes: float = 4.5
    """Wall-clock budget of what ``--adapt`` adds to the run: the adaptation (hold-out checks, steps,
    BatchNorm statistics) and what ``choose`` adds to the depth stage (a network pass per view and
    other candidate, adapt.choice_passes, and each candidate's photometric cost), timed on the
    second view before training (adapt.training_budget); the training gets the rest, at least
    ``min_train_minutes``. 0: no adaptation (the base weights, exactly as without --adapt). Sized so
    that a 50-view project on 2 CPU cores takes at most 5 minutes more than without
    (docs/measurements.md, "Three candidates", "Smaller candidates")."""
    min_train_minutes: float = 0.5
    """The training's share of ``minutes`` at least, however long the extra passes will take (a
    project of many views or large images takes longer than ``minutes`` more, as its depth stage does)."""
    max_steps: int = 300
    """Optimizer steps at most (the budget's end on a GPU, where a step takes milliseconds)."""
    lr: float = 2e-5
    """RMSprop learning rate (fine-tuning: 1/25 of training's)."""
    width: int = 320
    """Training crop width (multiple of 64): the images are resized to cover the crop, then cropped
    (a crop larger than the images is shrunk to them, never upsampled)."""
    height: int = 256
    """Training crop height (multiple of 64)."""
    num_depth: int = 48
    """Depth hypotheses per training sample, over each view's own depth range (the weights' D)."""
    num_views: int = 3
    """Views per sample: the reference and two of its own sources."""
    holdout: float = 0.15
    """Share of the reference views held out (every k-th planned view, at least one): the
    photometric loss on them decides when to stop and whether the adapted weights are kept."""
    max_holdout: int = 8
    """Held-out views at most (each check runs the network once per held-out view)."""
    check_every: int = 25
    """Optimizer steps between held-out checks."""
    patience: int = 3
    """Stop after this many checks in a row without a lower held-out loss."""
    min_gain: float = 0.005
    """The adapted weights are used only when their held-out loss is at least this share below the
    base weights'; otherwise the base weights are kept (and the run says so)."""
    bn_recalibration_samples: int = 32
    """BatchNorm running statistics re-estimated on this many training samples of the scene, when the
    budget leaves time for it: one more candidate, kept only when its held-out loss is lower; 0: never."""
    seed: int = 0
    """Seed of the samples' order, sources and crops."""
    prior_weight: float = 0.0
    """Weight of a prior term that keeps the adapted depth near the base weights' depth where the
    reference image is flat (train.selfsup.prior_loss; costs one more forward pass per sample);
    0: none (only TrainConfig.self_smooth guards untextured regions)."""
    cpu_threads: int = 0
    """torch CPU threads while adapting on the CPU; 0: torch's setting (every core, as the depth
    stage). On the idle 2-core machine two threads took 86 steps in 90 s against 61 with one; on
    cores other work keeps busy, one thread is far faster (2-thread steps 5-10x slower there)."""
    choose: bool = True
    """With adapted weights, the depth stage runs more networks on every view (``choice_with``)
    and keeps, per pixel, the depth whose photometric error against the sources is lowest
    (fastmvs_cli.depth_choice): more accurate on every real scene we have than the adapted maps
    alone (docs/measurements.md, "Adapted and base depth, chosen per pixel", "The adapted weights
    mirrored", "Three candidates"). False: the adapted maps, one pass per view."""
    choice_with: str = "both"
    """The other candidates of ``choose``: "both" (two more passes per view), the adapted weights run
    on every view mirrored left to right (DepthEstimator.mirrored: the same geometry, errors
    elsewhere) and the base weights (a per-pixel way back to them where the adaptation hurt);
    "mirrored" or "base" alone (one more pass). "both" was the most accurate on every real and
    rendered kind measured; "mirrored" alone lost the adaptation's gain on the rendered
    far-backdrop kind, where the adapted weights alone are worse than the base weights."""
    choice_window: int = 5
    """Pixels (of the depth map) on a side of the square over which the choice averages the error."""
    choice_margin: float = 0.05
    """Another network's depth replaces the adapted one only where its error is at least this share
    lower (ties and near-ties stay the adapted weights')."""
    choice_max_size: int = 640
    """Longest side of the other candidates' network images: where the depth stage's are larger, the
    other networks run on the views resized to this (a quarter of the pixels at the CLI's 1280 px)
    and their depth and confidence are resized to the adapted maps' size for the choice, so the
    extra passes leave the training its share of the budget; 0: at the depth stage's size."""


@dataclass(frozen=True)
class ReconstructConfig:
    """The whole-project run (``fastmvs reconstruct``)."""

    overwrite: bool = False
    """Recompute views whose depth files already exist and are valid."""
    save_stages: bool = False
    """Also write each view's coarse and propagated depth maps."""
    feature_cache: int = 12
    """Images whose feature maps are kept in memory at once (each image is a source of several views)."""


@dataclass(frozen=True)
class RayConfig:
    """Running depth and fusion on Ray (``--ray``, the ``fastmvs[ray]`` extra; fastmvs_cli.distributed)."""

    address: str | None = None
    """None: no Ray (the local run). ``"local"``: start a Ray instance on this machine; ``"auto"``:
    join the running cluster; ``"ray://host:10001"``: join that cluster through Ray Client."""
    actors: int | None = None
    """Depth actors (each loads the model once and keeps its own feature cache); None: one per GPU
    of the cluster, or one per CPU when it has none."""
    threads: int | None = None
    """torch CPU threads in each actor and fusion task; None: the driver's own count, so that
    float rounding (which depends on it) and hence every file is the same as in a local run."""
    group_views: int = 8
    """Reference views per actor call: consecutive views of the feature-cache order, so an actor
    reuses the features of the images they share; results come back (and the bar moves) per group."""
    images: str = "auto"
    """How actors read images and fusion tasks depth maps: ``"path"`` (the files, a shared or local
    file system), ``"ship"`` (through the object store), ``"auto"`` (path when the whole cluster
    is this machine, else ship)."""
    fuse_window: int = 32
    """Fusion tasks in flight at once: bounds the maps and points the driver waits on."""
    fuse_gpu_share: float = 0.25
    """Share of a GPU each fusion task asks for where the cluster has GPUs (fusion is light
    elementwise work: four tasks share one GPU)."""
    retries: int = 3
    """Restarts of a killed actor and retries of its calls and of a failed fusion task."""
    local_cpus: int | None = None
    """CPUs of the instance ``"local"`` starts (None: all of this machine's)."""
    object_store_mb: int | None = None
    """Object store of the instance ``"local"`` starts, in MiB (None: Ray's default)."""


@dataclass(frozen=True)
class DemoConfig:
    """``fastmvs demo``: the synthetic scene it renders and reconstructs."""

    kind: str = "object"
    """Synthetic scene kind (an object on a table seen from a ring, like DTU)."""
    num_views: int = 12
    """Views rendered."""
    size: tuple[int, int] = (640, 512)
    """Rendered image size (W, H); also the network size."""
    seed: int = 20261213
    """Scene seed (outside the training seeds)."""
    num_depth: int = 48
    """Depth hypotheses (the number the default weights were trained with)."""


def to_dict(cfg: Any) -> dict[str, Any]:
    """JSON-ready dict of a config dataclass (paths as strings)."""
    out = asdict(cfg)
    for k, v in out.items():
        if isinstance(v, Path):
            out[k] = str(v)
    return out


def _check_names(cls: type, names, where: str) -> None:
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(names) - known)
    if unknown:
        raise ConfigError(f"{where}: {cls.__name__} has no field {', '.join(map(repr, unknown))}; "
                          f"use one of {', '.join(sorted(known))}")


def replace_some(cfg: Any, **overrides: Any) -> Any:
    """Copy of ``cfg`` with the overrides that are not None applied (CLI options left unset).
    ConfigError for a name that is not a field of ``cfg``."""
    _check_names(type(cfg), overrides, "replace_some")
    kw = {k: v for k, v in overrides.items() if v is not None}
    return type(cfg)(**{**asdict(cfg), **kw})


def from_dict(cls: type, data: Any, where: str) -> Any:
    """A config ``cls`` from a JSON section (as :func:`to_dict` wrote it; lists become tuples where
    the field's default is a tuple), missing fields at their defaults. ConfigError naming ``where``
    (the file) for a section that is not a dict or names a field ``cls`` does not have."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: the {cls.__name__} section is not a JSON object; delete the file or rerun")
    _check_names(cls, data, where)
    defaults = asdict(cls())
    kw = {k: tuple(v) if isinstance(v, list) and isinstance(defaults[k], tuple) else v for k, v in data.items()}
    return cls(**kw)


__all__ = [
    "DEFAULT_WORKSPACE_NAME",
    "SceneConfig",
    "ViewConfig",
    "NetworkConfig",
    "FASTMVSNET_ARCH",
    "DEFAULT_WEIGHTS",
    "ModelSettings",
    "OFFICIAL_SETTINGS",
    "NetworkTuning",
    "FuseConfig",
    "EvalConfig",
    "AdaptConfig",
    "to_dict",
    "replace_some",
    "from_dict",
    "field",
]
