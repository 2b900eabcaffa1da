"""Loading and saving Fast-MVSNet weights.

Two formats are read:

- the authors' checkpoint (``pretrained.pth``: a legacy torch pickle holding ``model``, a
  DataParallel state dict with ``module.`` prefixes). It is read with ``torch.load(...,
  weights_only=True)`` only, so no pickled code is ever executed. Every key is mapped
  (``module.`` dropped, ``upnet.`` -> ``propagation.``) and loaded strictly; the checkpoint's
  ``upnet.conv1.*`` and ``upnet.conv2.*`` layers are never used by the network and are dropped
  by name. Anything else that does not fit is an error. Settings: OFFICIAL_SETTINGS.
- ours: ``<name>.safetensors`` (the state dict) plus ``<name>.json`` (ModelSettings as JSON).
"""

from __future__ import annotations

import hashlib
import json
import logging
import pickle
import re
import warnings
import zipfile
from dataclasses import asdict, fields
from pathlib import Path

import torch

from fastmvs_cli import config
from fastmvs_cli.config import FASTMVSNET_ARCH, OFFICIAL_SETTINGS, ModelSettings
from fastmvs_cli.depth_io import atomic_file
from fastmvs_cli.json_io import write_json
from fastmvs_cli.errors import WeightsError
from fastmvs_cli.network import FastMVSNet

log = logging.getLogger("fastmvs")

#: Checkpoint layers the official network defines but never runs (dropped explicitly, by prefix).
OFFICIAL_UNUSED_PREFIXES = ("upnet.conv1.", "upnet.conv2.")
#: Renames from the official checkpoint's names (after ``module.``) to ours.
OFFICIAL_RENAMES = (("upnet.", "propagation."),)


def _fit_error(path: Path, model_keys: set[str], file_keys: set[str]) -> WeightsError:
    missing = sorted(model_keys - file_keys)
    extra = sorted(file_keys - model_keys)
    parts = []
    if missing:
        parts.append(f"{len(missing)} tensors missing (e.g. {', '.join(missing[:3])})")
    if extra:
        parts.append(f"{len(extra)} unexpected (e.g. {', '.join(extra[:3])})")
    return WeightsError(f"{path}: not Fast-MVSNet weights for this architecture ({'; '.join(parts)}); "
                        "pass the official pretrained.pth or weights saved by fastmvs")


