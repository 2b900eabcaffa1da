"""The public API (fastmvs_cli.api, exported by fastmvs_cli) on small synthetic projects the tests
render: one loaded model serving two projects, estimate_depth writing nothing, fuse reading the
workspace's settings.json."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import fastmvs_cli as fm
from fastmvs_cli import depth_io
from fastmvs_cli.config import FuseConfig, NetworkConfig, SceneConfig, ViewConfig
from fastmvs_cli.errors import FastMVSError
from fastmvs_cli.synthetic import make_scene
from shared_data import any_weights

SCENE = SceneConfig(max_size=160)
VIEWS = ViewConfig(num_depth=16, num_src=2)
FUSE = FuseConfig(views=1)  # 5 small views, 2 sources each


def _files(*roots: Path) -> dict[str, tuple[int, int]]:
    """path -> (size, mtime_ns) of every file under ``roots``."""
    return {str(p): (p.stat().st_size, p.stat().st_mtime_ns) for r in roots for p in Path(r).rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def projects(tmp_path_factory):
    root = tmp_path_factory.mktemp("api")
    return [make_scene(root / f"p{seed}", kind="object", num_views=5, size=(160, 128), seed=seed) for seed in (1, 2)]


@pytest.fixture(scope="module")
def model():
    return fm.load_model(any_weights(), device="cpu", precision="float32")


@pytest.fixture(scope="module")
def two_runs(projects, model, tmp_path_factory):
    """Both projects reconstructed with the same loaded model."""
    out = tmp_path_factory.mktemp("runs")
    runs = [fm.reconstruct(p.path, out / p.path.name, model=model, scene_config=SCENE, view_config=VIEWS,
                           fuse_config=FUSE) for p in projects]
    return out, runs


def test_import_is_quick_and_names_the_api():
    """``import fastmvs_cli`` and naming an API function import no torch (the CLI's --help stays quick)."""
    import os
    import subprocess
    import sys

    code = "import sys, fastmvs_cli as fm; f = fm.reconstruct, fm.fuse; print('torch' in sys.modules, callable(f[0]))"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert res.stdout.split() == ["False", "True"], res.stderr
    assert set(fm.__all__) >= {"load_scene", "load_model", "estimate_depth", "compute_depth_maps", "fuse", "reconstruct"}


def test_pycolmap_before_fastmvs_is_refused_with_the_fix_and_fastmvs_first_keeps_zlib_working():
    """pycolmap's Linux wheel exports a zlib of its own (fastmvs_cli.zlib_order): a process that
    loads pycolmap before anything else that loads zlib aborts at its first PNG or compression
    ("free(): invalid pointer", measured with pycolmap 4.2.1: ``import pycolmap`` then
    ``cv2.imencode('.png', ...)`` or ``fm.reconstruct(...)``). ``import fastmvs_cli`` first (or numpy)
    keeps zlib working; pycolmap first is refused on ``import fastmvs_cli`` with the fix, where
    the wheel bundles its zlib. Each case in a fresh interpreter."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))

    def run(code: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)

    work = ("import zlib, cv2, numpy as np\n"
            "for k in range(20): zlib.compress(np.random.default_rng(k).integers(0, 255, 200_000, np.uint8).tobytes(), 1)\n"
            "ok, png = cv2.imencode('.png', np.random.default_rng(0).integers(0, 255, (256, 256, 3), np.uint8))\n"
            "assert ok and (cv2.imdecode(png, cv2.IMREAD_COLOR) is not None)\n"
            "print('zlib works')\n")
    for first in ("import fastmvs_cli, pycolmap\n", "import numpy, pycolmap, fastmvs_cli\n"):
        res = run(first + work)
        assert res.returncode == 0 and "zlib works" in res.stdout, (first, res.returncode, res.stderr[-1500:])
    # does this pycolmap bundle its own zlib? (asked in the safe order: zlib loaded first)
    probe = run("import zlib, ctypes, pycolmap, pycolmap._core as c\n"
                "z = ctypes.CDLL('libz.so.1').deflateEnd\n"
                "print(ctypes.cast(ctypes.CDLL(c.__file__).deflateEnd, ctypes.c_void_p).value"
                " != ctypes.cast(z, ctypes.c_void_p).value)")
    assert probe.returncode == 0, probe.stderr[-1500:]
    late = run("import pycolmap\nimport fastmvs_cli\nprint('imported')")
    if probe.stdout.strip() == "True":
        assert late.returncode == 1 and "import fastmvs_cli (or numpy) before pycolmap" in late.stderr, late.stderr[-1500:]
    else:  # a pycolmap without its own zlib: nothing to refuse
        assert late.returncode == 0 and "imported" in late.stdout, late.stderr[-1500:]


def test_estimate_depth_writes_nothing_and_matches_the_written_maps(projects, model, tmp_path):
    syn = projects[0]
    scene = fm.load_scene(syn.path, workspace=tmp_path / "ws", config=SCENE)
    name = syn.names[2]
    before = _files(syn.path, tmp_path)
    est = fm.estimate_depth(scene, name, model, VIEWS)
    assert _files(syn.path, tmp_path) == before                    # no file written, none touched
    cam = scene.views[[v.name for v in scene.views].index(name)].camera
    assert est.depth.shape == est.confidence.shape == (-(-cam.height // 2), -(-cam.width // 2))
    assert est.depth.dtype == np.float32 and np.allclose(est.camera.K[:2], cam.K[:2] / 2)
    h, w = est.depth.shape
    gt = syn.depth(name)[1::2, 1::2][:h, :w]
    ok = (gt > est.plan.depth.depth_min) & (gt < est.plan.depth.depth_max)
    rel = np.abs(est.depth[ok] - gt[ok]) / gt[ok]
    assert ok.mean() > 0.9 and np.median(rel) < 0.02, f"median relative error {np.median(rel):.4f}"
    # the same view through compute_depth_maps (the depth command's path): the same bits on disk
    run = fm.compute_depth_maps(scene, model, view_config=VIEWS, views=[name])
    assert [p.ref.name for p in run.computed] == [name]
    assert np.array_equal(depth_io.read_pfm(run.results[0].paths["depth"]), est.depth)
    assert np.array_equal(depth_io.read_pfm(run.results[0].paths["conf"]), est.confidence)


def test_one_model_serves_two_projects(two_runs, projects, tmp_path):
    out, (a, b) = two_runs
    assert a.computed == b.computed == 5 and a.points > 0 and b.points > 0
    # the second project with a freshly loaded model: the very same depth maps (nothing carried over)
    fresh = fm.reconstruct(projects[1].path, tmp_path / "fresh", scene_config=SCENE, view_config=VIEWS,
                           fuse_config=FUSE,
                           network=NetworkConfig(device="cpu", precision="float32", weights=str(any_weights())))
    names = sorted(p.name for p in (b.workspace / "depth").glob("*.pfm"))
    assert len(names) == 10                                         # 5 views: depth + confidence
    for n in names:
        assert (b.workspace / "depth" / n).read_bytes() == (fresh.workspace / "depth" / n).read_bytes(), n
    assert fresh.points == b.points
    rec = json.loads((b.workspace / "settings.json").read_text())
    assert rec["inputs"]["project"] == str(projects[1].path.absolute())
    assert rec["network"]["weights"] == str(any_weights()) and rec["network"]["precision"] == "float32"
    assert rec["scene"]["max_size"] == SCENE.max_size


def test_estimator_holds_the_run_state(model):
    """The network module keeps only its layers and settings."""
    for name in ("precision", "scratch", "tuning", "stage_times", "record_times", "weights_id"):
        assert not hasattr(model.model, name), name
    assert model.weights_id and model.weights_id.startswith(Path(any_weights()).name)


def test_compute_depth_maps_skips_finished_views(two_runs, projects, model):
    out, (a, _) = two_runs
    scene = fm.load_scene(projects[0].path, workspace=a.workspace, config=SCENE)
    run = fm.compute_depth_maps(scene, model, view_config=VIEWS)
    assert run.computed == [] and run.skipped == 5


def test_fuse_reads_the_workspace_record(two_runs):
    """fuse(workspace) finds the project and the scene options in settings.json; ply=False returns
    the points without writing; ply=True writes the same cloud."""
    from fastmvs_cli.render import read_cloud

    out, (a, _) = two_runs
    before = _files(a.workspace)
    cloud = fm.fuse(a.workspace, config=FUSE, ply=False, device="cpu")
    assert _files(a.workspace) == before
    assert cloud.ply is None and len(cloud) == a.points and cloud.xyz.shape == (a.points, 3)
    xyz, rgb = read_cloud(a.ply)
    assert np.allclose(np.sort(cloud.xyz, 0), np.sort(xyz, 0), rtol=0, atol=1e-4 * np.abs(xyz).max())
    written = fm.fuse(a.workspace, config=FUSE, device="cpu")
    assert written.ply == a.workspace / "fused.ply" and len(written) == a.points


def test_fuse_without_a_record_names_the_fix(tmp_path):
    (tmp_path / "ws" / "depth").mkdir(parents=True)
    with pytest.raises(FastMVSError, match="pass project="):
        fm.fuse(tmp_path / "ws")


def test_fuse_a_workspace_without_record_takes_the_scene(projects, model, tmp_path):
    """compute_depth_maps alone writes no settings.json: fuse(scene=...) uses the scene the maps were
    made from; the workspace alone (default scene options) is refused, naming the options."""
    small = SceneConfig(max_size=128)                        # not the default: the record would matter
    scene = fm.load_scene(projects[1].path, workspace=tmp_path / "ws", config=small)
    run = fm.compute_depth_maps(scene, model, view_config=VIEWS)
    assert len(run.computed) == 5 and not (tmp_path / "ws" / "settings.json").exists()
    cloud = fm.fuse(scene=scene, config=FUSE, ply=False, device="cpu")
    assert len(cloud) > 0.05 * cloud.totals["pixels"] and not (tmp_path / "ws" / "fused.ply").exists()
    with pytest.raises(FastMVSError, match="--max-size"):
        fm.fuse(tmp_path / "ws", project=projects[1].path, config=FUSE, ply=False, device="cpu")
