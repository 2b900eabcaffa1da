"""All defaults live here: frozen dataclasses, one documented field each.

The CLI takes its defaults from these classes and never repeats a number. Resolved settings
are saved as JSON beside the outputs (``asdict``), so a result always says how it was made.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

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
    num_depth: int = 96
    """Number D of depth hypotheses; must be a multiple of 8."""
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
    """The near depth is percentile_low * margin_low (COLMAP: 0.75; 0.9/1.1 brackets DTU like its 425-935 mm)."""
    margin_high: float = 1.1
    """The far depth is percentile_high * margin_high (COLMAP: 1.25)."""
    tail_fraction: float = 0.1
    """Before the percentiles, a near or far tail of at most this share of a view's points is dropped
    when a gap in log-depth separates it from the rest (see tail_gap): a few far background points
    seen by a view must not stretch its fixed D planes (dtu_scan65: up to 6 % of a view's points)."""
    tail_gap: float = 1.0
    """A tail is separated when the log-depth gap exceeds this times the log-depth span of the
    central 80 % of the view's points (scale-free: wide scenes tolerate wider gaps) ..."""
    tail_min_ratio: float = 1.2
    """... and the far/near depth ratio across the gap exceeds this."""
    min_points: int = 10
    """Views observing fewer sparse points get their range from their neighbours (with a warning)."""
    depth_sampling: str = "auto"
    """Spacing of the D hypotheses (views.DepthRange.values): 'linear' (even in depth, Fast-MVSNet's
    own), 'inverse' (even in 1/depth: dense near, sparse far), or 'auto' (inverse only where
    depth_max / depth_min is at least inverse_ratio, linear elsewhere). Measured (docs/measurements.md,
    "Wide depth ranges (issue 16.2)"): ranges stretched by far background (far/near 4-8) keep 2-4x
    more points within 1 % with inverse planes; at far/near up to 3.6 (every real view we have)
    inverse is no better than linear, and on narrow ranges slightly worse (lund_door 89.2 -> 87.0 %)."""
    inverse_ratio: float = 4.0
    """'auto' sampling: a view's range is sampled in inverse depth when far/near reaches this (above
    the widest real view we measured, entry-P10's 3.6, where inverse is not better)."""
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
    score_pair_budget: int = 4_000_000
    """MVSNet score: observation pairs evaluated at most (about 1 s). The score sums over the pairs of
    each point's observations, t(t-1)/2 for a track of t views, so long tracks make it quadratic
    (a 100-view object ring: 19 M pairs, 400 views: 1.2 G). Models with more pairs than this score a
    sample of their long-track points, each with probability min(1, c / pairs) and weighted by its
    inverse (an unbiased estimate of every score; c from the budget), so the cost stays linear in
    the observations; models within the budget (every real project we have) are scored exactly."""
    score_exact_track: int = 16
    """... points observed by at most this many views are always scored exactly."""
    fill_min_overlap: float = 0.3
    """Views short of ``num_src`` sources by shared points are filled by view geometry with views that
    see at least this share of what they see (``views.geometric_scores``) ..."""
    fill_angles: tuple[float, float] = (1.0, 30.0)
    """... at triangulation angles (degrees) in this range. Wider sources make the depth maps worse
    (filling templeSparseRing's views with their 40-56 degree neighbours: 96.1 -> 93.5 % of sparse
    points within 1 %), so a capture without closer views keeps fewer sources."""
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
    object ring shot upside down; upright photos looking up less than that (castle-P30: 11 degrees)
    are never turned."""
    ring_min_in_plane: float = 0.3
    """A view is turned only when up's component in its image plane is at least this long (up is a
    unit vector): a camera looking nearly along up has no reliable roll."""


@dataclass(frozen=True)
class NetworkConfig:
    """Inference settings of Fast-MVSNet."""

    device: str = "auto"
    """'auto' (CUDA when present), 'cpu' or 'cuda[:k]'."""
    precision: str = "auto"
    """Arithmetic of the feature nets, the regulariser and the propagation net (devices.resolve_precision):
    'float32'; 'bfloat16' (fast on CPUs with AMX / AVX512-BF16 and on CUDA); 'float16' (CUDA only);
    'auto': bfloat16 on a CPU with bfloat16 units, except for the official checkpoint (float32: its
    golden reference outputs are float32 and bfloat16 moves 16 % of the depths by > 0.05 mm, although
    the accuracy is the same), else float32. The cost volume, softmax, soft argmax and Gauss-Newton
    step always run in float32."""
    weights: str | None = None
    """Weights file; None: the project's own default weights in weights/."""


#: Architecture tag written into our weights' JSON; a file with another tag is refused.
FASTMVSNET_ARCH = "fastmvsnet-v1"

