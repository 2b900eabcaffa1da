"""Ray backend (``--ray``, ``pip install "fastmvs[ray]"``): the depth stage on a pool of actors, fusion
as one task per reference view, the same files as the local run (docs/scaling.md).

- :mod:`.cluster`: joining or starting Ray, what the cluster offers;
- :mod:`.depth_actors`: ``compute_depth_maps`` (reconstruct.compute_depth_maps on actors);
- :mod:`.fusion_tasks`: ``run_fuse`` (fusion.run_fuse as tasks, the same PLY).

Ray is imported only when one of these runs, so the core install does not need it.
"""

from fastmvs_cli.distributed.cluster import RayError, check_config, connected, import_ray
from fastmvs_cli.distributed.depth_actors import RayDepthRun, compute_depth_maps
from fastmvs_cli.distributed.fusion_tasks import run_fuse

__all__ = ["RayError", "RayDepthRun", "check_config", "compute_depth_maps", "connected", "import_ray", "run_fuse"]
