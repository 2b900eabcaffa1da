"""`fastmvs reconstruct`: the whole job on a synthetic project, skipping finished views, and
resuming after a kill with the same PLY."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fastmvs_cli.config import FuseConfig, NetworkConfig, ReconstructConfig, SceneConfig, ViewConfig
from fastmvs_cli.reconstruct import run_reconstruct
from fastmvs_cli.render import read_cloud
from shared_data import any_weights

SCENE = SceneConfig(max_size=320)
VIEWS = ViewConfig(num_depth=48, num_src=3)
FUSE = FuseConfig(views=2)  # 8 small views: 2 consistent neighbours of 3


def _run(project: Path, ws: Path, view_config: ViewConfig = VIEWS, **kw):
    net = NetworkConfig(device="cpu", weights=str(any_weights()))
    return run_reconstruct(project, workspace=ws, scene_config=SCENE, view_config=view_config, network=net,
                           fuse_config=FUSE, **kw)


@pytest.fixture(scope="module")
def full_run(synthetic_scene, tmp_path_factory):
    ws = tmp_path_factory.mktemp("recon")
    return _run(synthetic_scene.path, ws)


def test_reconstruct_makes_a_cloud_on_the_surface(full_run, synthetic_scene):
    res = full_run
    assert res.views == res.computed == 8 and res.skipped == 0
    # at least 5 % of all depth pixels survive both filters (8 views of 160 x 128)
    assert res.points > 0.05 * res.fuse_totals["pixels"], res.fuse_totals
    assert res.ply.is_file() and (res.workspace / "settings.json").is_file()
    # every image is a source of several views: its features were computed once (8 misses)
    hits, misses = res.feature_cache
    assert misses == 8 and hits == 8 * VIEWS.num_src
    from fastmvs_cli.eval.cloud import mesh_distances, read_mesh

    xyz, _ = read_cloud(res.ply)
    d = mesh_distances(xyz, *read_mesh(synthetic_scene.path / "gt" / "mesh.ply"))
    depth_scale = np.median([synthetic_scene.depth(n)[synthetic_scene.depth(n) > 0].mean() for n in synthetic_scene.names])
    assert np.median(d) < 0.01 * depth_scale, f"median distance {np.median(d):.4g} to the true surface"


def test_rerun_skips_finished_views(full_run, synthetic_scene):
    before = full_run.ply.read_bytes()
    again = _run(synthetic_scene.path, full_run.workspace)
    assert again.computed == 0 and again.skipped == 8
    assert again.ply.read_bytes() == before


def _cli(project: Path, ws: Path) -> list[str]:
    return [sys.executable, "-m", "fastmvs_cli", "reconstruct", str(project), "--output", str(ws),
            "--max-size", "320", "--num-depth", "48", "--num-src", "3", "--views", "2", "--device", "cpu",
            "--weights", str(any_weights())]


#: A run killed (SIGKILL, from its progress callback) right after its k-th finished view: the same
#: settings as _cli through the library call, so the CLI run after it finds those views done.
KILLED_RUN = """
import os, signal, sys
from pathlib import Path
from fastmvs_cli.config import FuseConfig, NetworkConfig, SceneConfig, ViewConfig
from fastmvs_cli.reconstruct import run_reconstruct

project, ws, weights, k = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3], int(sys.argv[4])

def progress(stage, done, total, message):
    if stage == "depth" and done == k:
        os.kill(os.getpid(), signal.SIGKILL)

run_reconstruct(project, workspace=ws, scene_config=SceneConfig(max_size=320),
                view_config=ViewConfig(num_depth=48, num_src=3), network=NetworkConfig(device="cpu", weights=weights),
                fuse_config=FuseConfig(views=2), progress=progress)
