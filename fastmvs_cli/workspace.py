"""The output workspace: checked before any work, locked while a run writes, and tidied of the
temporary files a killed run left.

- :func:`prepare`: the workspace must be (or become) a writable folder: a file in its place, a
  read-only parent, a read-only file system or a full disk is one WorkspaceError naming it.
- :func:`locked`: ``fcntl.flock`` on ``WORKSPACE/.lock`` (which holds the pid of its holder)
  for the whole run; a second run on the same workspace is refused, naming that pid. The kernel
  drops the lock when its process ends, killed or not, so a stale ``.lock`` file never blocks.
- :func:`clean_temporaries`: under the lock nobody else writes, so any temporary name of the
  atomic writer (``depth_io.atomic_path``: ``.<stem>.<8 random chars><suffix>``) or an unfinished
  temporary folder (``.undistorted-<8>``, ``.<name>.<8>``) in the workspace or its ``depth/`` is
  a killed run's leftover and is removed.
- :func:`os_error`: a one-line error for an OSError met while writing (ENOSPC: "disk full").
"""

from __future__ import annotations

import errno
import logging
import os
import re
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from fastmvs_cli.errors import FastMVSError, ProjectError

log = logging.getLogger("fastmvs")

LOCK_NAME = ".lock"
#: Temporary names of depth_io.atomic_path (tempfile.mkstemp: 8 chars of [a-z0-9_]) and mkdtemp.
_TMP_FILE = re.compile(r"^\..+\.[a-z0-9_]{8}(\.[A-Za-z0-9]+)?$")
_TMP_DIR = re.compile(r"^\.(undistorted-|.+\.)[a-z0-9_]{8}$")
#: Workspace sub-folders whose files are written atomically.
_WRITTEN = ("", "depth", "adapt")
#: errno values of a failed write that are the user's to fix (full disk, read-only, permissions).
WRITE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM)
_held: set[str] = set()  # workspaces this process holds (a nested lock of the same run is a no-op)


class WorkspaceError(FastMVSError):
    """The output workspace cannot be used (a file, read-only, full, or in use by another run)."""


def os_error(exc: OSError, path: Path | str | None = None) -> WorkspaceError:
    """One line for an OSError met writing ``path`` (or exc.filename): what happened and the fix."""
    where = path if path is not None else (exc.filename or "the workspace")
    code = exc.errno
    if code in (errno.ENOSPC, errno.EDQUOT):
        try:
            free = shutil.disk_usage(Path(where).parent if not Path(where).is_dir() else where).free
            left = f", {free / 2**20:.1f} MiB left"
        except OSError:
            left = ""
        return WorkspaceError(f"{where}: disk full{left}; free some space or pass --output DIR on another disk")
    if code == errno.EROFS:
        return WorkspaceError(f"{where}: read-only file system; pass --output DIR on a writable disk")
    if code in (errno.EACCES, errno.EPERM):
        return WorkspaceError(f"{where}: permission denied; pass --output DIR in a folder you can write")
    if code == errno.ENOTDIR or code == errno.EEXIST:
        return WorkspaceError(f"{where}: a file stands where a folder is needed; pass --output DIR (a folder)")
    return WorkspaceError(f"{where}: cannot write ({exc.strerror or type(exc).__name__}); pass another --output DIR")


def prepare(workspace: Path) -> Path:
    """Make sure ``workspace`` is a folder this process can write (created if missing); writes and
    removes a probe file, so a read-only mount or a full disk is found before any work."""
    ws = Path(workspace)
    if ws.exists() and not ws.is_dir():
        raise WorkspaceError(f"--output {ws}: is a file, not a folder; pass a folder (or move the file away)")
    p = ws.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    if not p.is_dir():
        raise WorkspaceError(f"--output {ws}: {p} is a file, so no folder can be made there; pass another --output DIR")
    try:
        check_writable(ws)
    except FastMVSError as exc:
        raise WorkspaceError(str(exc)) from None
    probe = ws / f".probe-{os.getpid()}"
    try:
        ws.mkdir(parents=True, exist_ok=True)
        with open(probe, "wb") as f:
            f.write(b"\0" * 4096)
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:
        raise os_error(exc, ws) from None
    finally:
        try:
            probe.unlink()
        except OSError:
            pass
    return ws


def _holder(path: Path) -> str:
    try:
        pid = path.read_text().strip()
    except OSError:
        pid = ""
    return f"pid {pid}" if pid.isdigit() else "unknown pid"


