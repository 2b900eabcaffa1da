"""The depth estimator: a loaded network together with how this process runs it.

The network module (:class:`fastmvs_cli.network.FastMVSNet`) holds only its layers and the
weights' settings. What a run decides lives here instead: the device, the precision, which weights
file it is (its id goes into every view's ``made_with`` record), the implementation tuning,
reusable buffers and the seconds per stage of the last pass (a :class:`NetworkRun`). So one loaded
estimator serves any number of views and projects (``fastmvs_cli.api.reconstruct(model=...)``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import torch

from fastmvs_cli.config import AdaptConfig, ModelSettings, NetworkConfig, NetworkTuning, SpatialPropagationConfig
from fastmvs_cli.network.fastmvsnet import FastMVSNet, FeatureSet, NetworkRun, Scratch


@dataclass
class DepthEstimator:
    """A network ready for inference: ``model`` (eval mode, on ``device``), its ``settings``, its
    weights file and that file's id (weights.weights_id), and the NetworkRun every pass uses."""

    model: FastMVSNet
    settings: ModelSettings
    device: torch.device
    weights_id: str | None = None
    weights_file: Path | None = None
    run: NetworkRun = field(default_factory=NetworkRun)
    adapted_from: str | None = None
    """The weights id of the base weights when these are scene-adapted ones (fastmvs_cli.adapt)."""
    alternative: "DepthEstimator | None" = None
    """Another estimator run on every view too (the base weights of adapted ones): each pixel keeps
    the depth its sources confirm better (fastmvs_cli.depth_choice: errors averaged over
    ``choice_window`` pixels a side; the alternative's must be ``choice_margin`` lower). Its own
    alternative, if any, is one more candidate of this estimator's choice (``candidates``)."""
    mirrored: bool = False
    """Every view run mirrored left to right, the cameras and the world with it, and the outputs
    mirrored back (depth.mirrored_input, geometry.mirror_cameras): the same geometry seen by a
    network that is not mirror-symmetric, so its errors differ (the adapted weights' alternative)."""
    choice_window: int = AdaptConfig.choice_window
    choice_margin: float = AdaptConfig.choice_margin
    choice_max_size: int = 0
    """Longest side of the candidates' network images (depth.candidate_size); 0: the views' own."""
    spatial: SpatialPropagationConfig = field(default_factory=SpatialPropagationConfig)
    """Spatial propagation of every view's depth after the network (and the choice), as the depth
    stage runs it (fastmvs_cli.spatial_propagation); ``SpatialPropagationConfig(sweeps=())``: none."""

    @property
    def precision(self) -> torch.dtype:
        return self.run.precision

    @property
    def stage_times(self) -> dict[str, float]:
        """Seconds per stage of the last pass (NetworkRun.stage_times)."""
        return self.run.stage_times

    @property
    def candidates(self) -> list["DepthEstimator"]:
        """The estimators of the per-pixel choice besides this one, in order: the alternative, its
        alternative, ... ([] without one)."""
        out, alt = [], self.alternative
        while alt is not None:
            out.append(alt)
            alt = alt.alternative
        return out

    @property
    def caches_features(self) -> bool:
        """Whether an image's features can be reused across reference views: only with running
        BatchNorm statistics (with batch statistics they depend on the other images of the batch)."""
        return self.settings.bn_mode == "eval"

    def reuse_buffers(self) -> None:
        """Before many views on the CPU: the same buffers for every view (no page-fault churn) and
        no memory trimming between stages. Results are unchanged; the peak stays at the largest view."""
        if self.device.type == "cpu" and self.run.scratch is None:
            self.run.scratch = Scratch()
            self.run.tuning = dataclasses.replace(self.run.tuning, trim_memory=False)
            for alt in self.candidates:
                if alt.device == self.device:  # one view at a time: one set of buffers
                    alt.run.scratch, alt.run.tuning = self.run.scratch, dataclasses.replace(alt.run.tuning,
                                                                                            trim_memory=False)

    def forward(self, images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor,
                depth_values: torch.Tensor) -> dict[str, torch.Tensor]:
        """The network on one batch (shapes as FastMVSNet.forward: images [B, V, 3, H, W], K
        [B, V, 3, 3], cam_from_world [B, V, 4, 4], depth_values [B, D])."""
        return self.model(images, K, cam_from_world, depth_values, run=self.run)

    def extract_features(self, images: torch.Tensor) -> FeatureSet:
        """images [B, V, 3, H, W] raw BGR 0-255 -> FeatureSet of every view."""
        return self.model.extract_features(images, self.run)

    def forward_from_features(self, ref_images: torch.Tensor, features: FeatureSet, K: torch.Tensor,
                              cam_from_world: torch.Tensor, depth_values: torch.Tensor) -> dict[str, torch.Tensor]:
        """FastMVSNet.forward_from_features with this run (ref_images [B, 3, H, W])."""
        return self.model.forward_from_features(ref_images, features, K, cam_from_world, depth_values, self.run)


def check_gn_steps(steps) -> None:
    """--gn-steps: a whole number of at least 1 (one-line error otherwise)."""
    from fastmvs_cli.errors import FastMVSError

    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise FastMVSError(f"--gn-steps {steps!r}: the Gauss-Newton steps must be a whole number of at least 1 "
                           f"(the default {NetworkConfig.gn_steps}; 1 as the paper)")


def load_estimator(weights=None, device: str | torch.device | None = NetworkConfig.device,
                   precision: str = NetworkConfig.precision, tuning: NetworkTuning = NetworkTuning(),
                   gn_steps: int = NetworkConfig.gn_steps,
                   spatial_propagation: bool = NetworkConfig.spatial_propagation) -> DepthEstimator:
    """A DepthEstimator from a weights file (weights.load_model: None is the project's default
    weights). device: 'auto', 'cpu', 'cuda[:k]' or a torch.device; precision: --precision
    (devices.resolve_precision; 'auto' depends on the weights, a bad value fails before the file is
    read); gn_steps: Gauss-Newton steps of the refinement (NetworkConfig.gn_steps, at least 1);
    spatial_propagation: the depth stage's propagation after the network (SpatialPropagationConfig's
    defaults) or none.
    ``tuning.bn_eps`` is the module's own (FastMVSNet's default); the rest is this run's."""
    from fastmvs_cli.devices import resolve_device, resolve_precision
    from fastmvs_cli.weights import load_model, weights_id, weights_path

    check_gn_steps(gn_steps)
    dev = resolve_device(device)
    resolve_precision(precision, dev)
    path = weights_path(weights)
    model, settings = load_model(path, dev)
    run = NetworkRun(precision=resolve_precision(precision, dev, settings.source), tuning=tuning, gn_steps=gn_steps)
    return DepthEstimator(model, settings, dev, weights_id(path), path, run,
                          spatial=SpatialPropagationConfig() if spatial_propagation else SpatialPropagationConfig(sweeps=()))
