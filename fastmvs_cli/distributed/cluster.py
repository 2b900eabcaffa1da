"""Joining or starting Ray, and what the cluster offers (GPUs, CPUs, whether it sees our files)."""

from __future__ import annotations

import logging
from contextlib import contextmanager
from dataclasses import replace

from fastmvs_cli.config import RayConfig
from fastmvs_cli.errors import FastMVSError

log = logging.getLogger("fastmvs")

#: --images / RayConfig.images values.
IMAGE_MODES = ("auto", "path", "ship")


class RayError(FastMVSError):
    """Ray is missing, or the cluster cannot be reached or used as asked."""


def import_ray():
    """The ray module, or a one-line RayError saying how to install it."""
    try:
        import ray
    except ImportError:
        raise RayError('--ray needs Ray, which is not installed; install it with: pip install "fastmvs[ray]"') from None
    return ray


def check_config(config: RayConfig) -> None:
    """Refuse settings that cannot work, before any work."""
    if config.address is not None and not str(config.address).strip():
        raise RayError("--ray: give local, auto or a cluster address such as ray://HOST:10001")
    if config.images not in IMAGE_MODES:
        raise RayError(f"images={config.images!r}: use one of {', '.join(IMAGE_MODES)}")
    for name in ("actors", "threads", "local_cpus", "object_store_mb"):
        value = getattr(config, name)
        if value is not None and value < 1:
            raise RayError(f"{name}={value}: must be at least 1 (or unset)")
    if config.group_views < 1 or config.fuse_window < 1 or config.retries < 0:
        raise RayError("group_views and fuse_window must be at least 1, retries at least 0")
    if not 0 < config.fuse_gpu_share <= 1:
        raise RayError(f"fuse_gpu_share={config.fuse_gpu_share}: a share of one GPU, above 0 and at most 1")


@contextmanager
def connected(config: RayConfig):
    """Ray connected for the block: ``local`` starts an instance and stops it afterwards; ``auto``
    or an address joins a running cluster (and leaves it running). An already connected process
    (e.g. a test's ``ray.init``) is used as it is. Yields the RayConfig with ``images`` resolved."""
    ray = import_ray()
    check_config(config)
    started = False
    if not ray.is_initialized():
        kw = dict(include_dashboard=False, logging_level=logging.WARNING, log_to_driver=True)
        try:
            if config.address == "local":
                ray.init(num_cpus=config.local_cpus, object_store_memory=(config.object_store_mb or 0) * 2**20 or None,
                         **kw)
            else:
                ray.init(address=config.address, **kw)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise RayError(f"--ray {config.address}: cannot connect ({str(exc).splitlines()[0] if str(exc) else exc}); "
                           "start the cluster (ray start --head) or use --ray local") from None
        started = True
    try:
        yield replace(config, images=resolve_images(config.images))
    finally:
        if started:
            ray.shutdown()


def single_machine() -> bool:
    """True when every alive node of the cluster is the driver's own (its files are the workers')."""
    ray = import_ray()
    here = ray.get_runtime_context().get_node_id()
    return all(n["NodeID"] == here for n in ray.nodes() if n.get("Alive"))


def resolve_images(mode: str) -> str:
    """'path' or 'ship' for RayConfig.images ('auto': path on one machine, else ship)."""
    if mode != "auto":
        return mode
    return "path" if single_machine() else "ship"


def use_gpus(device_name: str) -> bool:
    """Whether depth actors take one GPU each: the cluster has GPUs and --device is not cpu."""
    ray = import_ray()
    return device_name != "cpu" and ray.cluster_resources().get("GPU", 0) >= 1


def actor_count(config: RayConfig, gpus: bool) -> int:
    """Depth actors to start: RayConfig.actors, else one per GPU (or per CPU) of the cluster."""
    ray = import_ray()
    if config.actors is not None:
        return config.actors
    res = ray.cluster_resources()
    return max(1, int(res.get("GPU", 0) if gpus else res.get("CPU", 1)))
