"""Options of the synthetic data engine: one frozen dataclass, one documented field each."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SyntheticConfig:
    """Options of the synthetic data engine (``fastmvs_cli.synthetic.make_scene(**options)``)."""

    fov_deg: float | None = None
    """Horizontal field of view in degrees; None: the kind's default (object 30 like DTU, facade 55, room 65)."""
    distance: float | None = None
    """Object scenes: mean camera distance to the object centre (scene units before ``scale``); None: 5.0."""
    view_step_deg: float = 10.0
    """Object scenes: azimuth step between neighbouring views on a ring (DTU's rows are about 10 degrees)."""
    hemisphere: bool = False
    """Object scenes: spread the views over a hemisphere (random azimuth and elevation) instead of rings."""
    num_objects: int | None = None
    """Object scenes: number of objects on the table; None: random, 1 to 3."""
    scale: float = 1.0
    """Multiply every length (poses, depths, points, mesh) by this; e.g. 100 for mm-like scenes."""
    texture_size: int | None = None
    """Side in texels (a power of two) of each texture tile; None: from the image width (512 at 640, 256 at 320)."""
    texture_richness: float | None = None
    """Contrast of textures, 1 rich .. 0 flat; None: random per material (uniform in 0.3 .. 1)."""
    untextured_fraction: float = 0.1
    """Share of materials that are flat colours (white or grey): untextured surfaces."""
    glossy_fraction: float = 0.0
    """Share of materials with a specular (Blinn-Phong) highlight that moves with the view."""
    specular: tuple[float, float] = (0.3, 0.8)
    """Range of the specular strength of glossy materials."""
    photos: str | None = None
    """Folder of photos to use as textures (jpg/png/...); see photo_fraction."""
    photo_fraction: float = 0.5
    """Share of the textured materials that use a random photo from ``photos`` (when given)."""
    ambient: float = 0.35
    """Ambient light (share of the albedo lit without the directional light)."""
    light_jitter_deg: float = 25.0
    """The directional light moves per view: random angle (degrees) around a light above and behind the camera."""
    light_strength: tuple[float, float] = (0.7, 1.0)
    """Range of the per-view directional light strength."""
    shadows: bool = True
    """Cast shadows from the directional light (one more ray per pixel)."""
    exposure_sigma: float = 0.0
    """Per-view exposure: gain = exp(N(0, sigma)); 0 = the same exposure in every view."""
    noise_sigma: float = 0.0
    """Sensor noise: std of Gaussian read noise in 8-bit levels (shot noise scales with it)."""
    blur_sigma: float = 0.0
    """Per-view Gaussian blur, sigma (pixels) drawn uniformly in 0 .. blur_sigma."""
    jpeg_quality: int | None = None
    """Write images as JPEG at this quality (artefacts); None: lossless PNG."""
    supersample: int = 1
    """Colour rays per pixel side (2 = 2x2 samples, anti-aliased edges); depth always from the centre ray."""
    points_per_view: int = 300
    """Sparse points sampled on the visible surface of each view (then tracked over all views)."""
    min_track: int = 2
    """Keep sparse points observed by at least this many images."""
    max_view_angle_deg: float = 80.0
    """An observation needs the viewing ray within this angle of the surface normal (SfM fails at grazing angles)."""
    keypoint_noise_px: float = 0.0
    """Std of Gaussian noise added to the stored keypoints (the 3D points stay exact)."""
    shuffle_ids: bool = False
    """Give images non-contiguous ids that are not in name order (as in dtu_scan65)."""
    camera_per_image: bool = False
    """One COLMAP camera per image (like DTU) instead of one shared camera."""
    dense_points: bool = True
    """Write gt/points.ply: the union of the unprojected GT depth maps, voxel-downsampled."""
    background: tuple[float, float, float] = (0.08, 0.08, 0.09)
    """Colour (linear RGB 0..1) of pixels where no surface is hit (depth 0)."""
    roll_deg: float = 0.0
    """Roll of every camera about its optical axis (degrees) on top of the small random one: 90 =
    the camera on its side, as in Middlebury's temple (epipolar lines of a ring then run vertically)."""
    half_turn_every: int = 0
    """Every k-th camera (views 0, k, 2k, ...; 0: none) rolled a further 180 degrees: a photo set
    with some pictures taken upside down, like templeSparseRing's last five."""
    table: bool = True
    """Object scenes: the objects stand on a textured table; False: they float in front of the
    background (a turntable shot on black cloth, like Middlebury's temple)."""
    relief: float = 0.0
    """Object scenes: amplitude (share of the radius) of fine geometric relief on blobs and columns:
    texture from shading alone, like carved white stone; 0: smooth surfaces."""
    colonnade_fraction: float = 0.0
    """Object scenes: chance that an object is a temple-like colonnade (stepped base, fluted columns,
    roof) instead of a blob, box, cylinder, ..."""
    backdrop: float = 0.0
    """Object scenes: a textured wall round the scene at this many times the camera distance from the
    centre, on a textured floor out to it: the far background of a hand-held capture (issue 16.2),
    whose views span far/near of about 4-8 at 4; 0: none (beyond the table is the background colour)."""
    elevation_deg: tuple[float, float] | None = None
    """Object scenes: range of the camera elevations (degrees above the horizon of the target);
    None: the view layout's own (rings 22-48, hemisphere 15-70). Low elevations (5-15) look past the
    object at the backdrop."""


__all__ = ["SyntheticConfig"]
