"""Bad inputs (issue 17): the installed `fastmvs` console script, run as a subprocess over tiny
projects built here, must fail with exit code 2 and one line that names the file or option and
the fix: no traceback, nothing half-written, finished results unchanged. Usage errors give
click's usage message. The table of these cases is in docs/measurements.md ("Bad inputs").
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from colmap_builder import CameraSpec, ring_project
from shared_data import any_weights

REPO = Path(__file__).resolve().parents[1]
FASTMVS = Path(sys.executable).parent / "fastmvs"
#: Small and fast: 128 x 96 images (network 128 x 64), 16 planes, 2 sources.
SMALL = ["--max-size", "128", "--num-depth", "16", "--num-src", "2", "--device", "cpu"]
CAMERA = CameraSpec(width=128, height=96, params=[120.0, 120.0, 64.0, 48.0])
NAMES = [f"v{k}.jpg" for k in range(6)]


def fastmvs(*args, timeout: int = 120) -> subprocess.CompletedProcess:
    """Run the installed console script with this checkout's package first on the path."""
    if not FASTMVS.is_file():
        pytest.skip(f"{FASTMVS}: the fastmvs console script is not installed beside this Python")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
               COLUMNS="200")
    return subprocess.run([str(FASTMVS), *map(str, args)], capture_output=True, text=True, timeout=timeout, env=env)


def refused(res: subprocess.CompletedProcess, *words: str) -> str:
    """Assert a user error: exit code 2, no traceback, exactly one 'error:' line holding ``words``."""
    assert res.returncode == 2, (res.returncode, res.stdout[-2000:], res.stderr[-2000:])
    assert "Traceback" not in res.stderr and "Traceback" not in res.stdout, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, res.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (name -> bytes), the lock file left out."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != ".lock"}


def project(root: Path, n_views: int = 6, **kw) -> Path:
    ring_project(root, n_views=n_views, n_points=300, camera=CAMERA, names=NAMES[:n_views], **kw)
    return root


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> tuple[Path, Path]:
    """(project, workspace) after one complete `fastmvs reconstruct` (about 4 s)."""
    proj = project(tmp_path_factory.mktemp("bad_inputs") / "proj")
    ws = proj / "fastmvs"
    res = fastmvs("reconstruct", proj, *SMALL, "--views", "1", "--weights", any_weights())
    assert res.returncode == 0, res.stderr
    assert (ws / "fused.ply").is_file() and (ws / "settings.json").is_file()
    return proj, ws


@pytest.fixture
def fresh(tmp_path) -> Path:
    return project(tmp_path / "proj")


# --- 1. usage errors ---------------------------------------------------------------------------


@pytest.mark.parametrize("args, message", [
    (["reconstruct", "--bogus"], "Error: No such option: --bogus"),
    (["reconstruct", "--views", "abc"], "Error: Invalid value for '--views'"),
    (["nosuch"], "Error: No such command 'nosuch'"),
    (["depth"], "Error: Missing option '--view'"),
])
def test_usage_errors_give_clicks_message_and_exit_2(args, message):
    res = fastmvs(*args)
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr
    assert message in res.stderr and "Usage: fastmvs" in res.stderr, res.stderr


def test_no_arguments_prints_the_help_and_exits_2():
    res = fastmvs()
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    assert "reconstruct" in res.stdout and "Usage" in res.stdout


# --- 2. damaged or rotated images ------------------------------------------------------------------


def _exif_orientation(path: Path, orientation: int) -> None:
    """Add an EXIF APP1 segment with this Orientation to a JPEG (pixels unchanged)."""
    data = path.read_bytes()
    tiff = b"MM\x00*" + struct.pack(">IH", 8, 1) + struct.pack(">HHIHH", 0x0112, 3, 1, orientation, 0) + b"\0" * 4
    body = b"Exif\x00\x00" + tiff
    path.write_bytes(data[:2] + b"\xff\xe1" + struct.pack(">H", len(body) + 2) + body + data[2:])


