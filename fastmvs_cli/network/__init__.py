"""Fast-MVSNet: features, sparse cost volume, 3D regulariser, propagation, Gauss-Newton, composed model."""

from fastmvs_cli.network.fastmvsnet import FastMVSNet, FeatureSet, check_inputs

__all__ = ["FastMVSNet", "FeatureSet", "check_inputs"]
