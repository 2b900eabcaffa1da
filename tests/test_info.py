"""`fastmvs info` through the CLI (typer's CliRunner and the installed console script)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from colmap_builder import CameraSpec, ring_project
from fastmvs_cli.cli import app
from fastmvs_cli.config import ViewConfig
from fastmvs_cli.scene import load_scene
from fastmvs_cli.views import plan_views
from shared_data import DTU, need

runner = CliRunner()


def one_error_line(result) -> str:
    """The single non-empty line a failed command printed; checks there is no traceback."""
    text = result.output
    lines = [ln for ln in text.splitlines() if ln.strip()]
    assert result.exit_code == 2, (result.exit_code, text, result.exception)
    assert "Traceback" not in text
    assert len(lines) == 1, text
    assert lines[0].startswith("error:")
    return lines[0]


def test_info_json_shape_matches_library(tmp_path):
    proj = tmp_path / "proj"
    ring_project(proj, n_views=6, camera=CameraSpec("PINHOLE", 800, 600, [700, 700, 400, 300]))
    out = tmp_path / "info.json"
    res = runner.invoke(app, ["info", str(proj), "--json", str(out), "--max-size", "640", "--num-src", "3"])
    assert res.exit_code == 0, res.output
    assert "Views" in res.output and "view_00.png" in res.output
    rep = json.loads(out.read_text())
    assert len(rep["views"]) == 6
    v0 = rep["views"][0]
    assert {"image_id", "name", "camera", "sources", "depth_min", "depth_max", "num_depth"} <= set(v0)
    assert v0["camera"]["model"] == "PINHOLE" and (v0["camera"]["width"], v0["camera"]["height"]) == (640, 480)  # the whole resized frame
    assert len(v0["camera"]["params"]) == 4
    assert all({"image_id", "name", "score", "turn_deg"} == set(s) for s in v0["sources"]) and len(v0["sources"]) == 3
    assert v0["num_depth"] == 48 and v0["depth_min"] < v0["depth_max"]  # 48 planes at 640 px
    # the same numbers as the library gives
    from fastmvs_cli.config import SceneConfig

    scene = load_scene(proj, config=SceneConfig(max_size=640))
    plans = plan_views(scene, ViewConfig(num_src=3))
    for p, j in zip(plans, rep["views"]):
        assert j["name"] == p.ref.name and j["image_id"] == p.ref.image_id
        assert [s["name"] for s in j["sources"]] == [s.name for s, _ in p.sources]
        assert np.isclose(j["depth_min"], p.depth.depth_min) and np.isclose(j["depth_max"], p.depth.depth_max)
        assert np.allclose(j["camera"]["params"], p.ref.camera.params)
    assert rep["points"]["count"] == len(scene.point_ids)


def test_info_in_current_folder_with_view_and_overrides(tmp_path, monkeypatch):
    ring_project(tmp_path, n_views=5)
    monkeypatch.chdir(tmp_path)
    res = runner.invoke(app, ["info", "--view", "view_01.png", "--sources", "view_02.png,view_04.png",
                              "--depth-min", "2", "--depth-max", "6", "--num-depth", "48", "--json", "r.json"])
    assert res.exit_code == 0, res.output
    rep = json.loads((tmp_path / "r.json").read_text())
    (v,) = rep["views"]
    assert v["name"] == "view_01.png" and [s["name"] for s in v["sources"]] == ["view_02.png", "view_04.png"]
    assert (v["depth_min"], v["depth_max"], v["num_depth"]) == (2.0, 6.0, 48)
    res = runner.invoke(app, ["info", "--sources", "view_02.png"])
    assert "--view" in one_error_line(res)
    res = runner.invoke(app, ["info", "--num-depth", "50"])
    assert "multiple of 8" in one_error_line(res)


def _tree(folder: Path) -> dict[str, tuple[int, int, bytes]]:
    """Every file under a folder: relative path -> (size, mtime_ns, contents)."""
    return {p.relative_to(folder).as_posix(): (p.stat().st_size, p.stat().st_mtime_ns, p.read_bytes())
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("camera", [CameraSpec("SIMPLE_RADIAL", 320, 240, [300.0, 160.0, 120.0, -0.08]),
                                    CameraSpec("OPENCV", 330, 250, [280.0, 285.0, 161.0, 119.0, -0.12, 0.03, 0.001, -0.002])])
def test_info_writes_nothing_and_shows_what_reconstruct_uses(tmp_path, camera):
    """Issue 16.5: info on a distorted project leaves it byte for byte unchanged (no new files), and
    its cameras (sizes, K) and keypoints are those of the undistorted images depth/reconstruct use."""
    ring_project(tmp_path / "p", n_views=4, camera=camera)
    before = _tree(tmp_path / "p")
    res = runner.invoke(app, ["info", str(tmp_path / "p"), "--json", str(tmp_path / "r.json")])
    assert res.exit_code == 0, res.output
    assert "pycolmap will undistort" in res.output
    assert _tree(tmp_path / "p") == before
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["undistorted"] and rep["undistort_pending"]
    # what reconstruct uses: the undistorted model and images pycolmap writes into the workspace
    written = load_scene(tmp_path / "p")
    assert written.undistorted and not written.undistort_pending and (tmp_path / "p" / "fastmvs" / "undistorted").is_dir()
    shown = load_scene(tmp_path / "p", write=False)  # reuses what was just written, still writing nothing
    assert shown.undistort_reused
    pending = load_scene(tmp_path / "p", workspace=tmp_path / "elsewhere", write=False)
    assert pending.undistort_pending and not (tmp_path / "elsewhere").exists()
    by_name = {v["name"]: v for v in rep["views"]}
    for w, p in zip(written.views, pending.views):
        assert w.name == p.name and w.image_camera.size == p.image_camera.size
        assert w.image_camera.size == cv2_size(w.path)  # the written image has the camera's size
        assert np.allclose(w.image_camera.K, p.image_camera.K, atol=1e-9)
        assert (w.camera.width, w.camera.height) == (p.camera.width, p.camera.height)
        assert np.allclose(w.camera.K, p.camera.K, atol=1e-9)
        assert np.array_equal(w.point3D_ids, p.point3D_ids)
        assert np.abs(w.keypoints_uv - p.keypoints_uv).max() < 1e-6
        cam = by_name[w.name]["camera"]
        assert (cam["width"], cam["height"]) == w.camera.size and np.allclose(cam["params"], w.camera.params)
        assert by_name[w.name]["path"] == str(w.path)  # where depth/reconstruct put the undistorted image
        assert p.path == tmp_path / "elsewhere" / "undistorted" / "images" / w.name


def cv2_size(path: Path) -> tuple[int, int]:
    import cv2

    img = cv2.imread(str(path))
    return (img.shape[1], img.shape[0])


def _bad_projects(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    """name -> (project folder, a word its error line must contain)."""
    cases = {"missing": (tmp_path / "nowhere", "not found")}
    (tmp_path / "nomodel" / "images").mkdir(parents=True)
    cases["no model"] = (tmp_path / "nomodel", "no COLMAP model")
    ring_project(tmp_path / "nopoints", n_views=3, min_track=99)
    cases["zero points"] = (tmp_path / "nopoints", "no 3D points")
    ring_project(tmp_path / "gone", n_views=4)
    os.remove(tmp_path / "gone" / "images" / "view_03.png")
    cases["image missing"] = (tmp_path / "gone", "view_03.png")
    ring_project(tmp_path / "corrupt", n_views=4)
    (tmp_path / "corrupt" / "images" / "view_02.png").write_bytes(b"\x89PNG garbage")
    cases["unreadable image"] = (tmp_path / "corrupt", "view_02.png")
    ring_project(tmp_path / "fisheye", n_views=3, camera=CameraSpec("FISHEYE", 320, 240, [150.0, 150.0, 160.0, 120.0]))
    cases["fisheye"] = (tmp_path / "fisheye", "FISHEYE")
    ring_project(tmp_path / "equirect", n_views=3, camera=CameraSpec("EQUIRECTANGULAR", 320, 240, [320.0, 240.0]))
    cases["equirectangular"] = (tmp_path / "equirect", "EQUIRECTANGULAR")
    return cases


def test_bad_input_one_line_errors_cli_runner(tmp_path):
    for name, (proj, word) in _bad_projects(tmp_path).items():
        res = runner.invoke(app, ["info", str(proj), "--output", str(tmp_path / "ws")])
        line = one_error_line(res)
        assert word in line, (name, line)
        assert res.exception is None or isinstance(res.exception, SystemExit), name


def test_bad_input_one_line_errors_console_script(tmp_path):
    """The installed entry point (main(): standalone_mode=False) exits 2 with one line on stderr."""
    cases = _bad_projects(tmp_path)
    for name in ("missing", "unreadable image"):
        proj, word = cases[name]
        code = "import sys; from fastmvs_cli.cli import main; sys.argv = ['fastmvs', 'info', sys.argv[1]]; main()"
        r = subprocess.run([sys.executable, "-c", code, str(proj)], capture_output=True, text=True, timeout=120)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert r.returncode == 2, (name, r.returncode, r.stderr)
        assert len(lines) == 1 and word in lines[0] and "Traceback" not in r.stderr, r.stderr


@need(DTU)
def test_info_dtu(tmp_path):
    out = tmp_path / "dtu.json"
    res = runner.invoke(app, ["info", str(DTU), "--json", str(out)], env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    rep = json.loads(out.read_text())
    assert len(rep["views"]) == 49 and rep["views"][0]["name"] == "000000.jpg" and rep["views"][0]["image_id"] == 2
    assert rep["views"][0]["camera"]["width"] == 1280 and rep["views"][0]["camera"]["height"] == 960
    v10 = next(v for v in rep["views"] if v["name"] == "000010.jpg")
    assert {s["name"] for s in v10["sources"]} == {"000012.jpg", "000009.jpg", "000000.jpg", "000013.jpg"}
    assert all(350 < v["depth_min"] < v["depth_max"] < 1100 for v in rep["views"])
    tails = {v["name"]: v["depth_tails"] for v in rep["views"] if v["depth_tails"] != {"left_out": [0, 0], "kept": [0, 0]}}
    assert tails["000037.jpg"] == {"left_out": [0, 22], "kept": [0, 0]}, tails  # its far background points
    assert len(tails) == 11 and all(t["kept"] == [0, 0] for t in tails.values())
    assert "(22 far left out)" in res.output
    assert not (DTU / "fastmvs").exists()  # info on a pinhole project writes nothing