@contextmanager
def locked(workspace: Path) -> Iterator[Path]:
    """Hold ``WORKSPACE/.lock`` (flock, exclusive, non-blocking) for a run; WorkspaceError naming
    the holder's pid when another process holds it. Re-entrant within one process."""
    ws = Path(workspace)
    key = str(ws.resolve())
    if key in _held:
        yield ws
        return
    try:
        import fcntl
    except ImportError:  # pragma: no cover (not POSIX: no lock)
        yield ws
        return
    path = ws / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise os_error(exc, path) from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise WorkspaceError(f"{ws} is in use by another fastmvs run ({_holder(path)}); wait for it to finish "
                                 "or pass another --output DIR") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        _held.add(key)
        try:
            yield ws
        finally:
            _held.discard(key)
            os.ftruncate(fd, 0)
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def clean_temporaries(workspace: Path) -> int:
    """Remove the temporary files and folders a killed run left in the workspace and its depth/
    (call it holding the lock). -> how many were removed."""
    ws = Path(workspace)
    n = 0
    for sub in _WRITTEN:
        folder = ws / sub if sub else ws
        if not folder.is_dir():
            continue
        for p in folder.iterdir():
            try:
                if p.is_dir() and not p.is_symlink() and _TMP_DIR.match(p.name):
                    shutil.rmtree(p)
                elif p.is_file() and _TMP_FILE.match(p.name):
                    p.unlink()
                else:
                    continue
            except OSError as exc:
                log.warning("could not remove the temporary %s (%s)", p, exc.strerror)
                continue
            n += 1
    if n:
        log.info("removed %d temporary files of an earlier, interrupted run in %s", n, ws)
    return n


@contextmanager
def session(workspace: Path) -> Iterator[Path]:
    """A writing run on ``workspace``: prepared, locked, and tidied of a killed run's temporaries.
    A workspace this run created is removed again when the run fails before writing anything."""
    created = not Path(workspace).exists()
    ws = prepare(workspace)
    try:
        with locked(ws):
            clean_temporaries(ws)
            yield ws
    except BaseException:
        if created:
            _remove_if_empty(ws)
        raise


def _remove_if_empty(ws: Path) -> None:
    try:
        if {p.name for p in ws.iterdir()} <= {LOCK_NAME, "logs"} and not any((ws / "logs").glob("*")):
            (ws / LOCK_NAME).unlink(missing_ok=True)
            if (ws / "logs").is_dir():
                (ws / "logs").rmdir()
            ws.rmdir()
    except OSError:
        pass


def check_writable(folder: Path) -> None:
    """ProjectError unless ``folder`` can be created/written: its nearest existing ancestor must be
    a folder with write permission bits (honoured even when running as root, so read-only data
    folders stay untouched)."""
    p = Path(folder).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    mode = p.stat().st_mode
    if not p.is_dir() or not (mode & 0o222) or not os.access(p, os.W_OK):
        raise ProjectError(f"{p} is read-only, so the workspace {folder} cannot be written there; pass --output DIR")


SETTINGS_NAME = "settings.json"
#: The sections of ``WORKSPACE/settings.json``, the one record of how a workspace's results were
#: made: ``inputs`` (the project and image folder, absolute), then the resolved config dataclass of
#: each stage as a dict (config.to_dict): scene (SceneConfig), views (ViewConfig), network
#: (NetworkConfig), fuse (FuseConfig), reconstruct (ReconstructConfig), adapt (AdaptConfig; null
#: without --adapt). reconstruct writes it with
#: its results; fuse, export and eval read it (:func:`recorded_scene_config`) so that the options
#: the depth maps were made with need not be repeated.
SETTINGS_SECTIONS = ("inputs", "scene", "views", "network", "fuse", "reconstruct", "adapt")


def settings_record(project: Path, images: Path | None, *configs) -> dict:
    """The settings.json record of a run: ``inputs`` from ``project`` and ``images``, then one
    section per config (None: null), in the order of SETTINGS_SECTIONS[1:]."""
    from fastmvs_cli.config import to_dict

    inputs = {"project": str(Path(project).absolute()), "images": images and str(Path(images).absolute())}
    return {"inputs": inputs, **{n: None if c is None else to_dict(c) for n, c in zip(SETTINGS_SECTIONS[1:], configs)}}


def recorded_settings(workspace: Path) -> dict:
    """The settings a finished run wrote beside its results (``WORKSPACE/settings.json``, sections
    SETTINGS_SECTIONS), or {} when there is none or it cannot be read. The scene section, which
    later runs read back as their defaults, must name SceneConfig fields only (ConfigError naming
    the file otherwise); the others are a record."""
    import json

    from fastmvs_cli.config import SceneConfig, from_dict

    path = Path(workspace) / SETTINGS_NAME
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(data, dict):
        return {}
    if "scene" in data:
        from_dict(SceneConfig, data["scene"], str(path))
    return data


def recorded_scene_config(workspace: Path, max_size: int | None = None, upscale: bool | None = None,
                          pad: str | None = None):
    """SceneConfig for reading a workspace's depth maps: each option given (not None), else the
    value the workspace's settings.json records, else the default."""
    from fastmvs_cli.config import SceneConfig, replace_some

    rec = recorded_settings(workspace).get("scene", {})
    given = {"max_size": max_size, "upscale": upscale, "pad": pad}
    return replace_some(SceneConfig(), **{k: v if v is not None else rec.get(k) for k, v in given.items()})


def recorded_project(workspace: Path) -> tuple[Path, Path | None] | None:
    """(project, images) the workspace's results were made from, as settings.json records them;
    None when it records none or the project is no longer there."""
    inputs = recorded_settings(workspace).get("inputs") or {}
    project = inputs.get("project")
    if not isinstance(project, str) or not Path(project).exists():
        return None
    images = inputs.get("images")
    return Path(project), Path(images) if isinstance(images, str) else None
