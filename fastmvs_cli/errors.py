"""Typed user-facing errors. The CLI prints their message on one line and exits non-zero."""


class FastMVSError(Exception):
    """A problem with the user's input: the message names the file and the fix."""

    exit_code = 2


class ProjectError(FastMVSError):
    """The COLMAP project (folder, model, images) cannot be used as given."""


class ViewError(FastMVSError):
    """A view, its sources or its depth range cannot be used."""


class WeightsError(FastMVSError):
    """A weights file is missing, corrupt or for another architecture."""


class DepthFileError(FastMVSError):
    """A depth map, confidence map or camera file is missing or corrupt."""


class FusionError(FastMVSError):
    """Fusion cannot run with the given inputs or settings."""


class ConfigError(FastMVSError):
    """Settings that name no field of their config (a typo, or a file from another program)."""


class AdaptError(FastMVSError):
    """A scene-adaptation (--adapt) setting cannot be used."""
