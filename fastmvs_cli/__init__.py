"""fastmvs: Fast-MVSNet multi-view stereo for COLMAP projects.

Conventions (stated once, used everywhere; see docs/conventions.md):
- poses are world-to-camera (``cam_from_world``, 4x4): x_cam = R @ x_world + t;
- camera axes x right, y down, z forward; depth is z along the optical axis (not ray length);
- the centre of pixel (row i, col j) is at (u, v) = (j + 0.5, i + 0.5), as in COLMAP;
- units are those of the COLMAP model (millimetres for DTU, metres for most SfM scenes).
"""

__version__ = "0.1.0"