def map_official_state(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Official checkpoint names -> ours. Drops only the unused ``upnet.conv1/conv2`` layers."""
    out = {}
    for key, value in state.items():
        name = key[len("module."):] if key.startswith("module.") else key
        if name.startswith(OFFICIAL_UNUSED_PREFIXES):
            continue
        for old, new in OFFICIAL_RENAMES:
            if name.startswith(old):
                name = new + name[len(old):]
                break
        out[name] = value
    return out


#: How torch's weights-only unpickler names what it refused; the wording changes between
#: versions ("Unsupported global: GLOBAL exec was not an allowed global", "Trying to load
#: unsupported GLOBAL posix.system whose module posix is blocked", "Unsupported operand").
_REFUSED = (re.compile(r"unsupported\s+global:?\s+(?:GLOBAL\s+)?([\w.]+)", re.I),
            re.compile(r"GLOBAL\s+([\w.]+)\s+(?:was not an allowed|whose module)", re.I))


def _refused_global(message: str) -> str | None:
    """The global torch's weights-only loading refused ('' when it names none), or None when the
    message is not such a refusal (the file is then corrupt rather than unsafe)."""
    for pattern in _REFUSED:
        found = pattern.search(message)
        if found:
            return found.group(1)
    if "weights only load failed" in message.lower() or "weightsunpickler" in message.lower():
        return ""
    return None


def _read_official(path: Path) -> dict[str, torch.Tensor]:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch's notes on pickle protocols; errors still raise
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # weights_only refuses anything but tensors and plain containers (e.g. code via __reduce__)
        found = _refused_global(str(exc))
        if found is not None:
            what = f" ({found})" if found else ""
            raise WeightsError(f"{path}: refused: the file holds pickled code or objects{what}, "
                               "not just tensors; it was not run. Use a plain weights file") from None
        raise WeightsError(f"{path}: not a plain PyTorch checkpoint (corrupt, or a pickle that "
                           "weights-only loading cannot read); download it again") from None
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile, UnicodeDecodeError) as exc:
        raise WeightsError(f"{path}: not a readable PyTorch checkpoint (corrupt or truncated? "
                           f"{type(exc).__name__}); download it again") from None
    if isinstance(obj, dict) and isinstance(obj.get("model"), dict):
        obj = obj["model"]
    if not isinstance(obj, dict) or not obj or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise WeightsError(f"{path}: no state dict of tensors found (expected the official Fast-MVSNet "
                           "checkpoint with a 'model' entry)")
    return map_official_state(obj)


def _settings_path(path: Path) -> Path:
    return path.with_suffix(".json")


def _read_ours(path: Path) -> tuple[dict[str, torch.Tensor], ModelSettings]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    jpath = _settings_path(path)
    if not jpath.is_file():
        raise WeightsError(f"{jpath}: settings file missing beside {path.name}; "
                           "save weights with fastmvs_cli.weights.save_weights")
    try:
        raw = json.loads(jpath.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WeightsError(f"{jpath}: not valid JSON ({type(exc).__name__}); restore or re-save the weights") from None
    known = {f.name for f in fields(ModelSettings)}
    if not isinstance(raw, dict) or set(raw) - known:
        extra = sorted(set(raw) - known) if isinstance(raw, dict) else []
        raise WeightsError(f"{jpath}: not a fastmvs weights settings file (unknown fields {extra[:3]})")
    if raw.get("arch") != FASTMVSNET_ARCH:
        raise WeightsError(f"{jpath}: weights for architecture {raw.get('arch')!r}, this fastmvs runs "
                           f"{FASTMVSNET_ARCH!r}; use weights made for it")
    try:
        settings = ModelSettings(**raw)
    except TypeError as exc:
        raise WeightsError(f"{jpath}: bad settings ({exc})") from None
    try:
        state = load_file(str(path), device="cpu")
    except (SafetensorError, OSError, ValueError) as exc:
        raise WeightsError(f"{path}: not a readable safetensors file (corrupt or truncated? "
                           f"{str(exc)[:80]}); re-save or download it again") from None
    return state, settings


def file_sha256(path: Path) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def weights_id(path: Path) -> str:
    """``<file name>:<first 16 hex of its sha256>``: which weights made a depth map (depth.made_with)."""
    return f"{Path(path).name}:{file_sha256(path)[:16]}"


def weights_path(path: str | Path | None) -> Path:
    """--weights -> the file to read: None is the project's default weights (config.DEFAULT_WEIGHTS),
    ``<name>.json`` its ``<name>.safetensors``. WeightsError (one line) when the file is missing."""
    if path is None:
        path = config.DEFAULT_WEIGHTS
        if not path.is_file():
            raise WeightsError(f"no default weights yet ({path} does not exist); pass --weights PATH, "
                               "e.g. the official Fast-MVSNet pretrained.pth from the authors' repository")
    path = Path(path).expanduser()
    if path.suffix == ".json":
        path = path.with_suffix(".safetensors")
    if not path.is_file():
        raise WeightsError(f"{path}: weights file not found; check --weights")
    return path


def load_model(path: str | Path | None, device: str | torch.device = "cpu") -> tuple[FastMVSNet, ModelSettings]:
    """Build FastMVSNet from a weights file -> (model in eval mode on ``device``, its settings).

    path: the official checkpoint (any name not ending in .safetensors/.json), our
    ``<name>.safetensors`` (+ ``<name>.json``), or None for the project's default weights
    (:func:`weights_path`). The module holds only its layers and settings: how it runs (precision,
    buffers) is the caller's NetworkRun, e.g. :func:`fastmvs_cli.estimator.load_estimator`'s.
    Raises WeightsError (one line) when the file is missing, corrupt, holds pickled code, or does
    not fit the architecture.
    """
    device = torch.device(device)
    path = weights_path(path)
    if path.suffix == ".safetensors":
        state, settings = _read_ours(path)
    else:
        state, settings = _read_official(path), OFFICIAL_SETTINGS
    model = FastMVSNet(settings)
    expected = model.state_dict()
    if set(state) != set(expected):
        raise _fit_error(path, set(expected), set(state))
    for k, v in state.items():
        if tuple(v.shape) != tuple(expected[k].shape) or v.dtype.is_floating_point != expected[k].dtype.is_floating_point:
            raise WeightsError(f"{path}: tensor {k} has shape {tuple(v.shape)}, the architecture needs "
                               f"{tuple(expected[k].shape)}; these weights are for another network")
    model.load_state_dict(state, strict=True)
    log.info("loaded %s weights from %s (%d tensors)", settings.source, path, len(state))
    return model.to(device).eval(), settings


def save_weights(model: FastMVSNet, settings: ModelSettings, path: str | Path) -> Path:
    """Write ``<name>.safetensors`` (state dict) and ``<name>.json`` (settings), each atomically.

    path: ``<name>.safetensors`` (a missing suffix is added). -> the .safetensors path.
    """
    from safetensors.torch import save_file

    path = Path(path)
    if path.suffix != ".safetensors":
        path = path.with_name(path.name + ".safetensors")
    state = {k: v.detach().to("cpu").contiguous().clone() for k, v in model.state_dict().items()}
    with atomic_file(path) as tmp:
        save_file(state, str(tmp), metadata={"arch": settings.arch})
    write_json(_settings_path(path), asdict(settings))
    return path
