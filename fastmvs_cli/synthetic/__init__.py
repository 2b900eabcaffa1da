"""Synthetic data engine: random textured scenes rendered into real COLMAP projects with exact ground truth.

``make_scene(out_dir, kind="object", num_views=10, size=(640, 512), seed=0, **options)`` renders one
scene (see :mod:`fastmvs_cli.synthetic.engine` for the files it writes and
:class:`fastmvs_cli.config.SyntheticConfig` for the options); ``load_scene(path)`` opens it again;
``make_dataset(out_dir, n_scenes, seed)`` renders (or reopens) many varied scenes for training.
"""

from fastmvs_cli.synthetic.dataset import make_dataset, random_options, scene_seed
from fastmvs_cli.synthetic.engine import SyntheticScene, load_scene, make_config, make_scene
from fastmvs_cli.synthetic.scenes import KINDS

__all__ = ["KINDS", "SyntheticScene", "load_scene", "make_config", "make_dataset", "make_scene",
           "random_options", "scene_seed"]
