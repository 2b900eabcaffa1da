"""Packaging (issue 18.3): the wheel holds the whole package, ``py.typed`` and the default weights
(kept in ``weights/`` at the top of the repository, carried as ``fastmvs_cli/default_weights/``),
and installed into a fresh venv (not editable) it runs ``fastmvs demo`` with those weights."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: What a source tree holds that is not part of it (built or run output, environments).
NOT_SOURCE = shutil.ignore_patterns(".git", ".venv", "venv", "build", "dist", "*.egg-info", "__pycache__",
                                    ".pytest_cache", "out", "demo", "runs", "*.pyc")


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel built from a copy of this checkout (the checkout gets no build/ folder)."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    shutil.copytree(REPO, src, ignore=NOT_SOURCE)
    res = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                          "-w", str(tmp / "dist"), str(src)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    (path,) = (tmp / "dist").glob("fastmvs-*.whl")
    return path


def test_wheel_holds_the_package_the_weights_and_py_typed(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        modules = {str(p.relative_to(REPO)) for p in (REPO / "fastmvs_cli").rglob("*.py")}
        assert not modules - names, f"modules missing from the wheel: {sorted(modules - names)}"
        assert {"fastmvs_cli/py.typed", "fastmvs_cli/network/kernels.c"} <= names
        for name in ("fastmvsnet.safetensors", "fastmvsnet.json"):
            packed = z.read(f"fastmvs_cli/default_weights/{name}")
            assert _sha256(packed) == _sha256((REPO / "weights" / name).read_bytes()), name
        assert not [n for n in names if n.startswith(("tests/", "bench/", "weights/", "docs/"))], sorted(names)
        (entry,) = [n for n in names if n.endswith(".dist-info/entry_points.txt")]
        assert "fastmvs = fastmvs_cli.cli:main" in z.read(entry).decode()


def test_a_checkout_finds_the_weights_in_its_top_level_folder():
    from fastmvs_cli import config

    assert config.DEFAULT_WEIGHTS == REPO / "weights" / "fastmvsnet.safetensors"
    assert config.DEFAULT_WEIGHTS.is_file() and config.DEFAULT_WEIGHTS.with_suffix(".json").is_file()


@pytest.mark.slow
def test_the_wheel_in_a_fresh_venv_runs_the_demo_with_its_weights(wheel, tmp_path):
    """About 25 s on 2 cores. The venv gets the wheel only; its dependencies come from this
    Python's site-packages through a .pth file (a path entry: nothing of this checkout and no
    editable install of fastmvs is on it), so nothing is downloaded."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    py = venv / "bin" / "python"
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    deps = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (site / "zz_fastmvs_test_dependencies.pth").write_text("\n".join(sorted(deps)) + "\n")
    res = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    where = subprocess.run([str(py), "-c", "from fastmvs_cli.config import DEFAULT_WEIGHTS as w; print(w)"],
                           capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert Path(where.stdout.strip()) == site / "fastmvs_cli" / "default_weights" / "fastmvsnet.safetensors", where

    demo = tmp_path / "demo"
    res = subprocess.run([str(venv / "bin" / "fastmvs"), "demo", str(demo)], capture_output=True, text=True,
                         env=dict(env, COLUMNS="200"), cwd=tmp_path, timeout=600)
    assert res.returncode == 0, (res.stdout[-2000:], res.stderr[-2000:])
    assert (demo / "workspace" / "fused.ply").is_file() and (demo / "workspace" / "eval.json").is_file()
    made = json.loads(next((demo / "workspace" / "depth").glob("*.made_with.json")).read_text())
    sha = _sha256((REPO / "weights" / "fastmvsnet.safetensors").read_bytes())
    assert made["weights"] == f"fastmvsnet.safetensors:{sha[:16]}", made["weights"]