@pytest.mark.parametrize("damage, words", [
    ("truncated jpeg", ["v4.jpg", "truncated JPEG", "FFD9", "copy the image again"]),
    ("turned pixels", ["v4.jpg", "96x128", "128x96", "use the images the model was made from"]),
    ("not an image", ["v4.jpg", "not an image", "copy the image again"]),
])
def test_a_bad_image_is_refused_before_the_first_view(fresh, damage, words):
    img = fresh / "images" / "v4.jpg"               # the last view's image, named before any view is computed
    if damage == "truncated jpeg":
        img.write_bytes(img.read_bytes()[:-200])
    elif damage == "turned pixels":
        cv2.imwrite(str(img), cv2.rotate(cv2.imread(str(img)), cv2.ROTATE_90_CLOCKWISE))
    else:
        img.write_bytes(b"not a jpeg at all")
    refused(fastmvs("reconstruct", fresh, *SMALL, "--weights", any_weights()), *words)
    if damage == "truncated jpeg":                  # depth of another view checks every image too
        refused(fastmvs("depth", fresh, "--view", "v0.jpg", *SMALL, "--weights", any_weights()), *words)
    assert not (fresh / "fastmvs").exists(), "the failed runs left a workspace"


def test_a_truncated_png_is_refused(tmp_path):
    proj = tmp_path / "proj"
    ring_project(proj, n_views=3, n_points=300, camera=CAMERA)         # view_00.png ...
    img = proj / "images" / "view_02.png"
    img.write_bytes(img.read_bytes()[:-100])
    refused(fastmvs("reconstruct", proj, *SMALL, "--weights", any_weights()), "view_02.png", "truncated PNG")


def test_exif_orientation_is_ignored_as_in_colmap(finished, tmp_path):
    """Orientation=3 (OpenCV would turn it by 180 degrees) and 6 (width and height swapped): the
    depth map is the one of the same pixels without the tag."""
    proj, ws = finished
    tagged = tmp_path / "proj"
    shutil.copytree(proj, tagged, ignore=shutil.ignore_patterns("fastmvs"))
    _exif_orientation(tagged / "images" / "v0.jpg", 3)
    _exif_orientation(tagged / "images" / "v1.jpg", 6)
    args = ["--view", "v0.jpg", "--sources", "v1.jpg,v5.jpg", *SMALL, "--weights", any_weights()]
    res = fastmvs("depth", tagged, *args)
    assert res.returncode == 0, res.stderr
    plain = fastmvs("depth", proj, *args, "--output", tmp_path / "plain")
    assert plain.returncode == 0, plain.stderr
    from fastmvs_cli.depth_io import read_pfm

    a, b = read_pfm(tagged / "fastmvs" / "depth" / "v0.pfm"), read_pfm(tmp_path / "plain" / "depth" / "v0.pfm")
    assert np.allclose(a, b, rtol=1e-5, atol=1e-6)


# --- 3. options and the output folder, before any work ----------------------------------------------


@pytest.mark.parametrize("option, words", [
    (["--eta", "-0.5"], ["--eta must be > 0"]),
    (["--num-depth", "20"], ["--num-depth 20", "multiple of 8"]),
    (["--precision", "fp8"], ["--precision 'fp8'", "use one of"]),
    (["--max-size", "32"], ["--max-size 32", "at least 64"]),
    (["--weights", "missing.pth"], ["missing.pth", "check --weights"]),
])
def test_a_bad_option_is_refused_before_any_work(finished, option, words):
    proj, ws = finished
    before = snapshot(ws)
    refused(fastmvs("reconstruct", proj, *SMALL, "--weights", any_weights(), *option), *words)
    assert snapshot(ws) == before


def test_an_output_that_cannot_be_a_workspace(fresh, tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("not a folder")
    refused(fastmvs("reconstruct", fresh, *SMALL, "-o", a_file), str(a_file), "is a file, not a folder")
    locked_dir = tmp_path / "read_only"
    locked_dir.mkdir()
    locked_dir.chmod(0o555)
    try:
        refused(fastmvs("reconstruct", fresh, *SMALL, "-o", locked_dir / "ws"), "read-only", "--output DIR")
        assert not (locked_dir / "ws").exists()
    finally:
        locked_dir.chmod(0o755)
    assert a_file.read_text() == "not a folder"


def test_disk_full_says_disk_full(fresh, tmp_path):
    """A 64 KiB tmpfs as the workspace (needs root and mount): the run stops with 'disk full'."""
    mnt = tmp_path / "small_disk"
    mnt.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)],
                                           capture_output=True).returncode:
        pytest.skip("cannot mount a small tmpfs here (needs root); test_os_errors_become_one_line covers the mapping")
    try:
        refused(fastmvs("reconstruct", fresh, *SMALL, "--views", "1", "--weights", any_weights(), "-o", mnt / "ws"),
                "disk full", "--output DIR")
        left = [p.name for p in (mnt / "ws").rglob(".*") if p.name != ".lock"]
        assert not left, f"temporary files left: {left}"
    finally:
        subprocess.run(["umount", str(mnt)], check=True)


