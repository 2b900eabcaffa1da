"""Shared pytest fixtures.

``synthetic_scene``: one small exact synthetic COLMAP project per test session (8 views of an
object on a table, 320 x 256, seed 0), rendered by ``fastmvs_cli.synthetic.make_scene``. Its image
ids are deliberately non-contiguous and not in name order (as in dtu_scan65): match views by name
or by ``scene.image_ids``, never by position + 1. Treat it as read-only (other tests share it).

Tests marked ``shared`` (``shared_data.need``) are skipped here when a path they name is absent, and
collection stops on a test that reads a path under ../shared (a global of its module, used by the
test or one of its fixtures) without that marker.
"""

from __future__ import annotations

from pathlib import Path
from types import CodeType

import pytest
import torch

from fastmvs_cli.synthetic import SyntheticScene, make_scene
from shared_data import SHARED, missing_shared

#: Settings of the shared scene (tests may quote them).
SYNTHETIC_FIXTURE = dict(kind="object", num_views=8, size=(320, 256), seed=0, shuffle_ids=True, texture_size=256)


@pytest.fixture(scope="session")
def synthetic_scene(tmp_path_factory) -> SyntheticScene:
    """A small, clean, exact synthetic COLMAP project (read-only; shared by the whole session)."""
    return make_scene(tmp_path_factory.mktemp("synthetic") / "object", **SYNTHETIC_FIXTURE)


@pytest.fixture(scope="session")
def rendered_view(tmp_path_factory):
    """A rendered object (5 views 320x256, seed 3) loaded at 320 px, its first view's plan (2
    sources, 32 planes) and that view's exact depth at the depth maps' pixel centres [128, 160]:
    (project, scene, plan, gt). Read-only (the choice and propagation tests share it)."""
    import numpy as np

    import fastmvs_cli as fm
    from fastmvs_cli.config import SceneConfig, ViewConfig
    from fastmvs_cli.views import plan_views

    project = make_scene(tmp_path_factory.mktemp("rendered") / "p", kind="object", num_views=5, size=(320, 256), seed=3)
    scene = fm.load_scene(project.path, workspace=tmp_path_factory.mktemp("ws"), config=SceneConfig(max_size=320))
    plan = plan_views(scene, ViewConfig(num_depth=32, num_src=2))[0]
    gt = project.depth(plan.ref.name)[1::2, 1::2].astype(np.float32)
    return project, scene, plan, gt


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for a module (use it with ``pytestmark = pytest.mark.usefixtures("one_thread")``):
    on a busy 2-core machine two threads spin against each other (10x slower training steps)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    missing = missing_shared(item)
    if missing:
        pytest.skip(f"{', '.join(map(str, missing))} not present (../shared, beside the repository: CI has "
                    "it, a fresh clone does not)")


def _global_names(code: CodeType) -> set[str]:
    """Every global or attribute name a function's code (and the code nested in it) uses."""
    names = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, CodeType):
            names |= _global_names(const)
    return names


def _reads_shared(item: pytest.Item) -> bool:
    """Whether the test or one of its fixtures uses a global of its module that lies under ../shared."""
    under = {name for name, value in vars(item.module).items()
             if isinstance(value, Path) and value.is_relative_to(SHARED)}
    funcs = [item.function] + [d.func for defs in item._fixtureinfo.name2fixturedefs.values() for d in defs]
    return any(under & _global_names(f.__code__) for f in funcs if hasattr(f, "__code__"))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    unmarked = [item.nodeid for item in items if isinstance(item, pytest.Function)
                and item.get_closest_marker("shared") is None and _reads_shared(item)]
    if unmarked:
        raise pytest.UsageError(f"{', '.join(unmarked)}: use ../shared but lack the shared marker; decorate them "
                                "with @need(PATHS) from tests/shared_data.py")
