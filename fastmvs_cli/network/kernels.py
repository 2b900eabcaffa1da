"""The fused CPU kernels of kernels.c (the network's cost volume and Gauss-Newton step, and
fusion's per-view filter): built once per machine with the system C compiler, loaded
with ctypes, used at inference on CPU when available (else the pure-torch code runs).

The shared library is cached in ``$FASTMVS_CACHE`` (default ``~/.cache/fastmvs``) under a name
that includes a hash of the source, the compiler flags and the CPU, built under a temporary name
and renamed, so concurrent first runs are safe. ``FASTMVS_KERNELS=0`` turns the kernels off (the
torch path then runs everywhere); ``kernels.main()`` builds them ahead of time (setup.sh does)
and prints where the library is.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
from pathlib import Path

import torch

from fastmvs_cli.depth_io import atomic_file
from fastmvs_cli.devices import cpu_flags

log = logging.getLogger("fastmvs")

SOURCE = Path(__file__).with_name("kernels.c")
FLAGS = ["-O3", "-march=native", "-fopenmp", "-fPIC", "-shared", "-std=gnu11"]
_LIB: ctypes.CDLL | None | bool = None      # None: not tried yet; False: unavailable


def enabled() -> bool:
    return os.environ.get("FASTMVS_KERNELS", "1") not in ("0", "false", "no", "off")


def cache_dir() -> Path:
    return Path(os.environ.get("FASTMVS_CACHE") or Path.home() / ".cache" / "fastmvs")


def _cpu_tag() -> str:
    return hashlib.sha256((platform.machine() + " ".join(cpu_flags())).encode()).hexdigest()[:8]


def _compiler() -> str | None:
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


def library_path(compiler: str) -> Path:
    key = hashlib.sha256(SOURCE.read_bytes() + " ".join([compiler, *FLAGS]).encode()).hexdigest()[:12]
    return cache_dir() / f"kernels-{key}-{_cpu_tag()}.so"


def build() -> Path:
    """Compile kernels.c (if not cached) -> the shared library's path. Raises RuntimeError."""
    cc = _compiler()
    if not cc:
        raise RuntimeError("no C compiler (cc/gcc) on PATH")
    path = library_path(cc)
    if path.exists():
        return path
    with atomic_file(path) as tmp:
        res = subprocess.run([cc, *FLAGS, str(SOURCE), "-o", str(tmp), "-lm"], capture_output=True, text=True)
        if res.returncode != 0:
            raise RuntimeError(f"{cc} failed: {res.stderr.strip()[:500]}")
    return path


def library() -> ctypes.CDLL | None:
    """The loaded kernels, or None (disabled, no compiler, or the build failed: logged once)."""
    global _LIB
    if not enabled():
        return None
    if _LIB is None:
        try:
            lib = ctypes.CDLL(str(build()))
            p, i, f = ctypes.c_void_p, ctypes.c_int, ctypes.c_float
            lib.cost_volume_variance.argtypes = [p] * 7 + [i] * 6 + [p, i]
            lib.cost_volume_variance.restype = None
            lib.gauss_newton.argtypes = [p] * 7 + [i] * 4 + [f, p, i]
            lib.gauss_newton.restype = None
            lib.gn_feature_map.argtypes = [p, p] + [i] * 4 + [p, i]
            lib.gn_feature_map.restype = None
            lib.fuse_reference.argtypes = [p, i, i, p, i, p, p, p, p, p, i, f, f, f, i, p, p, p, p, i]
            lib.fuse_reference.restype = ctypes.c_int64
            _LIB = lib
        except (RuntimeError, OSError) as e:
            log.warning("fused CPU kernels unavailable (%s); using the slower torch code", e)
            _LIB = False
    return _LIB or None


CMAX = 64
"""Most channels a kernel handles (kernels.c's CMAX)."""


def usable(*tensors: torch.Tensor, channels: int = 0) -> bool:
    """True when the kernels can stand in for the torch code on these tensors: CPU, float32, no
    autograd recording, at most CMAX channels, and the library loads."""
    if channels > CMAX:
        return False
    if torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
        return False
    if any(t.device.type != "cpu" or t.dtype != torch.float32 for t in tensors):
        return False
    return library() is not None


def _ptr(t: torch.Tensor) -> ctypes.c_void_p:
    if not t.is_contiguous() or t.dtype != torch.float32:
        raise ValueError("kernel arguments must be contiguous float32")
    return ctypes.c_void_p(t.data_ptr())


