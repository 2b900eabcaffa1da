"""What users run, as they run it: the installed `fastmvs` console script as a subprocess
(``--version``, ``demo``, ``fuse --colmap-workspace``) on projects built here."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from fastmvs_cli import __version__
from shared_data import REPO, any_weights
from test_bad_inputs import SMALL, fastmvs, project, refused


def test_version_is_the_package_version():
    res = fastmvs("--version")
    assert res.returncode == 0 and res.stdout == f"fastmvs {__version__}\n", (res.stdout, res.stderr)
    assert tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"] == __version__


@pytest.mark.slow
def test_demo_reconstructs_and_scores_its_synthetic_project(tmp_path):
    """About 15-20 s on 2 cores: render, reconstruct with the default weights, evaluate, render."""
    folder = tmp_path / "demo"
    res = fastmvs("demo", folder, "--device", "cpu", timeout=600)
    assert res.returncode == 0, (res.stdout[-2000:], res.stderr[-2000:])
    ws = folder / "workspace"
    for line in ("project", "point cloud", "cloud view", "depth maps", "eval"):
        assert any(ln.startswith(line) for ln in res.stdout.splitlines()), (line, res.stdout)
    n = len(list((folder / "project" / "images").iterdir()))
    assert n >= 8 and len(list((ws / "depth").glob("*_cam.txt"))) == n and len(list((ws / "depth").glob("*.png"))) == n
    assert (folder / "cloud.png").stat().st_size > 10_000 and (ws / "fused.ply").is_file()
    made = json.loads(next((ws / "depth").glob("*.made_with.json")).read_text())
    assert made["weights"].startswith("fastmvsnet.safetensors:")          # the default weights
    rep = json.loads((ws / "eval.json").read_text())["cloud_vs_gt"]
    widest = max(rep["fscore"], key=float)
    # measured: F 95.4 % at 0.05 (the widest threshold), 71.1 % at 0.01
    assert rep["fscore"][widest] > 0.9 and rep["precision"][widest] > 0.85, rep["fscore"]


@pytest.mark.slow
def test_fuse_also_exports_a_colmap_workspace(tmp_path):
    """`fuse --colmap-workspace DIR` writes fused.ply and the depth maps as a COLMAP dense workspace
    that pycolmap reads: each map is ours where the photometric filter keeps it, 0 elsewhere."""
    import pycolmap

    from fastmvs_cli.config import FuseConfig
    from fastmvs_cli.depth_io import read_cam_txt, read_pfm

    proj = project(tmp_path / "proj")
    ws, out = proj / "fastmvs", tmp_path / "dense"
    assert fastmvs("reconstruct", proj, *SMALL, "--views", "1", "--weights", any_weights()).returncode == 0
    (ws / "fused.ply").unlink()
    res = fastmvs("fuse", proj, "--views", "1", "--num-src", "2", "--device", "cpu", "--colmap-workspace", out)
    assert res.returncode == 0, res.stderr
    assert f"COLMAP workspace -> {out}" in res.stdout and (ws / "fused.ply").is_file()
    rec = pycolmap.Reconstruction(str(out / "sparse"))
    assert rec.num_reg_images() == 6 and rec.num_points3D() > 0
    prob = FuseConfig().prob
    for image in rec.images.values():
        stem = Path(image.name).stem
        depth, conf = read_pfm(ws / "depth" / f"{stem}.pfm"), read_pfm(ws / "depth" / f"{stem}.conf.pfm")
        dm = pycolmap.DepthMap()
        dm.read(str(out / "stereo" / "depth_maps" / f"{image.name}.geometric.bin"))
        assert np.array_equal(dm.to_array(), np.where(conf >= prob, depth, 0)), image.name
        assert (out / "images" / image.name).is_file()
        K = read_cam_txt(ws / "depth" / f"{stem}_cam.txt").K
        cam = rec.cameras[image.camera_id]
        assert (cam.width, cam.height) == (depth.shape[1], depth.shape[0])
        # COLMAP's MVS puts pixel centres at integers: the principal point moves by half a pixel
        assert np.allclose(cam.params, [K[0, 0], K[1, 1], K[0, 2] - 0.5, K[1, 2] - 0.5], atol=1e-4)
    # a folder that is not an earlier export is refused, in one line naming it, and left as it was
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    line = refused(fastmvs("fuse", proj, "--views", "1", "--num-src", "2", "--device", "cpu",
                           "--colmap-workspace", tmp_path / "mine"), "mine")
    assert "not an earlier fastmvs export" in line and (tmp_path / "mine" / "notes.txt").read_text() == "keep"