#: The project's default weights (safetensors + JSON of ModelSettings beside it), at the repo root.
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "fastmvsnet.safetensors"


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
    (glibc malloc_trim): about 150 MB lower peak RSS at 1280x960 with two threads."""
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
    """torch CPU threads while fusing (0: leave torch's setting). Fusion is elementwise work on a
    few 100k pixels at a time, which gains little from threads and loses a lot when the cores are
    shared (measured here: 2 threads on 2 busy cores made each op ~100x slower than 1 thread)."""


@dataclass(frozen=True)
class SyntheticConfig:
    """Options of the synthetic data engine (``fastmvs_cli.synthetic.make_scene(**options)``)."""

    fov_deg: float | None = None
    """Horizontal field of view in degrees; None: the kind's default (object 30 like DTU, facade 55, room 65)."""
    distance: float | None = None
    """Object scenes: mean camera distance to the object centre (scene units before ``scale``); None: 5.0."""
    view_step_deg: float = 10.0
    """Object scenes: azimuth step between neighbouring views on a ring (DTU's rows are about 10 degrees)."""
    hemisphere: bool = False
    """Object scenes: spread the views over a hemisphere (random azimuth and elevation) instead of rings."""
    num_objects: int | None = None
    """Object scenes: number of objects on the table; None: random, 1 to 3."""
    scale: float = 1.0
    """Multiply every length (poses, depths, points, mesh) by this; e.g. 100 for mm-like scenes."""
    texture_size: int | None = None
    """Side in texels (a power of two) of each texture tile; None: from the image width (512 at 640, 256 at 320)."""
    texture_richness: float | None = None
    """Contrast of textures, 1 rich .. 0 flat; None: random per material (uniform in 0.3 .. 1)."""
    untextured_fraction: float = 0.1
    """Share of materials that are flat colours (white or grey): untextured surfaces."""
    glossy_fraction: float = 0.0
    """Share of materials with a specular (Blinn-Phong) highlight that moves with the view."""
    specular: tuple[float, float] = (0.3, 0.8)
    """Range of the specular strength of glossy materials."""
    photos: str | None = None
    """Folder of photos to use as textures (jpg/png/...); see photo_fraction."""
    photo_fraction: float = 0.5
    """Share of the textured materials that use a random photo from ``photos`` (when given)."""
    ambient: float = 0.35
    """Ambient light (share of the albedo lit without the directional light)."""
    light_jitter_deg: float = 25.0
    """The directional light moves per view: random angle (degrees) around a light above and behind the camera."""
    light_strength: tuple[float, float] = (0.7, 1.0)
    """Range of the per-view directional light strength."""
    shadows: bool = True
    """Cast shadows from the directional light (one more ray per pixel)."""
    exposure_sigma: float = 0.0
    """Per-view exposure: gain = exp(N(0, sigma)); 0 = the same exposure in every view."""
    noise_sigma: float = 0.0
    """Sensor noise: std of Gaussian read noise in 8-bit levels (shot noise scales with it)."""
    blur_sigma: float = 0.0
    """Per-view Gaussian blur, sigma (pixels) drawn uniformly in 0 .. blur_sigma."""
    jpeg_quality: int | None = None
    """Write images as JPEG at this quality (artefacts); None: lossless PNG."""
    supersample: int = 1
    """Colour rays per pixel side (2 = 2x2 samples, anti-aliased edges); depth always from the centre ray."""
    points_per_view: int = 300
    """Sparse points sampled on the visible surface of each view (then tracked over all views)."""
    min_track: int = 2
    """Keep sparse points observed by at least this many images."""
    max_view_angle_deg: float = 80.0
    """An observation needs the viewing ray within this angle of the surface normal (SfM fails at grazing angles)."""
    keypoint_noise_px: float = 0.0
    """Std of Gaussian noise added to the stored keypoints (the 3D points stay exact)."""
    shuffle_ids: bool = False
    """Give images non-contiguous ids that are not in name order (as in dtu_scan65)."""
    camera_per_image: bool = False
    """One COLMAP camera per image (like DTU) instead of one shared camera."""
    dense_points: bool = True
    """Write gt/points.ply: the union of the unprojected GT depth maps, voxel-downsampled."""
    background: tuple[float, float, float] = (0.08, 0.08, 0.09)
    """Colour (linear RGB 0..1) of pixels where no surface is hit (depth 0)."""
    roll_deg: float = 0.0
    """Roll of every camera about its optical axis (degrees) on top of the small random one: 90 =
    the camera on its side, as in Middlebury's temple (epipolar lines of a ring then run vertically)."""
    half_turn_every: int = 0
    """Every k-th camera (views 0, k, 2k, ...; 0: none) rolled a further 180 degrees: a photo set
    with some pictures taken upside down, like templeSparseRing's last five."""
    table: bool = True
    """Object scenes: the objects stand on a textured table; False: they float in front of the
    background (a turntable shot on black cloth, like Middlebury's temple)."""
    relief: float = 0.0
    """Object scenes: amplitude (share of the radius) of fine geometric relief on blobs and columns:
    texture from shading alone, like carved white stone; 0: smooth surfaces."""
    colonnade_fraction: float = 0.0
    """Object scenes: chance that an object is a temple-like colonnade (stepped base, fluted columns,
    roof) instead of a blob, box, cylinder, ..."""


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
    share of the views that see it in frame (1: exact visual hull; DTU's masks are a little tight:
    1.0 keeps 4,005 of the 5,251 listed scan65 points, 0.9 keeps 5,132 and 10 others)."""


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
    bfloat16 on a CPU with bfloat16 units (a 320x256 step 1.0 -> 0.65 s on this project's Xeon, same
    loss to 0.3 %), float32 elsewhere."""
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
    photographed with the camera on its side; 0: upright only, as before session 3)."""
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


def replace_some(cfg: Any, **overrides: Any) -> Any:
    """Copy of ``cfg`` with the overrides that are not None applied (CLI options left unset)."""
    names = {f.name for f in fields(cfg)}
    kw = {k: v for k, v in overrides.items() if v is not None and k in names}
    return type(cfg)(**{**asdict(cfg), **kw})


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
    "SyntheticConfig",
    "TrainConfig",
    "to_dict",
    "replace_some",
    "field",
]