def test_os_errors_become_one_line(tmp_path, monkeypatch):
    """In-process: an ENOSPC/EROFS while writing is a WorkspaceError naming the file, and the
    atomic writer leaves no temporary behind."""
    from fastmvs_cli import depth_io
    from fastmvs_cli.workspace import WorkspaceError

    target = tmp_path / "x.json"

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(depth_io.os, "replace", full)
    with pytest.raises(WorkspaceError, match=r"x\.json: disk full.*--output DIR"):
        with depth_io.atomic_file(target) as tmp:
            tmp.write_text("{}")
    assert list(tmp_path.iterdir()) == []
    from fastmvs_cli.workspace import os_error

    assert "read-only file system" in str(os_error(OSError(errno.EROFS, "Read-only file system"), target))


# --- 4. two runs on one workspace ----------------------------------------------------------------------


def test_a_second_run_on_a_locked_workspace_is_refused(finished):
    proj, ws = finished
    before = snapshot(ws)
    with open(ws / ".lock", "a+") as f:             # this test process plays the first run
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        f.truncate(0)
        f.write(f"{os.getpid()}\n")
        f.flush()
        refused(fastmvs("reconstruct", proj, *SMALL, "--views", "1", "--weights", any_weights()),
                str(ws), "in use by another fastmvs run", f"pid {os.getpid()}")
        fcntl.flock(f, fcntl.LOCK_UN)
    assert snapshot(ws) == before


# --- 5. settings.json, temporaries, pickled code, one image -------------------------------------------


def test_a_killed_runs_temporaries_are_removed_by_the_next_run(finished):
    from fastmvs_cli import depth_io

    proj, ws = finished
    ply = (ws / "fused.ply").read_bytes()
    leftovers = [depth_io.atomic_path(ws / "depth" / "v0.pfm"), depth_io.atomic_path(ws / "depth" / "v1_cam.txt"),
                 depth_io.atomic_path(ws / "fused.ply"), ws / ".undistorted-abcd1234"]
    leftovers[-1].mkdir()
    res = fastmvs("reconstruct", proj, *SMALL, "--views", "1", "--weights", any_weights())
    assert res.returncode == 0, res.stderr
    assert "6 views already done" in res.stdout.replace("\n", " ") or "already done" in res.stdout
    assert not any(p.exists() for p in leftovers), [p.name for p in leftovers if p.exists()]
    assert (ws / "fused.ply").read_bytes() == ply


def test_settings_json_is_written_with_the_results(finished, tmp_path, monkeypatch):
    """In-process (the failure is injected): a run that fails after the depth stage leaves the
    settings.json that describes the fused.ply beside it."""
    from fastmvs_cli import fusion
    from fastmvs_cli.config import FuseConfig, NetworkConfig, SceneConfig, ViewConfig
    from fastmvs_cli.errors import FastMVSError
    from fastmvs_cli.reconstruct import run_reconstruct

    proj, ws = finished
    copy = tmp_path / "ws"
    shutil.copytree(ws, copy)
    before = json.loads((copy / "settings.json").read_text())

    def broken(*a, **k):
        raise fusion.FusionError("fusion failed (injected)")

    monkeypatch.setattr(fusion, "run_fuse", broken)
    with pytest.raises(FastMVSError, match="injected"):
        run_reconstruct(proj, workspace=copy, scene_config=SceneConfig(max_size=128),
                        view_config=ViewConfig(num_depth=24, num_src=2),
                        network=NetworkConfig(device="cpu", weights=str(any_weights())), fuse_config=FuseConfig(views=1))
    assert json.loads((copy / "settings.json").read_text()) == before
    assert before["views"]["num_depth"] == 16


def test_settings_json_with_an_unknown_scene_field_is_refused_and_old_ones_still_read(finished, tmp_path):
    """fuse reads its scene defaults back from settings.json: a field SceneConfig does not have is
    named with the file; a file from an older version (a network field since retired) still reads."""
    proj, ws = finished
    copy = tmp_path / "ws"
    shutil.copytree(ws, copy)
    data = json.loads((copy / "settings.json").read_text())
    (copy / "settings.json").write_text(json.dumps({**data, "scene": {**data["scene"], "max_sise": 64}}))
    refused(fastmvs("fuse", proj, "--output", copy), str(copy / "settings.json"), "max_sise", "max_size")
    (copy / "settings.json").write_text(json.dumps({**data, "network": {**data["network"], "half": False}}))
    res = fastmvs("fuse", proj, "--output", copy)
    assert res.returncode == 0, res.stderr


