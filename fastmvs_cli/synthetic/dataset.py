"""Many synthetic scenes for training and benchmarks, with varied appearance, cached on disk.

Scene ``i`` of ``make_dataset(out_dir, n, seed)`` is ``out_dir/scene_<i:05d>`` rendered with the
scene seed ``seed * 1_000_000 + i`` (so two datasets with different ``seed`` never share a scene:
keep evaluation seeds apart from training seeds). With ``vary=True`` each scene also draws its
own appearance options (:func:`random_options`: texture richness, white and glossy materials,
light, exposure, noise, blur, JPEG); explicit ``options`` override the drawn ones. A scene already
on disk with the same settings is opened instead of rendered again.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from fastmvs_cli.errors import FastMVSError
from fastmvs_cli.synthetic.engine import (SCENE_JSON, SyntheticScene, auto_texture_size, load_scene, make_config,
                                          make_scene)
from fastmvs_cli.synthetic.scenes import KINDS

log = logging.getLogger("fastmvs")

#: Default mix of scene kinds in a dataset (DTU-like objects first).
DEFAULT_KIND_WEIGHTS = {"object": 0.6, "facade": 0.2, "room": 0.2}

SEED_STRIDE = 1_000_000


def scene_seed(seed: int, index: int) -> int:
    """The make_scene seed of scene ``index`` in the dataset ``seed``."""
    return int(seed) * SEED_STRIDE + int(index)


def random_options(rng: np.random.Generator, kind: str = "object") -> dict:
    """Appearance options for one scene: from rich to poor textures, matte to glossy, easy to hard photos."""
    opts = {
        "texture_richness": None if rng.uniform() < 0.6 else float(rng.uniform(0.05, 0.6)),
        "untextured_fraction": float(rng.choice([0.0, 0.1, 0.25, 0.5])),
        "glossy_fraction": float(rng.choice([0.0, 0.0, 0.25, 0.5, 0.8])),
        "ambient": float(rng.uniform(0.12, 0.5)),
        "light_jitter_deg": float(rng.uniform(5.0, 70.0)),
        "light_strength": tuple(sorted(float(x) for x in rng.uniform(0.5, 1.6, 2))),
        "exposure_sigma": float(rng.choice([0.0, 0.1, 0.25, 0.4])),
        "noise_sigma": float(rng.choice([0.0, 1.0, 2.0, 4.0])),
        "blur_sigma": float(rng.choice([0.0, 0.0, 0.7, 1.2])),
        "jpeg_quality": [None, None, 95, 85, 70][int(rng.integers(5))],
    }
    if kind == "object":
        opts["hemisphere"] = bool(rng.uniform() < 0.3)
        opts["view_step_deg"] = float(rng.uniform(6.0, 14.0))
        opts["fov_deg"] = float(rng.uniform(26.0, 40.0))
    return opts


def _same(doc: dict, kind: str, seed: int, size: tuple[int, int], num_views: int, cfg) -> bool:
    norm = lambda x: json.loads(json.dumps(x))  # noqa: E731 - tuples become lists, as in the JSON
    return (doc.get("kind") == kind and doc.get("seed") == seed and list(doc.get("size", [])) == list(size)
            and len(doc.get("views", [])) == num_views and norm(_with_defaults(doc.get("options"))) == norm(asdict(cfg)))


def _with_defaults(options) -> dict | None:
    """A scene's recorded options with options added since it was rendered at their defaults
    (which render the same), so that a new option does not make every cached scene stale."""
    try:
        return asdict(make_config(None, **options))
    except (TypeError, FastMVSError):
        return None


def make_dataset(out_dir: str | Path, n_scenes: int, seed: int = 0, num_views: int = 10,
                 size: tuple[int, int] = (320, 256), kinds: dict[str, float] | None = None, vary: bool = True,
                 reuse: bool = True, start: int = 0, **options) -> list[SyntheticScene]:
    """Render (or reopen) scenes ``start .. start + n_scenes - 1`` of dataset ``seed`` under ``out_dir``.

    kinds: weights of the scene kinds (default DEFAULT_KIND_WEIGHTS). Dense GT clouds are skipped
    unless ``dense_points=True`` is passed (training does not need them).
    """
    weights = dict(DEFAULT_KIND_WEIGHTS if kinds is None else kinds)
    bad = sorted(set(weights) - set(KINDS))
    if bad or not weights or sum(weights.values()) <= 0:
        raise FastMVSError(f"scene kinds {bad or weights} not usable; give positive weights for {', '.join(KINDS)}")
    names = list(weights)
    p = np.array([weights[k] for k in names], np.float64)
    p /= p.sum()
    options.setdefault("dense_points", False)
    out = Path(out_dir)
    scenes = []
    for i in range(start, start + n_scenes):
        s_seed = scene_seed(seed, i)
        rng = np.random.default_rng([int(seed), i, 7])  # what kind and look the scene gets
        kind = names[int(rng.choice(len(names), p=p))]
        opts = {**(random_options(rng, kind) if vary else {}), **options}
        cfg = make_config(None, **opts)
        if cfg.texture_size is None:  # resolved as make_scene does, so the cached settings compare equal
            cfg = replace(cfg, texture_size=auto_texture_size(size[0]))
        path = out / f"scene_{i:05d}"
        meta = path / SCENE_JSON
        if reuse and meta.is_file():
            try:
                if _same(json.loads(meta.read_text()), kind, s_seed, size, num_views, cfg):
                    scenes.append(load_scene(path))
                    continue
            except (ValueError, KeyError, RuntimeError, FastMVSError) as exc:
                log.warning("%s: cached scene unreadable (%s); rendering it again", path, exc)
        scenes.append(make_scene(path, kind=kind, num_views=num_views, size=size, seed=s_seed, config=cfg))
    return scenes
