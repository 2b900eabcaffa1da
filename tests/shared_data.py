"""Where tests find ../shared (beside the repository) and the weights they run the network with.

A test that needs anything under ../shared says so with ``need``, the one way to ask for it:
``@need(DTU, OFFICIAL)`` on a test, ``pytestmark = need(DTU)`` for a module, or
``pytest.param(..., marks=need(DTU))``. That is the ``shared`` marker carrying the paths, so
``pytest -m "not shared"`` leaves out exactly these tests, and conftest.py skips them, naming what is
missing, where a path is absent (a user's fresh clone). Nothing else skips for ../shared: a test
that reads it without the marker fails on a fresh clone instead of passing unseen.
"""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
DATA = SHARED / "data"
OFFICIAL = SHARED / "reference" / "fastmvsnet_official" / "pretrained.pth"
DTU = DATA / "dtu_scan65"
GOLDEN = SHARED / "golden"
GOLDEN_SMALL = GOLDEN / "ref010_small_raw_bneval_640x448_ac1.npz"


def need(*paths: Path) -> pytest.MarkDecorator:
    """The ``shared`` marker for a test that reads ``paths`` (under ../shared; none: ../shared itself)."""
    return pytest.mark.shared(*(paths or (SHARED,)))


def missing_shared(item: pytest.Item) -> list[Path]:
    """The paths the ``shared`` markers of ``item`` name that do not exist."""
    return [Path(p) for mark in item.iter_markers("shared") for p in (mark.args or (SHARED,))
            if not Path(p).exists()]


def any_weights() -> Path:
    """Weights to run the network in tests: the project's own, shipped in weights/."""
    from fastmvs_cli.config import DEFAULT_WEIGHTS

    if not Path(DEFAULT_WEIGHTS).is_file():
        pytest.fail(f"{DEFAULT_WEIGHTS} missing: a checkout ships the default weights in weights/")
    return Path(DEFAULT_WEIGHTS)