def relative_projection(cam_ref: torch.Tensor, cam_src: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """cam_ref [4, 4], cam_src [S, 4, 4] (world->camera) -> src_from_ref rotation M [S, 3, 3] and
    translation b [S, 3]: x_src = M x_ref + b, with the true inverse of R_ref (geometry.transform_inverse)."""
    r_inv = torch.linalg.inv(cam_ref[:3, :3].double())
    m = cam_src[:, :3, :3].double() @ r_inv
    b = cam_src[:, :3, 3].double() - m @ cam_ref[:3, 3].double()
    return m.float(), b.float()


def cost_volume_variance(f_ref: torch.Tensor, rays: torch.Tensor, tables: torch.Tensor, m: torch.Tensor,
                         b: torch.Tensor, K: torch.Tensor, depths: torch.Tensor, out: torch.Tensor,
                         threads: int) -> None:
    """f_ref [N, C], rays [N, 3], tables [S, h, w, C], m [S, 3, 3], b [S, 3], K [S, 3, 3],
    depths [D] -> out [D, N, C] (written in place). See kernels.c."""
    n, c = f_ref.shape
    s, h, w, _ = tables.shape
    d = depths.shape[0]
    if out.shape != (d, n, c):
        raise ValueError(f"out must be [{d}, {n}, {c}], got {tuple(out.shape)}")
    args = [t.contiguous() for t in (f_ref, rays, tables, m, b, K, depths)]
    library().cost_volume_variance(*map(_ptr, args), n, c, s, h, w, d, _ptr(out), max(1, threads))


def gauss_newton(depth: torch.Tensor, rays: torch.Tensor, f_ref: torch.Tensor, tables: torch.Tensor,
                 m: torch.Tensor, b: torch.Tensor, K: torch.Tensor, eps: float, threads: int) -> torch.Tensor:
    """depth [P], rays [P, 3], f_ref [P, C], tables [S, h, w, C] (h * w = P), m, b, K as above
    -> refined depth [P]. See kernels.c."""
    s, h, w, c = tables.shape
    if depth.shape != (h * w,) or f_ref.shape != (h * w, c):
        raise ValueError("depth / f_ref do not match the tables")
    args = [t.contiguous() for t in (depth, rays, f_ref, tables, m, b, K)]
    out = torch.empty_like(args[0])
    library().gauss_newton(*map(_ptr, args), h, w, c, s, float(eps), _ptr(out), max(1, threads))
    return out


def gn_feature_map(conv1: torch.Tensor, conv2: torch.Tensor, out: torch.Tensor, threads: int) -> None:
    """conv1 [h, w, C1], conv2 [h/2, w/2, C2] (channels-last) -> out [h, w, C1 + C2] in place:
    gauss_newton.gn_feature_map of one view. See kernels.c."""
    h, w, c1 = conv1.shape
    c2 = conv2.shape[-1]
    if conv2.shape[:2] != (h // 2, w // 2) or out.shape != (h, w, c1 + c2) or not out.is_contiguous():
        raise ValueError("gn_feature_map: shapes do not match")
    a, b = conv1.contiguous(), conv2.contiguous()
    library().gn_feature_map(_ptr(a), _ptr(b), h, w, c1, c2, _ptr(out), max(1, threads))


def fuse_reference(depth, kinv, inv_maps, proj, centre, paper: bool, rel_depth: float, eta: float,
                   f_ref: float, views: int, world, rgb, rec, pix, threads: int = 1) -> int:
    """One reference view's fusion (fusion.filters._fuse_reference's rules, normals and PLY records) in one
    pass. numpy arrays, all C-contiguous: depth [h, w] float32 (0 = not a survivor), kinv [3, 3]
    float32, inv_maps: S arrays [h_n, w_n] float32 (inverse depth, 0 = invalid), proj [S, 12] and
    centre [S, 3] float32, world [12] float32, rgb [h, w, 3] uint8 -> fills rec (>= survivors
    records of 27 bytes) and pix [>= survivors] int64; returns the number of points (the same for
    any ``threads``). See kernels.c."""
    import numpy as np

    h, w = depth.shape
    n = len(inv_maps)
    if n > 64:
        raise ValueError("fuse_reference: at most 64 neighbours")
    for a, dt in ((depth, np.float32), (kinv, np.float32), (proj, np.float32), (centre, np.float32),
                  (world, np.float32), (rgb, np.uint8), (pix, np.int64), *((m, np.float32) for m in inv_maps)):
        if a.dtype != dt or not a.flags.c_contiguous:
            raise ValueError("fuse_reference: arguments must be C-contiguous arrays of the stated dtypes")
    if rgb.shape != (h, w, 3) or proj.shape != (n, 12) or centre.shape != (n, 3):
        raise ValueError("fuse_reference: shapes do not match")
    survivors = int(np.count_nonzero(depth > 0))
    if not rec.flags.c_contiguous or rec.nbytes < 27 * survivors or pix.size < survivors:
        raise ValueError(f"fuse_reference: rec and pix must hold {survivors} points (27-byte records, int64)")
    ptrs = (ctypes.c_void_p * max(n, 1))(*[m.ctypes.data for m in inv_maps])
    hs = (ctypes.c_int * max(n, 1))(*[m.shape[0] for m in inv_maps])
    ws = (ctypes.c_int * max(n, 1))(*[m.shape[1] for m in inv_maps])
    v = ctypes.c_void_p
    m = int(library().fuse_reference(
        v(depth.ctypes.data), h, w, v(kinv.ctypes.data), n, ctypes.cast(ptrs, v), ctypes.cast(hs, v),
        ctypes.cast(ws, v), v(proj.ctypes.data), v(centre.ctypes.data), int(paper), float(rel_depth),
        float(eta), float(f_ref), int(views), v(world.ctypes.data), v(rgb.ctypes.data), v(rec.ctypes.data),
        v(pix.ctypes.data), max(1, int(threads))))
    if m < 0:
        raise MemoryError("fuse_reference: out of memory")
    return m


def main() -> None:
    """Build (or find) the kernels and say where they are; exit 1 when they are unavailable."""
    lib = library()
    if lib is None:
        raise SystemExit("fused CPU kernels not available (see the warning above); fastmvs will use the torch code")
    print(f"fused CPU kernels: {library_path(_compiler())}")


if __name__ == "__main__":
    main()
