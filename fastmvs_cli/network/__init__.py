"""Fast-MVSNet: features, sparse cost volume, 3D regulariser, propagation, Gauss-Newton, composed model."""

from fastmvs_cli.network.fastmvsnet import FastMVSNet, FeatureSet, NetworkRun, Scratch, check_inputs

__all__ = ["FastMVSNet", "FeatureSet", "NetworkRun", "Scratch", "check_inputs"]
