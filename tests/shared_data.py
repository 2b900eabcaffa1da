"""Where tests find ../shared (beside the repository) and the weights they run the network with."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
OFFICIAL = SHARED / "reference" / "fastmvsnet_official" / "pretrained.pth"
DTU = SHARED / "data" / "dtu_scan65"
GOLDEN_SMALL = SHARED / "golden" / "ref010_small_raw_bneval_640x448_ac1.npz"


def need(path: Path) -> Path:
    """``path`` under ../shared, or skip the test with the reason."""
    if not path.exists():
        pytest.skip(f"{path} not present: ../shared (data, golden files, official checkpoint) lives beside the "
                    "repository in CI, not in a user's fresh clone")
    return path


def any_weights() -> Path:
    """Weights to run the network in tests: the project's own weights/ when shipped, else the
    official checkpoint from ../shared, else skip."""
    from fastmvs_cli.config import DEFAULT_WEIGHTS

    if Path(DEFAULT_WEIGHTS).is_file():
        return Path(DEFAULT_WEIGHTS)
    return need(OFFICIAL)