class _Payload:
    def __reduce__(self):
        return (os.system, ("echo ran",))


def test_weights_with_pickled_code_are_refused_as_such(finished, tmp_path):
    import torch

    proj, ws = finished
    evil = tmp_path / "evil.pth"
    torch.save({"model": {"w": torch.zeros(1)}, "extra": _Payload()}, evil)
    line = refused(fastmvs("reconstruct", proj, *SMALL, "--weights", evil), str(evil), "refused", "pickled code",
                   "system")
    assert "download it again" not in line


def test_a_one_image_project_is_told_mvs_needs_two_views(tmp_path):
    proj = tmp_path / "proj"
    ring_project(proj, n_views=1, n_points=300, camera=CAMERA, names=["only.jpg"], min_track=1)
    refused(fastmvs("reconstruct", proj, *SMALL, "--weights", any_weights()), "only one registered image", "only.jpg",
            "at least two")
    refused(fastmvs("depth", proj, "--view", "only.jpg", *SMALL, "--weights", any_weights()), "at least two")
    assert not (proj / "fastmvs").exists()


@pytest.mark.slow
def test_fusion_settings_that_cannot_give_a_cloud_are_refused_before_the_depth_stage(tmp_path):
    """Issue 15: the paper's rule counts --views absolutely, so --eta with more --views than any view
    has sources keeps nothing; that is said before any depth map is made, with the fix. The default
    rule counts the neighbours that see each point, so a 2-image project gives a cloud."""
    proj = project(tmp_path / "two", n_views=2)
    res = fastmvs("reconstruct", proj, *SMALL, "--eta", "0.12", "--views", "3", "--weights", any_weights())
    line = refused(res, "--views 3", "lower --views")
    assert not (proj / "fastmvs" / "depth").exists() or not any((proj / "fastmvs" / "depth").glob("*.pfm")), line
    res = fastmvs("reconstruct", project(tmp_path / "six"), *SMALL[:-4], "--num-src", "1", "--eta", "0.12",
                  "--views", "2", "--device", "cpu", "--weights", any_weights())
    refused(res, "--views 2", "--num-src")
    res = fastmvs("reconstruct", proj, *SMALL, "--weights", any_weights())
    assert res.returncode == 0, res.stderr[-2000:]
    assert (proj / "fastmvs" / "fused.ply").is_file()


def test_fuse_reads_what_the_depth_run_used(finished, tmp_path):
    """Issue 17.6: `fastmvs fuse` after a reconstruct at --max-size 128 needs neither --max-size nor
    --num-src: the image size comes from WORKSPACE/settings.json and each view's neighbours from its
    made_with.json, so the cloud is the one reconstruct fused. A size that disagrees is refused."""
    proj = tmp_path / "proj"
    shutil.copytree(finished[0], proj)
    ws = proj / "fastmvs"
    before = json.loads((ws / "reconstruct.json").read_text())["points"]
    res = fastmvs("fuse", proj, "--views", "1", "--device", "cpu")
    assert res.returncode == 0, res.stderr[-2000:]
    assert json.loads((ws / "fused.json").read_text())["points"] == before
    refused(fastmvs("fuse", proj, "--views", "1", "--device", "cpu", "--max-size", "96"), "--max-size")


# --- 6. damaged COLMAP models, poses and points (issue 17, rest of the corpus) --------------------------


def _as_text(proj: Path) -> Path:
    """Rewrite the project's model as a text model; returns the model folder."""
    import pycolmap

    model = proj / "sparse" / "0"
    rec = pycolmap.Reconstruction(str(model))
    for f in model.iterdir():
        f.unlink()
    rec.write_text(str(model))
    return model


def _data_lines(path: Path) -> list[int]:
    return [k for k, ln in enumerate(path.read_text().splitlines()) if ln.strip() and not ln.startswith("#")]


@pytest.mark.parametrize("name, words", [
    ("cameras.bin", ["cameras.bin", "truncated", "parameters of camera 1"]),
    ("images.bin", ["images.bin", "truncated", "2D points of v2.jpg"]),
    ("points3D.bin", ["points3D.bin", "truncated", "track of point"]),
])
def test_a_truncated_binary_model_file_is_named(fresh, name, words):
    f = fresh / "sparse" / "0" / name
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    refused(fastmvs("reconstruct", fresh, *SMALL, "--weights", any_weights()), *words, "export the model again")
    assert not (fresh / "fastmvs").exists()


