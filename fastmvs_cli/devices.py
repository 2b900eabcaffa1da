"""The one place where --device and --precision strings become a torch device and dtype."""

from __future__ import annotations

import functools

import torch

from fastmvs_cli.errors import FastMVSError


PRECISIONS = ("auto", "float32", "bfloat16", "float16")


@functools.lru_cache(maxsize=1)
def cpu_flags() -> tuple[str, ...]:
    """The CPU's feature flags from /proc/cpuinfo (empty where there is none)."""
    try:
        with open("/proc/cpuinfo") as f:
            return tuple(next((ln for ln in f if ln.startswith("flags")), "").split(":", 1)[-1].split())
    except OSError:
        return ()


def cpu_has_bf16_units() -> bool:
    """True when this CPU has bfloat16 matrix/dot-product instructions (Intel AMX-BF16 or AVX512-BF16),
    which oneDNN uses to run bfloat16 convolutions about twice as fast as float32."""
    return "amx_bf16" in cpu_flags() or "avx512_bf16" in cpu_flags()


def precision_name(dtype: torch.dtype) -> str:
    """torch.bfloat16 -> 'bfloat16' (the --precision spelling)."""
    return str(dtype).removeprefix("torch.")


def resolve_precision(name: str, device: torch.device, source: str = "fastmvs") -> torch.dtype:
    """--precision -> the dtype of the convolutional parts (config.NetworkConfig.precision); source:
    ModelSettings.source of the weights ('official' keeps float32 under 'auto'). One-line errors."""
    if name not in PRECISIONS:
        raise FastMVSError(f"--precision {name!r}: unknown; use one of {', '.join(PRECISIONS)}")
    if name == "auto":
        fast = device.type == "cpu" and cpu_has_bf16_units() and source != "official"
        return torch.bfloat16 if fast else torch.float32
    if name == "float16" and device.type != "cuda":
        raise FastMVSError("--precision float16 needs a CUDA device; on a CPU use bfloat16 or float32")
    return {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}[name]


def resolve_device(name: str | torch.device | None) -> torch.device:
    """'auto' / None -> CUDA when present, else CPU; 'cpu'; 'cuda' / 'cuda:k'. One-line errors."""
    if name is None or str(name) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise FastMVSError(f"--device {name!r}: unknown device; use auto, cpu or cuda[:k]") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise FastMVSError(f"--device {name}: CUDA is not available on this machine; use --device cpu")
    return dev
