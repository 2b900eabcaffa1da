"""Fast-MVSNet (Yu & Gao, CVPR 2020) composed from its stages.

Camera convention (fastmvs_cli/geometry.py): ``cam_from_world`` world->camera 4x4, pixel centres at
+0.5, depth = z, grid_sample with align_corners=False and u / W * 2 - 1. Intrinsics are given at the
input resolution; the cost volume uses K/4 (all of fx, fy, cx, cy and the skew scaled by 1/4) and
the Gauss-Newton step K/2, as the reference network does.

Stages (input H x W, V views with the reference first, D hypotheses):

1. features: ``coarse_img_conv`` -> [B, V, 32, H/4, W/4]; ``flow_img_conv`` conv1/conv2 for step 5.
2. sparse cost volume on the 1/8 grid -> [B, 32, D, H/8, W/8] (cost_volume.py).
3. regulariser -> prob_volume = softmax(-cost) over D; coarse_depth = soft argmax [B, 1, H/8, W/8];
   coarse_prob_lowres = 2-bin confidence; coarse_prob = bilinear x2 [B, 1, H/4, W/4].
4. propagation: coarse_depth nearest x2 -> weighted 3x3 sum with learned weights [B, 1, H/4, W/4].
5. Gauss-Newton: propagated depth nearest x2 -> NetworkRun.gn_steps GN steps (the paper: one) ->
   refined_depth [B, 1, H/2, W/2].

``confidence`` is coarse_prob bilinearly upsampled x2 (align_corners=False) to the refined
resolution, the same interpolation the network uses from 1/8 to 1/4.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F

from fastmvs_cli.config import ModelSettings, NetworkTuning
from fastmvs_cli.errors import ViewError
from fastmvs_cli.geometry import scale_intrinsics
from fastmvs_cli.network.cost_volume import variance_cost_volume
from fastmvs_cli.network.features import FeatureNet
from fastmvs_cli.network import kernels
from fastmvs_cli.network.gauss_newton import gauss_newton_fused, gauss_newton_step, gn_feature_map, gn_table
from fastmvs_cli.network.layers import set_batch_stats
from fastmvs_cli.network.parallel import map_chunks, release_free_memory
from fastmvs_cli.network.propagation import PropagationNet, propagate, soft_argmax, two_bin_confidence
from fastmvs_cli.network.regularizer import CostRegularizer


@dataclass
class FeatureSet:
    """Per-image feature maps, computed once and reusable for several reference views.

    coarse: [B, V, 32, H/4, W/4] (cost volume); gn_conv1: [B, V, 16, H/2, W/2] and
    gn_conv2: [B, V, 32, H/4, W/4] (Gauss-Newton features, conv2 not yet resized). The maps are
    stored channels-last in memory (what the feature nets produce and the samplers read); other
    layouts work too, with a copy.
    """

    coarse: torch.Tensor
    gn_conv1: torch.Tensor
    gn_conv2: torch.Tensor

    @property
    def num_views(self) -> int:
        return self.coarse.shape[1]

    def select(self, index: list[int]) -> "FeatureSet":
        """The views at ``index`` (in that order), e.g. [ref, src1, src2, ...]."""
        return FeatureSet(*(_stack_views([t[:, i] for i in index]) for t in (self.coarse, self.gn_conv1, self.gn_conv2)))

    @staticmethod
    def cat(sets: list["FeatureSet"], buffer=None) -> "FeatureSet":
        """Concatenate along the view axis (e.g. cached single-image sets -> one [B, V, ...] set).
        buffer: optional ``(name, shape, dtype, device) -> tensor`` giving reusable output memory (Scratch)."""
        return FeatureSet(*(_stack_views([x for s in sets for x in getattr(s, k).unbind(1)], buffer and
                                         (lambda shape, dtype, device, k=k: buffer("features." + k, shape, dtype, device)))
                            for k in ("coarse", "gn_conv1", "gn_conv2")))

    def to(self, *args, **kwargs) -> "FeatureSet":
        return FeatureSet(*(t.to(*args, **kwargs) for t in (self.coarse, self.gn_conv1, self.gn_conv2)))


def _stack_views(maps: list[torch.Tensor], buffer=None) -> torch.Tensor:
    """[B, C, H, W] maps -> [B, V, C, H, W] with channels-last memory ([B, V, H, W, C] contiguous).
    buffer: optional ``(shape, dtype, device) -> tensor`` for the output memory."""
    hwc = [m.permute(0, 2, 3, 1) for m in maps]
    if buffer is None:
        return torch.stack(hwc, 1).permute(0, 1, 4, 2, 3)
    b, h, w, c = hwc[0].shape
    out = buffer((b, len(hwc), h, w, c), hwc[0].dtype, hwc[0].device)
    return torch.stack(hwc, 1, out=out).permute(0, 1, 4, 2, 3)


class Scratch:
    """Reusable inference buffers by name: the same memory for the same-sized tensor in every view
    of a run. Large tensors otherwise come fresh from the OS each time (glibc maps them), and
    first-touch page faults cost about as much as the arithmetic (measured on a 49-view DTU run:
    21 M minor faults, 34 s of system time). Only for buffers whose contents do not outlive a view."""

    def __init__(self):
        self._buffers: dict[str, torch.Tensor] = {}

    def __call__(self, name: str, shape, dtype, device=None) -> torch.Tensor:
        t = self._buffers.get(name)
        device = torch.device(device or "cpu")
        if t is None or tuple(t.shape) != tuple(shape) or t.dtype != dtype or t.device != device:
            with torch.inference_mode(False):   # a plain tensor, usable inside and outside inference mode
                t = torch.empty(shape, dtype=dtype, device=device)
            self._buffers[name] = t
        return t


@dataclass
class NetworkRun:
    """How the network is executed in one run (inference or training): everything a forward pass
    needs besides the layers and the weights' settings, so the module itself holds no run state.
    The results do not depend on ``tuning`` or ``scratch``."""

    precision: torch.dtype = torch.float32
    """dtype of the feature nets, the regulariser and the propagation net (autocast; bfloat16 on CPU
    or CUDA, float16 on CUDA; devices.resolve_precision); the cost volume, softmax and GN stay float32."""
    tuning: NetworkTuning = NetworkTuning()
    """Chunk sizes, the Gauss-Newton epsilon and memory trimming (config.NetworkTuning)."""
    scratch: Scratch | None = None
    """Reusable buffers for the cost volume, the Gauss-Newton tables and concatenated cached features
    (one per run over many views); None: fresh memory each forward (lower peak)."""
    gn_steps: int = 1
    """Gauss-Newton steps of stage 5 (the paper and its training: one; inference takes
    config.NetworkConfig.gn_steps through estimator.load_estimator)."""
    record_times: bool = False
    """On CUDA, synchronise around each stage so that ``stage_times`` is exact."""
    stage_times: dict[str, float] = field(default_factory=dict)
    """Seconds per stage of the last forward: features (forward only), cost_volume, regularizer,
    propagation, gauss_newton (written by the network)."""

    def settings(self) -> "NetworkRun":
        """A new run with this one's precision, tuning and Gauss-Newton steps, and none of its state
        (buffers, timings, CUDA synchronisation): how another estimator of the same weights' kind runs
        as this one does (adapted weights, a Ray actor)."""
        return NetworkRun(precision=self.precision, tuning=self.tuning, gn_steps=self.gn_steps)


class FastMVSNet(nn.Module):
    """The network. Parameter names follow the official checkpoint (without ``module.``), except
    that the checkpoint's ``upnet`` is ``propagation`` here (see fastmvs_cli/weights.py). It holds
    its layers and ``settings`` (input normalisation and BatchNorm mode, part of the weights);
    how a pass runs (precision, buffers, chunk sizes, timings) comes with each call as a NetworkRun."""

    def __init__(self, settings: ModelSettings = ModelSettings(), bn_eps: float = NetworkTuning.bn_eps):
        super().__init__()
        self.coarse_img_conv = FeatureNet(bn_eps)
        self.coarse_vol_conv = CostRegularizer(32, bn_eps)
        self.propagation = PropagationNet(bn_eps)
        self.flow_img_conv = FeatureNet(bn_eps)
        self.settings = settings
        self.apply_settings(settings)

    @staticmethod
    @contextlib.contextmanager
    def _stage(name: str, device: torch.device, run: NetworkRun):
        if device.type == "cpu" and run.tuning.trim_memory:
            release_free_memory()
        sync = device.type == "cuda" and run.record_times
        if sync:
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        try:
            yield
        finally:
            if sync:
                torch.cuda.synchronize(device)
            run.stage_times[name] = run.stage_times.get(name, 0.0) + time.perf_counter() - t0

    # -- settings ----------------------------------------------------------------------------------
    def apply_settings(self, settings: ModelSettings) -> None:
        """Set input normalisation and BatchNorm mode from ``settings``."""
        if settings.input_norm not in ("raw", "per_image"):
            raise ValueError(f"unknown input_norm {settings.input_norm!r}")
        if settings.bn_mode not in ("eval", "train"):
            raise ValueError(f"unknown bn_mode {settings.bn_mode!r}")
        self.settings = settings
        set_batch_stats(self, settings.bn_mode == "train")

    def normalize(self, images: torch.Tensor) -> torch.Tensor:
        """Raw BGR 0-255 images [..., 3, H, W] -> network input per settings.input_norm.

        'per_image': each image and channel to zero mean and unit standard deviation (population
        std over H x W, + 1e-8), as MVSNet-style data loaders do.
        """
        images = images.float()
        if self.settings.input_norm == "raw":
            return images
        mean = images.mean(dim=(-2, -1), keepdim=True)
        std = images.var(dim=(-2, -1), keepdim=True, unbiased=False).sqrt()
        return (images - mean) / (std + 1e-8)

    @staticmethod
    def _autocast(device: torch.device, precision: torch.dtype):
        if precision == torch.float32:
            return contextlib.nullcontext()
        if precision == torch.float16 and device.type != "cuda":
            raise ValueError("float16 needs CUDA; use bfloat16 on a CPU")
        return torch.autocast(device.type, dtype=precision)

    # -- stages ------------------------------------------------------------------------------------
    def extract_features(self, images: torch.Tensor, run: NetworkRun | None = None) -> FeatureSet:
        """images: [B, V, 3, H, W] raw BGR 0-255 -> FeatureSet of every view (``run``: its precision).

        With running BatchNorm statistics the images go through one at a time (lower peak memory,
        same result); with batch statistics (bn_mode 'train', or training) all B*V images form one
        batch, as in the reference. At inference on CPU the (image, net) jobs are shared out among
        worker threads (network/parallel.py).
        """
        precision = (run or NetworkRun()).precision
        b, v, _, h, w = images.shape
        n = b * v
        flat = images.reshape(n, 3, h, w)
        one_by_one = not self.training and self.settings.bn_mode == "eval"
        groups = [(i, i + 1) for i in range(n)] if one_by_one else [(0, n)]
        # outputs written in place, channels-last: [B*V, h, w, C] buffers seen as [B, V, C, h, w]
        dtype = torch.float32
        bufs = {"coarse": images.new_empty(n, h // 4, w // 4, 32, dtype=dtype),
                "gn_conv1": images.new_empty(n, h // 2, w // 2, 16, dtype=dtype),
                "gn_conv2": images.new_empty(n, h // 4, w // 4, 32, dtype=dtype)}

        def job(item):
            net_name, (i0, i1) = item
            with self._autocast(images.device, precision):
                x = self.normalize(flat[i0:i1]).contiguous(memory_format=torch.channels_last)
                if net_name == "coarse":
                    bufs["coarse"][i0:i1] = self.coarse_img_conv(x, need_conv1=False)[1].permute(0, 2, 3, 1)
                else:
                    c1, c2 = self.flow_img_conv(x)
                    bufs["gn_conv1"][i0:i1] = c1.permute(0, 2, 3, 1)
                    bufs["gn_conv2"][i0:i1] = c2.permute(0, 2, 3, 1)

        workers = None if images.device.type == "cpu" else 1
        map_chunks(job, [(net, g) for g in groups for net in ("coarse", "flow")], workers)

        def unflat(t):  # [B*V, h, w, C] -> [B, V, C, h, w] view
            return t.view(b, v, *t.shape[1:]).permute(0, 1, 4, 2, 3)
        return FeatureSet(unflat(bufs["coarse"]), unflat(bufs["gn_conv1"]), unflat(bufs["gn_conv2"]))

    def forward(self, images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor,
                depth_values: torch.Tensor, run: NetworkRun | None = None) -> dict[str, torch.Tensor]:
        """images: [B, V, 3, H, W] raw BGR 0-255 floats, reference first; K: [B, V, 3, 3] at input
        resolution; cam_from_world: [B, V, 4, 4]; depth_values: [B, D] increasing (evenly spaced, or not: inverse depth).
        run: how to execute it (NetworkRun; None: float32, default tuning, fresh memory); its
        stage_times receive this pass's seconds per stage.

        Returns (B leading everywhere): prob_volume [B, D, H/8, W/8], coarse_depth and
        coarse_prob_lowres [B, 1, H/8, W/8], coarse_prob and coarse_depth_up [B, 1, H/4, W/4],
        prop_logits and prop_weights [B, 9, H/4, W/4], propagated_depth [B, 1, H/4, W/4],
        refined_depth and confidence [B, 1, H/2, W/2].
        """
        check_inputs(images, K, cam_from_world, depth_values)
        run = run or NetworkRun()
        run.stage_times = {}
        with self._stage("features", images.device, run):
            features = self.extract_features(images, run)
        t_features = run.stage_times["features"]
        out = self.forward_from_features(images[:, 0], features, K, cam_from_world, depth_values, run)
        run.stage_times = {"features": t_features, **run.stage_times}
        return out

    def forward_from_features(self, ref_images: torch.Tensor, features: FeatureSet, K: torch.Tensor,
                              cam_from_world: torch.Tensor, depth_values: torch.Tensor,
                              run: NetworkRun | None = None) -> dict[str, torch.Tensor]:
        """Like forward, from precomputed features. ref_images: [B, 3, H, W] raw (for the propagation
        net); features: FeatureSet with V views, reference first; other arguments as in forward."""
        run = run or NetworkRun()
        run.stage_times = {}
        tuning, scratch, precision = run.tuning, run.scratch, run.precision
        b, _, h, w = ref_images.shape
        v = features.num_views
        if K.shape[:2] != (b, v) or cam_from_world.shape[:2] != (b, v):
            raise ValueError(f"K {tuple(K.shape)} / cam_from_world {tuple(cam_from_world.shape)} do not match "
                             f"{v} views of batch {b}")
        if v < 2:
            raise ViewError("Fast-MVSNet needs at least one source view besides the reference")
        _check_size_and_depths(h, w, depth_values)
        K = K.float()
        cam_from_world = cam_from_world.float()
        depth_values = depth_values.float()
        out: dict[str, torch.Tensor] = {}
        dev = ref_images.device

        # 2. sparse cost volume, 3. regularisation and soft argmax (1/8 grid)
        with self._stage("cost_volume", dev, run):
            cost = variance_cost_volume(features.coarse[:, 0], features.coarse[:, 1:], scale_intrinsics(K, 0.25),
                                        cam_from_world, depth_values, tuning.cost_chunk_points,
                                        buffer=scratch and (lambda shape, dtype: scratch("cost", shape, dtype)))
        with self._stage("regularizer", dev, run), self._autocast(dev, precision):
            if precision != torch.float32 and not self.training:
                cost = cost.to(precision)   # once, not once per first-layer convolution
            reg = self.coarse_vol_conv(cost)
            del cost
            prob = torch.softmax(-reg.float().squeeze(1), dim=1)      # [B, D, h8, w8]
            del reg
        coarse_depth = soft_argmax(prob, depth_values)                 # [B, 1, h8, w8]
        conf_low = two_bin_confidence(prob, coarse_depth, depth_values)
        out.update(prob_volume=prob, coarse_depth=coarse_depth, coarse_prob_lowres=conf_low)
        out["coarse_prob"] = F.interpolate(conf_low, scale_factor=2, mode="bilinear", align_corners=False)
        depth_up = F.interpolate(coarse_depth, scale_factor=2, mode="nearest")
        out["coarse_depth_up"] = depth_up

        # 4. learned propagation (1/4)
        with self._stage("propagation", dev, run):
            with self._autocast(dev, precision):
                x = self.normalize(ref_images).contiguous(memory_format=torch.channels_last)
                logits = self.propagation(x).float()
            weights = torch.softmax(logits, dim=1)
            propagated = propagate(depth_up, weights)
        out.update(prop_logits=logits, prop_weights=weights)
        out["propagated_depth"] = propagated

        # 5. Gauss-Newton refinement (1/2)
        with self._stage("gauss_newton", dev, run):
            depth_half = F.interpolate(propagated, scale_factor=2, mode="nearest")
            if kernels.usable(depth_half, features.gn_conv1, features.gn_conv2, K, cam_from_world,
                              channels=features.gn_conv1.shape[2] + features.gn_conv2.shape[2]):
                out["refined_depth"] = gauss_newton_fused(
                    depth_half, features.gn_conv1, features.gn_conv2, scale_intrinsics(K, 0.5), cam_from_world,
                    tuning.gn_eps, buffer=scratch and (lambda shape, dtype: scratch("gn", shape, dtype)),
                    steps=run.gn_steps)
            else:
                out["refined_depth"] = self._gauss_newton_torch(depth_half, features, K, cam_from_world, tuning,
                                                                run.gn_steps)
        out["confidence"] = F.interpolate(out["coarse_prob"], scale_factor=2, mode="bilinear", align_corners=False)
        return out

    @staticmethod
    def _gauss_newton_torch(depth_half, features: FeatureSet, K, cam_from_world, tuning: NetworkTuning,
                            steps: int = 1) -> torch.Tensor:
        """Stage 5 with the pure-torch gauss_newton_step (training, CUDA, no C compiler)."""
        ref_feat = gn_feature_map(features.gn_conv1[:, 0], features.gn_conv2[:, 0])
        src = [(lambda i=i: gn_table(features.gn_conv1[:, i], features.gn_conv2[:, i]))
               for i in range(1, features.num_views)]
        return gauss_newton_step(depth_half, ref_feat, src, scale_intrinsics(K, 0.5),
                                 cam_from_world, tuning.gn_chunk_points, tuning.gn_eps, steps=steps)


def check_inputs(images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor,
                 depth_values: torch.Tensor) -> None:
    """Shape checks at the public entry point (user-facing errors where the cause is the input)."""
    if images.dim() != 5 or images.shape[2] != 3:
        raise ValueError(f"images must be [B, V, 3, H, W], got {tuple(images.shape)}")
    b, v, _, h, w = images.shape
    if tuple(K.shape) != (b, v, 3, 3):
        raise ValueError(f"K must be [B, V, 3, 3] = [{b}, {v}, 3, 3], got {tuple(K.shape)}")
    if tuple(cam_from_world.shape) != (b, v, 4, 4):
        raise ValueError(f"cam_from_world must be [{b}, {v}, 4, 4], got {tuple(cam_from_world.shape)}")
    if depth_values.dim() != 2 or depth_values.shape[0] != b:
        raise ValueError(f"depth_values must be [B, D] with B = {b}, got {tuple(depth_values.shape)}")
    _check_size_and_depths(h, w, depth_values)


def _check_size_and_depths(h: int, w: int, depth_values: torch.Tensor) -> None:
    if h % 64 or w % 64:
        raise ViewError(f"network images must be multiples of 64 pixels, got {w}x{h}; "
                        "crop or resize them (SceneConfig.multiple)")
    d = depth_values.shape[1]
    if d < 8 or d % 8:
        raise ViewError(f"the number of depth hypotheses must be a positive multiple of 8, got {d}; use --num-depth")
    steps = depth_values[:, 1:] - depth_values[:, :-1]
    if not bool((steps > 0).all()):
        raise ViewError("depth hypotheses must increase; check --depth-min / --depth-interval")
