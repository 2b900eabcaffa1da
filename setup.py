"""The one packaging rule pyproject.toml cannot state: the wheel carries the default weights.

They stay in ``weights/`` at the repository's top level (``fastmvs_cli.config.DEFAULT_WEIGHTS``
finds them there in a checkout) and go into the wheel as the data package
``fastmvs_cli/default_weights/``. Everything else is in pyproject.toml.
"""

from setuptools import find_namespace_packages, setup

setup(
    packages=find_namespace_packages(include=["fastmvs_cli", "fastmvs_cli.*"],
                                     exclude=["*.__pycache__"]) + ["fastmvs_cli.default_weights"],
    package_dir={"fastmvs_cli.default_weights": "weights"},
    package_data={"fastmvs_cli": ["py.typed", "network/kernels.c"],
                  "fastmvs_cli.default_weights": ["fastmvsnet.safetensors", "fastmvsnet.json", "README.md"]},
)
