"""The Ray backend (issue 19): the same depth files and the same fused.ply as the local run, on a
local Ray instance (2 CPUs); a killed actor is retried, a killed driver resumes. Skipped where
Ray is not installed (the [ray] extra; CI installs it)."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fastmvs_cli.config import FuseConfig, NetworkConfig, RayConfig, ReconstructConfig, SceneConfig, ViewConfig
from fastmvs_cli.reconstruct import run_reconstruct
from shared_data import DTU, any_weights, need

ray = pytest.importorskip("ray", reason='Ray is not installed (pip install "fastmvs[ray]")')
pytestmark = pytest.mark.ray

SCENE = SceneConfig(max_size=320)
VIEWS = ViewConfig(num_depth=48, num_src=3)
FUSE = FuseConfig(views=2)
#: Every file a depth run writes per view (the preview PNG included).
DEPTH_SUFFIXES = (".pfm", ".txt", ".png", ".json")


@pytest.fixture(scope="module")
def ray_instance():
    """One local Ray instance for the module (2 CPUs, loopback, no dashboard), shut down after."""
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=256 * 2**20, log_to_driver=False)
    yield
    ray.shutdown()


def _run(project: Path, ws: Path, scene: SceneConfig = SCENE, **kw):
    net = NetworkConfig(device="cpu", weights=str(any_weights()))
    return run_reconstruct(project, workspace=ws, scene_config=scene, view_config=VIEWS, network=net,
                           fuse_config=FUSE, **kw)


def _same_files(a: Path, b: Path) -> None:
    """Every depth file of workspace a has a byte-identical twin in b, and the PLYs are identical."""
    names = sorted(p.name for p in (a / "depth").iterdir() if p.suffix in DEPTH_SUFFIXES)
    assert names and names == sorted(p.name for p in (b / "depth").iterdir() if p.suffix in DEPTH_SUFFIXES)
    differ = [n for n in names if (a / "depth" / n).read_bytes() != (b / "depth" / n).read_bytes()]
    assert not differ, f"{len(differ)} depth files differ, e.g. {differ[:3]}"
    assert (a / "fused.ply").read_bytes() == (b / "fused.ply").read_bytes()


@pytest.fixture(scope="module")
def local_run(synthetic_scene, tmp_path_factory):
    return _run(synthetic_scene.path, tmp_path_factory.mktemp("local"))


@pytest.mark.parametrize("images", ["ship", "path"])
def test_ray_gives_the_local_files(ray_instance, local_run, synthetic_scene, tmp_path, images):
    """Two actors, groups of 3 views; images through the object store or read from the project:
    the same depth files, the same PLY and the same counts as the local run."""
    import json

    ticks = []
    rc = RayConfig(address="auto", actors=2, group_views=3, images=images)
    res = _run(synthetic_scene.path, tmp_path / "ws", ray_config=rc, progress=lambda *a: ticks.append(a))
    assert res.computed == 8 and res.points == local_run.points > 0
    _same_files(local_run.workspace, res.workspace)
    # fused.json: the same per-view counts (not the seconds)
    a, b = (json.loads((w / "fused.json").read_text()) for w in (local_run.workspace, res.workspace))
    assert a["views"] == b["views"] and a["totals"] == b["totals"]
    # the bar: every view ticked, in order, fed from the actors' results
    depth = [t for t in ticks if t[0] == "depth"]
    assert [t[1] for t in depth] == list(range(9)) and all(t[2] == 8 for t in depth)
    assert "views/s" in depth[-1][3]
    # three images per group are new to its actor at most: fewer computations than views * 4
    hits, misses = res.feature_cache
    assert hits + misses == 8 * (VIEWS.num_src + 1) and misses < 8 * (VIEWS.num_src + 1) - 8


def _actor_pids() -> list[int]:
    import psutil

    out = []
    for p in psutil.Process().children(recursive=True):
        try:
            if "DepthWorker" in " ".join(p.cmdline()):
                out.append(p.pid)
        except psutil.Error:
            continue
    return out


def test_killed_actor_is_retried_with_the_same_result(ray_instance, local_run, synthetic_scene, tmp_path):
    """kill -9 of an actor's process after the first finished view: Ray restarts it, its calls
    are retried, and every file is still the local run's."""
    killed = []

    def progress(stage, done, total, message):
        if stage == "depth" and done == 1 and not killed:
            pids = _actor_pids()
            assert pids, "no DepthWorker process found"
            os.kill(pids[0], signal.SIGKILL)
            killed.append(pids[0])

    rc = RayConfig(address="auto", actors=2, group_views=1, images="ship")
    res = _run(synthetic_scene.path, tmp_path / "ws", ray_config=rc, progress=progress)
    assert killed and res.computed == 8
    _same_files(local_run.workspace, res.workspace)


def test_rerun_on_ray_skips_finished_views(ray_instance, local_run, synthetic_scene, tmp_path):
    import shutil

    ws = tmp_path / "ws"
    shutil.copytree(local_run.workspace, ws)
    for p in sorted((ws / "depth").glob("*_cam.txt"))[:3]:  # three views "not done"
        p.unlink()
    res = _run(synthetic_scene.path, ws, ray_config=RayConfig(address="auto"))
    assert res.computed == 3 and res.skipped == 5
    _same_files(local_run.workspace, ws)


@need(DTU.parent / "templeSparseRing")
def test_temple_sparse_ring_on_ray_is_the_local_run(ray_instance, tmp_path):
    """templeSparseRing (16 views): the same depth files and PLY on Ray as locally."""
    project = DTU.parent / "templeSparseRing"
    local = _run(project, tmp_path / "local")
    rc = RayConfig(address="auto", actors=2, group_views=4, images="ship")
    res = _run(project, tmp_path / "ray", ray_config=rc)
    assert res.computed == local.computed == 16 and res.points == local.points > 0
    _same_files(local.workspace, res.workspace)


