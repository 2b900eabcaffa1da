"""Which synthetic scenes to train on: a seed -> make_scene arguments, with the variety that matters.

Scenes draw, per seed: the kind (mostly DTU-like objects on a table seen from rings of views with
a ~30 degree field of view; also facades and rooms), a large share of flat white/grey and of
glossy materials (large untextured, white and shiny surfaces are where depth fails), weak
textures in some scenes, strong per-view lighting and exposure changes, sensor noise, blur and
JPEG artefacts.

Seeds: training scenes use ``TRAIN_SEED_START + i``; seeds below ``TRAIN_SEED_START`` are never
trained on (the held-out sets of bench/eval_weights.py lie there).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: First seed of the training scenes (training uses TRAIN_SEED_START, TRAIN_SEED_START + 1, ...).
TRAIN_SEED_START = 100_000
#: Training seeds from here on draw the second variety (:func:`variety_version`).
TRAIN_V2_START = 100_200


def variety_version(seed: int) -> int:
    """The variety a training seed draws: 1 (views 6-14 degrees apart, objects on a table), or 2
    from TRAIN_V2_START on (on top of 1: view steps of 8-30 degrees, objects without a table in
    front of a dark or bright background, fine relief and colonnades)."""
    return 2 if seed >= TRAIN_V2_START else 1


def scene_options(seed: int, version: int | None = None) -> dict:
    """make_scene keyword arguments (kind and SyntheticConfig fields) for scene ``seed``, drawn
    with variety ``version`` (None: :func:`variety_version` of the seed)."""
    rng = np.random.default_rng([seed, 31337])
    kind = str(rng.choice(["object", "facade", "room"], p=[0.7, 0.15, 0.15]))
    o: dict = {"kind": kind}
    if kind == "object":
        o["fov_deg"] = float(rng.uniform(24, 40))
        o["distance"] = float(rng.uniform(4.0, 6.5))
        o["view_step_deg"] = float(rng.uniform(6, 14))
        o["hemisphere"] = bool(rng.random() < 0.25)
        o["untextured_fraction"] = float(rng.uniform(0.1, 0.4))
    else:
        o["untextured_fraction"] = float(rng.uniform(0.05, 0.3))
    o["glossy_fraction"] = float(rng.uniform(0.0, 0.6))
    if rng.random() < 0.2:
        o["texture_richness"] = float(rng.uniform(0.2, 0.6))  # weak textures everywhere
    o["ambient"] = float(rng.uniform(0.15, 0.5))
    o["light_jitter_deg"] = float(rng.uniform(10, 60))
    lo = float(rng.uniform(0.4, 0.9))
    o["light_strength"] = (lo, float(min(1.4, lo + rng.uniform(0.1, 0.5))))
    o["exposure_sigma"] = float(rng.uniform(0.0, 0.35))
    o["noise_sigma"] = float(rng.uniform(0.0, 3.0))
    o["blur_sigma"] = float(rng.uniform(0.0, 1.0))
    if rng.random() < 0.5:
        o["jpeg_quality"] = int(rng.integers(80, 98))
    o["supersample"] = 2 if rng.random() < 0.3 else 1
    o["dense_points"] = False
    if (variety_version(seed) if version is None else version) == 2:
        _second_variety(np.random.default_rng([seed, 4242]), o)
    return o


def _second_variety(rng: np.random.Generator, o: dict) -> None:
    """Variety 2 on top of ``o`` (in place): most scenes are objects; wider view steps (8-30
    degrees); 40 % without a table, in front of a dark (mostly) or bright background; fine relief
    on half of the scenes; colonnades; more plain white materials."""
    if o["kind"] != "object" and rng.random() < 0.6:
        o["kind"] = "object"  # the lighting, sensor and material options drawn above stay
        o["fov_deg"] = float(rng.uniform(24, 40))
        o["distance"] = float(rng.uniform(4.0, 6.5))
        o["hemisphere"] = bool(rng.random() < 0.25)
    if o["kind"] != "object":
        return
    o["view_step_deg"] = float(rng.uniform(8, 30))
    o["untextured_fraction"] = float(rng.uniform(0.2, 0.6))
    if rng.random() < 0.4:
        o["table"] = False
        grey = float(rng.uniform(0.0, 0.04)) if rng.random() < 0.8 else float(rng.uniform(0.5, 0.9))
        o["background"] = (grey, grey, grey)
    if rng.random() < 0.5:
        o["relief"] = float(rng.uniform(0.005, 0.03))
    o["colonnade_fraction"] = float(rng.choice([0.0, 0.3, 0.6]))


def make_training_scene(out_dir: Path, seed: int, num_views: int = 10, size: tuple[int, int] = (640, 512),
                        **overrides):
    """Render training scene ``seed`` into ``out_dir`` (fastmvs_cli.synthetic.make_scene)."""
    from fastmvs_cli.synthetic import make_scene

    if seed < TRAIN_SEED_START:
        raise ValueError(f"seed {seed} is below TRAIN_SEED_START={TRAIN_SEED_START}: reserved for evaluation")
    opts = {**scene_options(seed), **overrides}
    kind = opts.pop("kind")
    return make_scene(out_dir, kind=kind, num_views=num_views, size=size, seed=seed, **opts)


def scene_dir(root: Path, seed: int) -> Path:
    """Folder of training scene ``seed`` under ``root`` (as :class:`~fastmvs_cli.train.dataset.SyntheticScenes`)."""
    return Path(root) / f"scene_{seed:06d}"


def render_once(final: Path, render) -> bool:
    """Render a scene folder unless it is there (``gt/depth/`` exists): ``render(tmp)`` writes
    ``FINAL.partial``, which is then renamed, so an interrupted run never leaves half a scene (the
    scene finders skip ``*.partial``). -> True when it rendered."""
    import shutil

    final = Path(final)
    if (final / "gt" / "depth").is_dir():
        return False
    tmp = final.with_name(final.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    render(tmp)
    tmp.rename(final)
    return True


def generate_scenes(root: Path, seeds, num_views: int = 10, size: tuple[int, int] = (640, 512),
                    on_scene=None, **overrides) -> list[Path]:
    """Render the training scenes of ``seeds`` that are missing under ``root`` (:func:`render_once`);
    ``overrides``: make_scene options over the seed's own (e.g. photos=FOLDER)."""
    out = []
    for seed in seeds:
        final = scene_dir(root, seed)
        render_once(final, lambda tmp: make_training_scene(tmp, seed, num_views, size, **overrides))
        out.append(final)
        if on_scene is not None:
            on_scene(final)
    return out