@pytest.mark.parametrize("name, line, words", [
    ("cameras.txt", 0, ["cameras.txt: line 4 is broken", "CAMERA_ID MODEL WIDTH HEIGHT"]),
    ("images.txt", 2, ["images.txt: line 7 is broken", "IMAGE_ID QW"]),
    ("points3D.txt", 2, ["points3D.txt: line 6 is broken", "POINT3D_ID X Y Z"]),
])
def test_a_broken_line_of_a_text_model_is_named(fresh, name, line, words):
    f = _as_text(fresh) / name
    lines = f.read_text().splitlines()
    k = _data_lines(f)[line]
    lines[k] = lines[k][:12]
    f.write_text("\n".join(lines) + "\n")
    refused(fastmvs("reconstruct", fresh, *SMALL, "--weights", any_weights()), *words, "export the model again")
    assert not (fresh / "fastmvs").exists()


def test_a_zero_byte_image_is_refused(fresh):
    (fresh / "images" / "v3.jpg").write_bytes(b"")
    refused(fastmvs("reconstruct", fresh, *SMALL, "--weights", any_weights()), "v3.jpg", "empty file (0 bytes)",
            "copy the image again")
    assert not (fresh / "fastmvs").exists()


def test_a_nan_pose_is_refused(fresh, tmp_path):
    """COLMAP 3 layout (images.txt holds the poses; no frames file): the file and line are named.
    COLMAP 4 layout (frames.bin holds them, pycolmap ignores images.bin's): the image is named."""
    model = _as_text(fresh)
    for f in ("frames.txt", "rigs.txt"):
        (model / f).unlink(missing_ok=True)
    f = model / "images.txt"
    lines = f.read_text().splitlines()
    k = _data_lines(f)[0]
    w = lines[k].split()
    w[5] = "nan"                                    # TX of the first image
    lines[k] = " ".join(w)
    f.write_text("\n".join(lines) + "\n")
    refused(fastmvs("reconstruct", fresh, *SMALL, "--weights", any_weights()), "images.txt line", w[9],
            "non-finite pose", "register it again")
    proj = project(tmp_path / "bin")
    frames = proj / "sparse" / "0" / "frames.bin"
    data = bytearray(frames.read_bytes())
    at = data.index(struct.pack("<3d", 0.0, 0.0, 4.0))  # v0's translation (identity rotation, 4 from the centre)
    struct.pack_into("<d", data, at, float("nan"))
    frames.write_bytes(bytes(data))
    refused(fastmvs("reconstruct", proj, *SMALL, "--weights", any_weights()), "v0.jpg", "non-finite pose")
    assert not (proj / "fastmvs").exists() and not (fresh / "fastmvs").exists()


def test_sparse_points_all_behind_the_cameras_are_refused(fresh):
    """Every camera turned by 180 degrees about its y axis (a mirrored/inverted export): the sparse
    points are all at depth < 0, which COLMAP's triangulation never gives."""
    import pycolmap

    model = _as_text(fresh)
    f = model / "frames.txt"
    lines = f.read_text().splitlines()
    flip = np.diag([-1.0, 1.0, -1.0])
    for k in _data_lines(f):
        w = lines[k].split()
        qw, qx, qy, qz, tx, ty, tz = map(float, w[2:9])
        R = pycolmap.Rotation3d(np.array([qx, qy, qz, qw])).matrix()
        q = pycolmap.Rotation3d(flip @ R).quat            # x y z w
        w[2:9] = [repr(float(v)) for v in [q[3], q[0], q[1], q[2], *(flip @ np.array([tx, ty, tz]))]]
        lines[k] = " ".join(w)
    f.write_text("\n".join(lines) + "\n")
    refused(fastmvs("reconstruct", fresh, *SMALL, "--weights", any_weights()), "every view's sparse points",
            "behind the camera", "export the model again")
    assert not (fresh / "fastmvs").exists()


# --- 7. a damaged file in a finished workspace ------------------------------------------------------


