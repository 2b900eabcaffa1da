"""Depth-map fusion: a photometric and a geometric filter, one coloured PLY.

- :mod:`~fastmvs_cli.fusion.inputs`: a view's depth, confidence and camera (:class:`FuseInput`),
  loaded and filtered, in a bounded cache;
- :mod:`~fastmvs_cli.fusion.filters`: the filters and the fused points of each reference view
  (:func:`fuse_views`; the rules are stated there);
- :mod:`~fastmvs_cli.fusion.colour`: the points' colour from the view images;
- :mod:`~fastmvs_cli.fusion.cloud` and :mod:`~fastmvs_cli.fusion.ply`: the cloud in memory (already
  in the PLY's vertex layout) and on disk;
- :mod:`~fastmvs_cli.fusion.run`: a workspace's depth/ folder -> ``fused.ply`` and ``fused.json``
  (:func:`run_fuse`), with the neighbours each view is checked against.
"""

from fastmvs_cli.devices import resolve_device
from fastmvs_cli.errors import FusionError
from fastmvs_cli.fusion.cloud import PLY_PROPERTIES, VERTEX, FusedCloud, ViewStats, vertex_array
from fastmvs_cli.fusion.colour import ViewColour, load_colour
from fastmvs_cli.fusion.filters import (cache_friendly_order, check_config, check_neighbour_counts, cpu_threads,
                                        depth_normals, fuse_views, warn_if_sparse)
from fastmvs_cli.fusion.inputs import FuseInput, MapCache, Maps, load_maps
from fastmvs_cli.fusion.ply import ply_header, write_ply
from fastmvs_cli.fusion.run import (FuseResult, check_depth_camera, neighbour_stems, plan_neighbours,
                                    recorded_sources, run_fuse, scene_inputs, workspace_inputs)

__all__ = [
    "FuseInput", "FusedCloud", "FuseResult", "ViewStats", "FusionError", "fuse_views", "run_fuse",
    "write_ply", "ply_header", "depth_normals", "neighbour_stems", "plan_neighbours", "recorded_sources",
    "scene_inputs", "workspace_inputs", "resolve_device", "check_config", "check_neighbour_counts",
    "check_depth_camera", "warn_if_sparse", "cache_friendly_order", "cpu_threads", "PLY_PROPERTIES", "VERTEX",
    "vertex_array", "ViewColour", "load_colour", "load_maps", "Maps", "MapCache",
]
