"""Synthetic data engine: random textured scenes rendered into real COLMAP projects with exact ground truth.

``make_scene(out_dir, kind="object", num_views=10, size=(640, 512), seed=0, **options)`` renders one
scene (see :mod:`fastmvs_cli.synthetic.engine` for the files it writes and
:class:`fastmvs_cli.synthetic.config.SyntheticConfig` for the options); ``load_scene(path)`` opens it again
(the training scenes' variety is :mod:`fastmvs_cli.train.variety`).
"""

from fastmvs_cli.synthetic.engine import SyntheticScene, load_scene, make_config, make_scene
from fastmvs_cli.synthetic.scenes import KINDS

__all__ = ["KINDS", "SyntheticScene", "load_scene", "make_config", "make_scene"]
