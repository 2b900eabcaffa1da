"""The one place where a --device string becomes a torch device."""

from __future__ import annotations

import torch

from fastmvs_cli.errors import FastMVSError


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