# --- the installed CLI ------------------------------------------------------------------------


def _cli(project: Path, ws: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "fastmvs_cli", "reconstruct", str(project), "--output", str(ws),
            "--max-size", "320", "--num-depth", "48", "--num-src", "3", "--views", "2", "--device", "cpu",
            "--weights", str(any_weights()), *extra]


def test_cli_ray_local_resumes_after_a_killed_driver(synthetic_scene, tmp_path):
    """`fastmvs reconstruct --ray local` killed (-9, with its Ray instance) after its first finished
    view; the rerun skips the finished views and gives the PLY of an uninterrupted local run."""
    ref = subprocess.run(_cli(synthetic_scene.path, tmp_path / "ref"), capture_output=True, text=True, timeout=600)
    assert ref.returncode == 0, ref.stderr
    ws = tmp_path / "ws"
    cmd = _cli(synthetic_scene.path, ws, "--ray", "local")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 300
    while not (ws / "depth").is_dir() or not any((ws / "depth").glob("*_cam.txt")):
        if time.time() > deadline or proc.poll() is not None:
            break
        time.sleep(0.002)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = len(list((ws / "depth").glob("*_cam.txt")))
    assert 1 <= done < 8, f"{done} views finished before the kill"
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    assert "already done" in res.stdout and f"{8 - done} views computed" in res.stdout
    _same_files(tmp_path / "ref", ws)
    assert not [p for p in (ws / "depth").iterdir() if p.name.startswith(".")], "temporary files left"


def test_cli_depth_list_and_fuse_on_ray(local_run, synthetic_scene, tmp_path):
    """`fastmvs depth --view A,B --ray local --ray-actors 2 --ray-group 1` writes those views as the
    local run did, one per actor; `fastmvs fuse --ray local` on the local run's depth maps writes its
    PLY again, byte for byte; `fuse --device cuda --ray local` on a cluster without GPUs says so in
    one line instead of waiting for a GPU."""
    import shutil

    ws = tmp_path / "ws"
    shutil.copytree(local_run.workspace, ws)
    stems = sorted(p.name[: -len("_cam.txt")] for p in (ws / "depth").glob("*_cam.txt"))[:2]
    names = [n for n in synthetic_scene.names if Path(n).stem in stems]
    for s in stems:
        for p in (ws / "depth").glob(f"{s}*"):
            p.unlink()
    (ws / "fused.ply").unlink()
    base = [sys.executable, "-m", "fastmvs_cli"]
    opts = ["--output", str(ws), "--max-size", "320", "--num-depth", "48", "--num-src", "3", "--device", "cpu"]
    dep = subprocess.run(base + ["depth", str(synthetic_scene.path), "--view", ",".join(names), *opts,
                                 "--weights", str(any_weights()), "--ray", "local", "--ray-actors", "2",
                                 "--ray-group", "1"],
                         capture_output=True, text=True, timeout=600)
    assert dep.returncode == 0, dep.stderr
    assert "2 views on 2 Ray actors" in dep.stdout
    import torch

    if not torch.cuda.is_available():
        gpu = subprocess.run(base + ["fuse", str(synthetic_scene.path), "--output", str(ws), "--views", "2",
                                     "--device", "cuda", "--ray", "local"], capture_output=True, text=True, timeout=600)
        assert gpu.returncode == 2 and "has no GPU" in gpu.stderr, gpu.stderr
        assert not (ws / "fused.ply").exists()
    fuse = subprocess.run(base + ["fuse", str(synthetic_scene.path), "--output", str(ws), "--views", "2",
                                  "--device", "cpu", "--ray", "local"], capture_output=True, text=True, timeout=600)
    assert fuse.returncode == 0, fuse.stderr
    _same_files(local_run.workspace, ws)


def test_without_ray_the_flag_says_how_to_install_it(synthetic_scene, tmp_path):
    """Where Ray cannot be imported, --ray fails with one line naming the extra; a list of views
    without --ray says it needs --ray."""
    code = ("import sys; sys.modules['ray'] = None; from fastmvs_cli.cli import main; "
            f"sys.argv = ['fastmvs', 'reconstruct', {str(synthetic_scene.path)!r}, '--output', "
            f"{str(tmp_path / 'ws')!r}, '--device', 'cpu', '--ray', 'local']; main()")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and 'pip install "fastmvs[ray]"' in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    names = ",".join(synthetic_scene.names[:2])
    res = subprocess.run([sys.executable, "-m", "fastmvs_cli", "depth", str(synthetic_scene.path), "--view", names,
                          "--output", str(tmp_path / "ws"), "--device", "cpu"], capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 2 and "need --ray" in res.stderr, res.stderr
    res = subprocess.run([sys.executable, "-m", "fastmvs_cli", "reconstruct", str(synthetic_scene.path),
                          "--output", str(tmp_path / "ws"), "--device", "cpu", "--ray-actors", "2"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and "--ray-actors and --ray-group need --ray" in res.stderr, res.stderr
    assert not (tmp_path / "ws").exists() or not any((tmp_path / "ws").rglob("*.pfm"))


def test_bad_ray_settings_are_refused():
    from fastmvs_cli.distributed import RayError, check_config

    for bad in (RayConfig(address="local", images="nfs"), RayConfig(address="local", actors=0),
                RayConfig(address=" "), RayConfig(address="local", fuse_gpu_share=0)):
        with pytest.raises(RayError):
            check_config(bad)
    check_config(dataclasses.replace(RayConfig(), address="auto"))