"""


@pytest.mark.slow
def test_killed_run_resumes_to_the_same_cloud(synthetic_scene, tmp_path):
    """Killed after 3 of 8 views, `fastmvs reconstruct` again skips those 3 (their files untouched),
    computes the other 5 and writes the same fused.ply, byte for byte, as an uninterrupted run."""
    # Reference: one uninterrupted run in a fresh process (the same environment as the resumed run:
    # torch's thread count changes float rounding, so in-process results are not compared here).
    env = dict(os.environ, COLUMNS="200")
    ref = subprocess.run(_cli(synthetic_scene.path, tmp_path / "ref"), capture_output=True, text=True, timeout=600,
                         env=env)
    assert ref.returncode == 0, ref.stderr
    ws, k = tmp_path / "ws", 3
    killed = subprocess.run([sys.executable, "-c", KILLED_RUN, str(synthetic_scene.path), str(ws), str(any_weights()),
                             str(k)], capture_output=True, text=True, timeout=600)
    assert killed.returncode == -signal.SIGKILL, (killed.returncode, killed.stderr[-2000:])
    assert not (ws / "fused.ply").exists()
    def files(paths):  # a rewrite (temporary name + rename) changes the inode even for equal bytes
        return {p: (p.stat().st_ino, p.stat().st_mtime_ns, p.read_bytes()) for p in paths}

    done = files(p for p in (ws / "depth").iterdir() if not p.name.startswith("."))
    assert len([p for p in done if p.name.endswith("_cam.txt")]) == k, sorted(p.name for p in done)
    res = subprocess.run(_cli(synthetic_scene.path, ws), capture_output=True, text=True, timeout=600, env=env)
    assert res.returncode == 0, res.stderr
    assert f"{8 - k} views computed" in res.stdout and f"{k} already done" in res.stdout, res.stdout
    assert files(done) == done, "the finished views were rewritten"
    assert (ws / "fused.ply").read_bytes() == (tmp_path / "ref" / "fused.ply").read_bytes()
    assert not [p for p in (ws / "depth").iterdir() if p.name.startswith(".")], "temporary files left"


@pytest.mark.slow
def test_rerun_with_other_settings_redoes_the_views(full_run, synthetic_scene, tmp_path):
    """A view made with other depth hypotheses, sources or weights is not 'already done': its
    made_with file differs, so the rerun recomputes it and its files then say how it was made."""
    import json
    import shutil

    ws = tmp_path / "ws"
    shutil.copytree(full_run.workspace, ws)
    other = _run(synthetic_scene.path, ws, view_config=ViewConfig(num_depth=32, num_src=3))
    assert other.computed == 8 and other.skipped == 0
    stems = sorted(p.name[: -len("_cam.txt")] for p in (ws / "depth").glob("*_cam.txt"))
    made = json.loads((ws / "depth" / f"{stems[0]}.made_with.json").read_text())
    assert made["depth"][2] == 32 and len(made["sources"]) == 3 and made["weights"].startswith(any_weights().name)
    from fastmvs_cli import depth_io

    assert depth_io.read_cam_txt(ws / "depth" / f"{stems[0]}_cam.txt").num_depth == 32
    same = _run(synthetic_scene.path, ws, view_config=ViewConfig(num_depth=32, num_src=3))
    assert same.computed == 0 and same.skipped == 8
    fewer = _run(synthetic_scene.path, ws, view_config=ViewConfig(num_depth=32, num_src=2))
    assert fewer.computed == 8


@pytest.mark.slow
def test_overwrite_recomputes(full_run, synthetic_scene):
    res = _run(synthetic_scene.path, full_run.workspace, config=ReconstructConfig(overwrite=True))
    assert res.computed == 8 and res.skipped == 0


def test_cache_friendly_order_and_eviction_need_fewer_feature_computations():
    """On a ring of 30 images where each view uses its 2 neighbours on either side, processed in a
    scrambled order: the reordering plus Belady eviction computes each image about once, plain LRU
    in the given order far more often; every plan is still run exactly once."""
    from types import SimpleNamespace as NS

    from fastmvs_cli.depth import FeatureCache
    from fastmvs_cli.reconstruct import feature_cache_order

    n, cap = 30, 6
    plans = [NS(views=[NS(image_id=(i + d) % n) for d in (0, 1, -1, 2, -2)], ref=NS(name=str(i)))
             for i in np.random.default_rng(0).permutation(n)]

    class Counting(FeatureCache):                    # the real cache; only the network is left out
        def __init__(self):
            super().__init__(estimator=None, scene=None, capacity=cap)

        def _compute(self, view, size, quarters=0):
            return None

    def misses(order, expect):
        c = Counting()
        if expect:
            c.expect(order)
        for p in order:
            for v in p.views:
                c.get(v, (64, 64))
        return c.misses

    order = feature_cache_order(plans, cap)
    assert sorted(p.ref.name for p in order) == sorted(p.ref.name for p in plans)
    lru, smart = misses(plans, False), misses(order, True)
    assert smart <= n + 3 and lru > 2 * n, (lru, smart)


@pytest.mark.slow
def test_poor_views_are_counted_not_fatal(tmp_path):
    """Issue 16.6/16.8: one view without points does not stop reconstruct; the summary counts the
    skipped and poor views, the feature computations and the turns."""
    from fastmvs_cli.cli import summary_ranges, summary_turns, summary_views
    from test_views import poor_view_project

    poor_view_project(tmp_path / "p")
    res = _run(tmp_path / "p", tmp_path / "ws")
    assert res.registered == 11 and res.views == 10 and res.computed == 10
    assert res.skipped_views == {"sky.png": "no source views"}
    assert res.poor_views == {"three.png": "neighbours", "edge.png": "sources"}
    assert res.points > 0 and sum(res.turns.values()) == 10
    text = summary_views(res)
    assert "10 views planned of 11 registered" in text and "1 skipped (sky.png: no source views)" in text
    assert "1 from their neighbours, 1 from their sources" in text
    assert summary_turns({0: 3, 1: 0, 2: 5, 3: 2}) == "5 turned by 180°, 2 turned by 270°, 3 not turned"
    assert summary_turns(res.turns).endswith(("not turned", "no view turned"))
    r = res.ranges  # every view's range from its own points, nothing apart from the rest on this ring
    assert r["views"] == res.views and r["left_out_views"] == r["kept_views"] == 0, r
    assert summary_ranges(r).startswith(("every view in linear depth", f"{r['inverse']} of {r['views']} views"))
    assert summary_ranges({"views": 49, "inverse": 3, "left_out_views": 11, "left_out_points": 87, "kept_views": 2,
                           "kept_points": 190}) == (
        "3 of 49 views in inverse depth (far/near >= 4); 11 leave out 87 sparse points far apart from the rest "
        "(strays); 2 keep 190 points far apart from the rest (the only ones in a part of the picture)")
    assert res.feature_cache[1] >= 10  # every view's features at least once


def _within_exact(proj: Path, ws: Path) -> float:
    """Share of the depth pixels of every view in ``ws/depth`` within 1 % of the rendered project's
    exact depth (GT at full size, sampled at the maps' half-size pixel centres)."""
    from fastmvs_cli.depth_io import read_pfm

    hits = []
    for cam_file in sorted((ws / "depth").glob("*_cam.txt")):
        stem = cam_file.name[:-len("_cam.txt")]
        pred = read_pfm(ws / "depth" / f"{stem}.pfm")                         # [h/2, w/2]
        gt = read_pfm(proj / "gt" / "depth" / f"{stem}.pfm")[1::2, 1::2]
        m = (gt > 0) & (pred > 0)
        hits.append(np.abs(pred[m] / gt[m] - 1) < 0.01)
    return float(np.mean(np.concatenate(hits)))


@pytest.mark.slow
def test_fastmvs_reconstruct_is_the_same_in_any_unit(tmp_path):
    """A COLMAP model's unit is arbitrary (SfM fixes no scale): the same rendered scene in scene units,
    in thousandths of them and in thousands (make_scene's ``scale``: poses, points and GT depth
    multiplied by 1000 or 0.001, images identical) must give the same plans, depth and cloud up
    to that factor, through the installed CLI at its defaults. Measured (8 views 320x256, ours,
    CPU float32, one Gauss-Newton step, before 5 became the default): 100,588 / 101,249 / 100,590
    points; share of pixels within 1 % of the exact depth 64.04 / 64.03 / 64.06 %; 3-5 % of the
    confident pixels at 1000x and 0.1-0.7 % at 0.001x differ by more than 1 % from the run in scene
    units (ambiguous pixels where rounding flips the answer)."""
    from fastmvs_cli.depth_io import read_cam_txt
    from fastmvs_cli.eval import cloud
    from fastmvs_cli.synthetic import make_scene
    from test_bad_inputs import fastmvs

    runs = {}
    for scale in (1.0, 1000.0, 0.001):
        proj, ws = tmp_path / f"proj{scale:g}", tmp_path / f"ws{scale:g}"
        make_scene(proj, kind="object", num_views=8, size=(320, 256), seed=11, scale=scale, dense_points=False)
        res = fastmvs("reconstruct", proj, "-o", ws, "--device", "cpu", "--weights", any_weights(), timeout=300)
        assert res.returncode == 0, (scale, res.stdout[-2000:], res.stderr[-2000:])
        cams = {f.name[:-len("_cam.txt")]: read_cam_txt(f) for f in sorted((ws / "depth").glob("*_cam.txt"))}
        runs[scale] = dict(xyz=cloud.read_points(ws / "fused.ply"), within=_within_exact(proj, ws), cams=cams)
    base = runs[1.0]
    n0 = len(base["xyz"])
    assert n0 > 50_000 and base["within"] > 0.5, (n0, base["within"])
    for scale in (1000.0, 0.001):
        r = runs[scale]
        for name, cam in r["cams"].items():  # the same ranges and hypotheses, in the other unit
            c0 = base["cams"][name]
            assert cam.num_depth == c0.num_depth, name
            np.testing.assert_allclose([cam.depth_min, cam.depth_max], [scale * c0.depth_min, scale * c0.depth_max],
                                       rtol=1e-5)
        assert abs(len(r["xyz"]) - n0) < 0.02 * n0, (scale, len(r["xyz"]), n0)
        assert abs(r["within"] - base["within"]) < 0.005, (scale, r["within"], base["within"])
        near = cloud.nearest_distances(r["xyz"] / scale, base["xyz"])  # [N] in scene units
        assert np.median(near) < 1e-4 * 5.0 and np.mean(near < 0.01 * 5.0) > 0.99, (scale, np.median(near))


@pytest.mark.slow
def test_fastmvs_gn_steps_refine_towards_the_exact_depth_and_count_as_a_setting(tmp_path):
    """`--gn-steps`: more Gauss-Newton steps (the default, NetworkConfig.gn_steps) bring more pixels
    within 1 % of the exact depth than the paper's one, on a rendered scene through the installed
    CLI (measured, ours: 64.95 % with one step, 69.07 % with five); the count is part of each view's
    made_with record, so a rerun at another count redoes every view, and at the same count skips
    them. A bad count is refused before any work."""
    from fastmvs_cli.synthetic import make_scene
    from test_bad_inputs import fastmvs, refused

    proj, ws = tmp_path / "proj", tmp_path / "ws"
    make_scene(proj, kind="object", num_views=8, size=(320, 256), seed=12, dense_points=False)
    args = ("reconstruct", proj, "-o", ws, "--device", "cpu", "--weights", any_weights())

    def steps_recorded() -> set:
        import json
        return {json.loads(p.read_text()).get("gn_steps", 1) for p in (ws / "depth").glob("*.made_with.json")}

    refused(fastmvs(*args, "--gn-steps", "0"), "--gn-steps")
    assert not (ws / "depth").exists() or not any((ws / "depth").iterdir())
    runs = {}
    for steps in ("1", None, None):
        res = fastmvs(*args, *(("--gn-steps", steps) if steps else ()), timeout=300)
        assert res.returncode == 0, (steps, res.stdout[-2000:], res.stderr[-2000:])
        runs.setdefault(steps, []).append((res.stdout, _within_exact(proj, ws), steps_recorded()))
    (out1, w1, rec1), = runs["1"]
    (out_n, w_n, rec_n), (again, _, _) = runs[None]
    assert NetworkConfig.gn_steps > 1 and rec1 == {1} and rec_n == {NetworkConfig.gn_steps}
    assert "8 views computed" in out_n and "0 already done" in out_n, out_n[-1500:]
    assert "0 views computed" in again and "8 already done" in again, again[-1500:]
    assert w_n > w1 + 0.005, (w1, w_n)