@pytest.mark.parametrize("damage", ["pfm", "cam"])
def test_a_corrupt_depth_file_is_named_by_fuse_and_redone_by_reconstruct(finished, tmp_path, damage):
    proj = tmp_path / "proj"
    shutil.copytree(finished[0], proj)
    ws = proj / "fastmvs"
    good = snapshot(ws)
    if damage == "pfm":
        bad = ws / "depth" / "v2.pfm"
        bad.write_bytes(bad.read_bytes()[:100])
        words = ["v2.pfm", "truncated PFM file", "rerun `fastmvs reconstruct`"]
    else:
        bad = ws / "depth" / "v3_cam.txt"
        bad.write_text("extrinsic\n1 0 0\n")
        words = ["v3_cam.txt", "corrupt camera file", "rerun `fastmvs reconstruct`"]
    before = snapshot(ws)
    refused(fastmvs("fuse", proj, "--views", "1", "--device", "cpu"), *words)
    assert snapshot(ws) == before, "fuse wrote something"
    res = fastmvs("reconstruct", proj, *SMALL, "--views", "1", "--weights", any_weights())
    assert res.returncode == 0, res.stderr[-2000:]
    assert "Traceback" not in res.stderr and "ERROR" not in res.stderr, res.stderr   # OpenCV's own log stays out
    after = snapshot(ws)
    assert after[f"depth/{bad.name}"] == good[f"depth/{bad.name}"]   # redone (deterministic on the CPU)
    stem = bad.name.split(".")[0].split("_cam")[0]
    kept = [k for k in good if k.startswith("depth/") and not k.startswith(f"depth/{stem}.") and stem + "_" not in k]
    assert all(after[k] == good[k] for k in kept), "other views were touched"


# --- 8. a very large image: the depth stage's memory is estimated first ----------------------------------


def test_depth_memory_estimate_grows_with_size_planes_and_sources():
    from fastmvs_cli.depth import depth_memory_bytes

    base = depth_memory_bytes(1280, 960, 96, 4)
    assert 600 * 2**20 < base < 1200 * 2**20          # measured on the CPU: about 760 MiB over the process
    assert depth_memory_bytes(640, 480, 96, 4) * 4 == pytest.approx(base, rel=1e-6)
    assert depth_memory_bytes(1280, 960, 48, 4) < base and depth_memory_bytes(1280, 960, 96, 2) < base


@pytest.mark.slow
def test_a_very_large_image_lowers_max_size_to_fit_the_memory(tmp_path, monkeypatch):
    """8000x6000 flat JPEGs with their camera: at --max-size 1280 (1280x960) the estimate exceeds a
    $FASTMVS_MEMORY_LIMIT_MB of 150 MiB, so the run warns naming --max-size and uses a size that fits;
    settings.json records it (so `fastmvs fuse` uses it too)."""
    proj = tmp_path / "big"
    big = CameraSpec(width=8000, height=6000, params=[7500.0, 7500.0, 4000.0, 3000.0])
    ring_project(proj, n_views=4, n_points=300, camera=big, names=NAMES[:4], write_images=False)
    (proj / "images").mkdir()
    flat = proj / "images" / NAMES[0]
    cv2.imwrite(str(flat), np.full((6000, 8000, 3), 128, np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 50])
    for name in NAMES[1:4]:
        shutil.copyfile(flat, proj / "images" / name)
    monkeypatch.setenv("FASTMVS_MEMORY_LIMIT_MB", "150")     # the subprocess inherits it
    res = fastmvs("reconstruct", proj, "--max-size", "1280", "--num-depth", "16", "--num-src", "2", "--views", "1",
                  "--device", "cpu", "--weights", any_weights(), timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    warning = [ln for ln in res.stderr.splitlines() if "--max-size 1280" in ln]
    assert warning and "lowered to --max-size" in warning[0] and "$FASTMVS_MEMORY_LIMIT_MB is 150 MiB" in warning[0]
    used = json.loads((proj / "fastmvs" / "settings.json").read_text())["scene"]["max_size"]
    from fastmvs_cli.depth import depth_memory_bytes
    from fastmvs_cli.depth_io import read_pfm

    assert 64 <= used < 1280
    assert depth_memory_bytes(used, used * 3 // 4, 16, 2) <= 0.8 * 150 * 2**20
    assert read_pfm(proj / "fastmvs" / "depth" / "v0.pfm").shape == (used * 3 // 8, used // 2)


def test_not_even_the_smallest_size_fits_is_refused(fresh, monkeypatch):
    monkeypatch.setenv("FASTMVS_MEMORY_LIMIT_MB", "0.01")
    res = fastmvs("reconstruct", fresh, *SMALL, "--weights", any_weights())
    refused(res, "--max-size 128", "not even --max-size 64 fits", "lower --num-depth")
    assert not (fresh / "fastmvs" / "depth").exists() or not any((fresh / "fastmvs" / "depth").iterdir())
