"""Scores of depth maps and point clouds against ground truth (``fastmvs eval``).

- :mod:`.metrics`: depth maps vs ground-truth depth maps and vs 3D points, on plain arrays;
- :mod:`.cloud`: a cloud vs a ground-truth cloud or mesh (open3d distances);
- :mod:`.masks`: object masks and the visual hull of points;
- :mod:`.inputs`: the ground truth, masks and original cameras a project holds;
- :mod:`.run`: :func:`run_eval`, which scores whatever a workspace and its ground truth hold;
- :mod:`.report`: the report as JSON and as table rows.
"""

from fastmvs_cli.eval.cloud import cloud_scores, evaluate_cloud
from fastmvs_cli.eval.metrics import DepthPairs, dense_pairs, sparse_pairs, summarize

__all__ = ["DepthPairs", "dense_pairs", "sparse_pairs", "summarize", "cloud_scores", "evaluate_cloud"]
