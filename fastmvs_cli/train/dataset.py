"""Training samples for Fast-MVSNet: a reference view, its sources, a depth range, GT depth.

One sample (a dict of tensors; the default ``collate`` stacks them into a batch):

- ``images``         [V, 3, H, W] float32, BGR 0..255, reference first (V = num_views)
- ``K``              [V, 3, 3] float32, intrinsics at the input resolution (H, W)
- ``cam_from_world`` [V, 4, 4] float32, world -> camera
- ``depth_values``   [D] float32, hypotheses ``d_k = depth_min + k * interval``
- ``depth_interval`` [] float32
- ``depth_gt``       [1, H, W] float32 z-depth of the reference view at the input resolution
  (nearest neighbour of the ground truth at each input pixel centre; 0 = unknown). The loss resizes
  it (nearest) to each output's size.

Two sources of scenes, both read into :class:`ViewSet` (cameras at the images' own resolution):

- synthetic scenes from :func:`fastmvs_cli.synthetic.make_scene` (a COLMAP project with
  ``gt/depth/<stem>.pfm``), on disk or generated on first use (:class:`SyntheticScenes`);
- the MVSNet DTU training layout (:func:`load_dtu_training`): ``Cameras/pair.txt``,
  ``Cameras/train/<8-digit id>_cam.txt`` (or ``Cameras/``), ``Rectified/scan<N>_train/
  rect_<id+1:03d>_<light>_r5000.png``, ``Depths/scan<N>_train/depth_map_<id:04d>.pfm``.

Samples are addressed by a *stream index* k = 0, 1, 2, ...: epoch ``k // N`` visits the N
(scene, reference) items in a seeded permutation, and every random choice of sample k (sources,
depth range, crop, photometric changes) comes from ``numpy.random.default_rng([seed, k])``.
So the data of step s depends only on (seed, s): a resumed run sees exactly the same samples.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from fastmvs_cli import depth_io
from fastmvs_cli.config import ViewConfig
from fastmvs_cli.errors import ProjectError
from fastmvs_cli.images import imread
from fastmvs_cli.geometry import camera_centre, crop_intrinsics, scale_intrinsics, turn_cameras, turn_image
from fastmvs_cli.train.config import TrainConfig
from fastmvs_cli.views import mvsnet_score

log = logging.getLogger("fastmvs")


class TrainDataError(ProjectError):
    """A training data set (synthetic scene folder, DTU layout) cannot be used as given."""


# --------------------------------------------------------------------------------------------
# Scenes


@dataclass
class ViewSet:
    """One scene's views as training data (cameras at the images' own resolution).

    ``image_paths[v]`` is a path, or a format string with ``{light}`` (DTU lights).
    ``depth_paths[v]``: the view's GT depth map (``depth_scale`` times the image size).
    ``ranked_sources[v]``: other view indices, best first. ``fixed_range[v]``: (depth_min, interval)
    to use as is (DTU cameras), or None to derive the range from the GT depth.
    """

    name: str
    image_paths: list[str]
    image_size: tuple[int, int]  # (W, H)
    K: np.ndarray  # [V, 3, 3] float64
    cam_from_world: np.ndarray  # [V, 4, 4] float64
    depth_paths: list[Path]
    depth_scale: float = 1.0
    ranked_sources: list[list[int]] = field(default_factory=list)
    fixed_range: list[tuple[float, float] | None] = field(default_factory=list)
    mask_paths: list[Path | None] = field(default_factory=list)
    self_supervised: bool = False
    """No ground truth (a user's COLMAP project, train.selfsup): samples get the photometric loss,
    their depth range is ``fixed_range`` and their images are not photometrically augmented."""
    references: list[int] | None = None
    """Views that are samples' references (None: every view); the others serve only as sources."""
    quarters: list[int] | None = None
    """Quarter turns (0-3) of each view's samples, as the depth stage turns that reference
    (views.ViewPlan.quarters), instead of TrainConfig.rotate_fraction's random ones; None: random."""

    @property
    def num_views(self) -> int:
        return len(self.image_paths)


def rank_sources_from_depth(K: np.ndarray, cam_from_world: np.ndarray, depths: Sequence[np.ndarray],
                            samples: int = 600, seed: int = 0,
                            config: ViewConfig = ViewConfig()) -> list[list[int]]:
    """Rank source views per reference view by the MVSNet score over dense GT points.

    K: [V, 3, 3], cam_from_world: [V, 4, 4] (at the depth maps' resolution), depths: V maps [h, w].
    Each reference's GT surface is sampled (``samples`` pixels); a point counts for view j when it
    projects inside j with a depth that agrees with j's own GT (not occluded) within 1 %.
    Returns, per view, the other views best first (views seeing none of the points last).
    """
    V = len(depths)
    rng = np.random.default_rng(seed)
    centres = camera_centre(cam_from_world)  # [V, 3]
    scores = np.zeros((V, V))
    for r in range(V):
        d = depths[r]
        ii, jj = np.nonzero(d > 0)
        if len(ii) == 0:
            continue
        pick = rng.choice(len(ii), size=min(samples, len(ii)), replace=False)
        ii, jj = ii[pick], jj[pick]
        z = d[ii, jj].astype(np.float64)
        uv1 = np.stack([jj + 0.5, ii + 0.5, np.ones_like(z)])  # [3, N]
        xyz_cam = (np.linalg.inv(K[r]) @ uv1) * z
        R, t = cam_from_world[r, :3, :3], cam_from_world[r, :3, 3:]
        xyz = R.T @ (xyz_cam - t)  # world [3, N]
        for j in range(V):
            if j == r:
                continue
            pj = cam_from_world[j, :3, :3] @ xyz + cam_from_world[j, :3, 3:]
            zj = pj[2]
            ok = zj > 1e-9
            uv = (K[j] @ pj)[:2] / np.where(ok, zj, 1.0)
            hj, wj = depths[j].shape
            u, v = np.floor(uv[0]).astype(int), np.floor(uv[1]).astype(int)
            ok &= (u >= 0) & (u < wj) & (v >= 0) & (v < hj)
            dj = np.zeros_like(zj)
            dj[ok] = depths[j][v[ok], u[ok]]
            ok &= np.abs(dj - zj) <= 0.01 * zj
            if not ok.any():
                continue
            a = xyz[:, ok] - centres[r][:, None]
            b = xyz[:, ok] - centres[j][:, None]
            cos = (a * b).sum(0) / (np.linalg.norm(a, axis=0) * np.linalg.norm(b, axis=0) + 1e-12)
            ang = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
            scores[r, j] = mvsnet_score(ang, config).sum()
    return [[int(j) for j in np.argsort(-scores[r], kind="stable") if j != r] for r in range(V)]


def _colmap_views(project: Path) -> tuple[list[str], tuple[int, int], np.ndarray, np.ndarray]:
    """Registered images of a COLMAP model (sorted by name): names, (W, H), K [V,3,3], cam_from_world [V,4,4]."""
    import pycolmap

    model = None
    for cand in (project / "sparse" / "0", project / "sparse", project):
        if (cand / "cameras.bin").is_file() or (cand / "cameras.txt").is_file():
            model = cand
            break
    if model is None:
        raise TrainDataError(f"{project}: no COLMAP model in sparse/0 or sparse/; is this a synthetic scene folder?")
    rec = pycolmap.Reconstruction(str(model))
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    if not images:
        raise TrainDataError(f"{model}: the model has no registered images")
    names, Ks, poses, sizes = [], [], [], set()
    for im in images:
        cam = im.camera
        if cam.model_name not in ("PINHOLE", "SIMPLE_PINHOLE"):
            raise TrainDataError(f"{model}: camera {cam.camera_id} is {cam.model_name}; training needs pinhole cameras")
        cfw = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        T = np.eye(4)
        T[:3, :4] = cfw.matrix()
        names.append(im.name)
        Ks.append(np.asarray(cam.calibration_matrix(), dtype=np.float64))
        poses.append(T)
        sizes.add((int(cam.width), int(cam.height)))
    if len(sizes) != 1:
        raise TrainDataError(f"{model}: images of different sizes {sorted(sizes)}; training needs one size per scene")
    return names, sizes.pop(), np.stack(Ks), np.stack(poses)


def load_synthetic_scene(path: Path, config: ViewConfig = ViewConfig()) -> ViewSet:
    """A synthetic scene folder (COLMAP project + gt/depth/<stem>.pfm) as a :class:`ViewSet`."""
    path = Path(path)
    names, size, K, T = _colmap_views(path)
    depth_paths = [path / "gt" / "depth" / f"{depth_io.stem_of(n)}.pfm" for n in names]
    missing = [p for p in depth_paths if not p.is_file()]
    if missing:
        raise TrainDataError(f"{missing[0]}: ground-truth depth missing; regenerate the scene with fastmvs_cli.synthetic.make_scene")
    depths = [depth_io.read_pfm(p) for p in depth_paths]
    scale = depths[0].shape[1] / size[0]
    Kd = scale_intrinsics(K, scale)
    ranked = rank_sources_from_depth(Kd, T, depths, config=config)
    return ViewSet(name=path.name, image_paths=[str(path / "images" / n) for n in names], image_size=size,
                   K=K, cam_from_world=T, depth_paths=depth_paths, depth_scale=scale, ranked_sources=ranked,
                   fixed_range=[None] * len(names), mask_paths=[None] * len(names))


# --------------------------------------------------------------------------------------------
# MVSNet DTU training layout


def read_pair_txt(path: Path) -> list[list[int]]:
    """MVSNet ``pair.txt``: per view (in file order of ids 0..V-1) its source ids, best first."""
    try:
        words = Path(path).read_text().split()
        n = int(words[0])
        pos, out = 1, {}
        for _ in range(n):
            ref = int(words[pos])
            m = int(words[pos + 1])
            srcs = [int(words[pos + 2 + 2 * i]) for i in range(m)]
            out[ref] = srcs
            pos += 2 + 2 * m
    except (ValueError, IndexError, OSError) as exc:
        raise TrainDataError(f"{path}: not a valid MVSNet pair.txt ({exc})") from None
    return [out[i] for i in sorted(out)]


def _intrinsics_level(K: np.ndarray, image_w: int) -> float:
    """Which fraction r of the image size the camera file's K is for (MVSNet train cams: 1/4)."""
    ratio = 2 * K[0, 2] / image_w
    levels = np.array([1.0, 0.5, 0.25, 0.125])
    r = float(levels[np.argmin(np.abs(np.log(ratio / levels)))])
    if abs(np.log(ratio / r)) > 0.3:
        raise TrainDataError(f"camera principal point cx={K[0, 2]:.1f} does not fit images {image_w} px wide "
                             "at full, 1/2, 1/4 or 1/8 size; use the cameras that belong to Rectified/")
    return r


def load_dtu_training(root: Path, config: TrainConfig = TrainConfig()) -> list[ViewSet]:
    """Scans of an MVSNet-format DTU training folder, one :class:`ViewSet` per scan.

    Lights are folded into ``image_paths`` as a ``{light}`` placeholder. Scans in
    ``config.dtu_exclude_scans`` are skipped (scan65 is this project's real test scene).
    Depth ranges come from the camera files: (depth_min, interval * ``dtu_interval_scale``).
    """
    root = Path(root)
    cams_dir = root / "Cameras" / "train" if (root / "Cameras" / "train").is_dir() else root / "Cameras"
    pair_path = root / "Cameras" / "pair.txt"
    if not pair_path.is_file():
        pair_path = cams_dir / "pair.txt"
    if not pair_path.is_file() or not (root / "Rectified").is_dir():
        raise TrainDataError(f"{root}: not an MVSNet DTU training folder (needs Cameras/pair.txt, Cameras/train/, "
                             "Rectified/, Depths/)")
    pairs = read_pair_txt(pair_path)
    V = len(pairs)
    cams = []
    for vid in range(V):
        p = cams_dir / f"{vid:08d}_cam.txt"
        cams.append(depth_io.read_cam_txt(p))
    scans = []
    for d in sorted((root / "Rectified").iterdir()):
        m = re.fullmatch(r"scan(\d+)(_train)?", d.name)
        if not m or not d.is_dir():
            continue
        scan = int(m.group(1))
        if scan in config.dtu_exclude_scans:
            log.info("DTU: skipping %s (excluded: a test scene)", d.name)
            continue
        depth_dir = root / "Depths" / d.name
        if not depth_dir.is_dir():
            depth_dir = root / "Depths" / f"scan{scan}"
        if not depth_dir.is_dir():
            raise TrainDataError(f"{root / 'Depths' / d.name}: depth folder missing for {d.name}")
        scans.append((d, depth_dir))
    if not scans:
        raise TrainDataError(f"{root / 'Rectified'}: no scan<N>_train folders left to train on")
    first = next(iter(sorted(scans[0][0].glob("rect_*.png"))), None)
    if first is None:
        raise TrainDataError(f"{scans[0][0]}: no rect_*.png images")
    img = imread(first, cv2.IMREAD_UNCHANGED)
    H, W = img.shape[:2]
    level = _intrinsics_level(cams[0].K, W)
    K = np.stack([scale_intrinsics(c.K, 1.0 / level) for c in cams])
    T = np.stack([c.cam_from_world for c in cams])
    depth0 = depth_io.read_pfm(scans[0][1] / "depth_map_0000.pfm")
    depth_scale = depth0.shape[1] / W
    fixed = [(c.depth_min, c.depth_interval * config.dtu_interval_scale) for c in cams]
    out = []
    for rect_dir, depth_dir in scans:
        out.append(ViewSet(
            name=rect_dir.name,
            image_paths=[str(rect_dir / f"rect_{vid + 1:03d}_{{light}}_r5000.png") for vid in range(V)],
            image_size=(W, H), K=K, cam_from_world=T,
            depth_paths=[depth_dir / f"depth_map_{vid:04d}.pfm" for vid in range(V)],
            depth_scale=depth_scale, ranked_sources=[list(p) for p in pairs], fixed_range=list(fixed),
            mask_paths=[depth_dir / f"depth_visual_{vid:04d}.png" for vid in range(V)],
        ))
    return out


# --------------------------------------------------------------------------------------------
# Synthetic scenes on disk or generated on first use


def synthetic_scene_dirs(root: Path) -> list[Path]:
    """Scene folders under ``root`` (each with sparse/ and gt/depth/), sorted by name."""
    root = Path(root)
    if not root.is_dir():
        raise TrainDataError(f"{root}: synthetic scene folder missing; generate scenes with --generate")
    dirs = [d for d in sorted(root.iterdir()) if (d / "gt" / "depth").is_dir() and (d / "sparse").is_dir()
            and not d.name.endswith(".partial")]  # .partial: still being rendered
    if not dirs:
        raise TrainDataError(f"{root}: no synthetic scenes (folders with sparse/ and gt/depth/) inside")
    return dirs


class SyntheticScenes:
    """Synthetic scenes by seed in ``root/scene_<seed>``: read from disk, generated when missing.

    ``maker(out_dir, seed)`` writes one scene (e.g. ``make_scene`` with fixed options); it runs the
    first time a seed is needed, so scenes are generated on the fly and cached for later epochs.
    """

    def __init__(self, root: Path, seeds: Sequence[int], num_views: int,
                 maker: Callable[[Path, int], object] | None = None, view_config: ViewConfig = ViewConfig()):
        self.root = Path(root)
        self.seeds = list(seeds)
        self.num_views = num_views
        self.maker = maker
        self.view_config = view_config
        self._cache: dict[int, ViewSet] = {}

    def path(self, seed: int) -> Path:
        return self.root / f"scene_{seed:06d}"

    def get(self, seed: int) -> ViewSet:
        if seed not in self._cache:
            p = self.path(seed)
            if not (p / "gt" / "depth").is_dir():
                if self.maker is None:
                    raise TrainDataError(f"{p}: scene missing and no generator given")
                from fastmvs_cli.train.variety import render_once

                render_once(p, lambda tmp: self.maker(tmp, seed))
            vs = load_synthetic_scene(p, self.view_config)
            if vs.num_views != self.num_views:
                raise TrainDataError(f"{p}: has {vs.num_views} views, expected {self.num_views}")
            self._cache[seed] = vs
        return self._cache[seed]


# --------------------------------------------------------------------------------------------
# Samples


def crop_size(config: TrainConfig, quarters: int = 0) -> tuple[int, int]:
    """(W, H) of the crop taken before a sample is turned: (height, width) for an odd ``quarters``."""
    return (config.height, config.width) if quarters % 2 else (config.width, config.height)


def crop_scale(image_size: tuple[int, int], crop: tuple[int, int]) -> float:
    """Smallest resize factor of a (W, H) image that covers a (W, H) crop (before --scale-jitter)."""
    return max(crop[0] / image_size[0], crop[1] / image_size[1])


def gt_at_input(depth: np.ndarray, depth_scale: float, sx: float, sy: float, x0: int, y0: int,
                out_h: int, out_w: int) -> np.ndarray:
    """GT depth at the input pixel centres (nearest). depth: [h, w] at depth_scale x the native image.

    Input pixel (i, j) has its centre at ((j + 0.5 + x0) / sx, (i + 0.5 + y0) / sy) in native
    pixels (resize by (sx, sy), then crop x0, y0), i.e. that times depth_scale in the GT map.
    -> [out_h, out_w] float32 (0 outside the map).
    """
    h, w = depth.shape
    u = ((np.arange(out_w) + 0.5 + x0) / sx) * depth_scale
    v = ((np.arange(out_h) + 0.5 + y0) / sy) * depth_scale
    ju, iv = np.floor(u).astype(int), np.floor(v).astype(int)
    okc, okr = (ju >= 0) & (ju < w), (iv >= 0) & (iv < h)
    out = depth[np.clip(iv, 0, h - 1)][:, np.clip(ju, 0, w - 1)].astype(np.float32)
    out[~okr, :] = 0
    out[:, ~okc] = 0
    return out


def photometric(img: np.ndarray, rng: np.random.Generator, jitter: float, noise_sigma: float) -> np.ndarray:
    """Per-view exposure/gamma change and sensor noise. img: [H, W, 3] uint8 -> float32 0..255."""
    x = img.astype(np.float32) / 255.0
    if jitter > 0:
        gamma = float(np.exp(rng.uniform(-jitter / 2, jitter / 2)))
        gain = float(np.exp(rng.uniform(-jitter, jitter)))
        x = np.power(x, gamma) * gain
    x = x * 255.0
    if noise_sigma > 0:
        s = rng.uniform(0, noise_sigma)
        x = x + rng.normal(0.0, s, size=x.shape).astype(np.float32)
    return np.clip(x, 0, 255).astype(np.float32)


class MVSTrainDataset(Dataset):
    """Training samples over scenes: item k of the stream (see module docstring) -> sample dict.

    ``scenes``: :class:`ViewSet` list (synthetic and/or DTU scans); ``lazy``: more synthetic scenes
    by seed (:class:`SyntheticScenes`, each seed gives ``num_views`` items, generated on first use).
    ``lights``: DTU light indices (one per sample). ``augment=False``: best sources, centre crop,
    mean depth-range margins, no photometric changes (validation).
    """

    def __init__(self, scenes: Sequence[ViewSet] = (), config: TrainConfig = TrainConfig(),
                 lazy: SyntheticScenes | None = None, lights: Sequence[int] | None = None,
                 augment: bool = True):
        self.config = config
        self.scenes = list(scenes)
        self.lazy = lazy
        self.lights = list(lights) if lights is not None else [0]
        self.augment = augment
        # items (si, ref, light): si < len(scenes) indexes ``scenes``, beyond it the lazy seeds
        self.items: list[tuple[int, int, int]] = []
        for si, vs in enumerate(self.scenes):
            lights = self.lights if "{light}" in vs.image_paths[0] else [0]
            for r in (vs.references if vs.references is not None else range(vs.num_views)):
                for li in lights:
                    self.items.append((si, r, li))
        if lazy is not None:
            for i in range(len(lazy.seeds)):
                for r in range(lazy.num_views):
                    self.items.append((len(self.scenes) + i, r, 0))
        if not self.items:
            raise TrainDataError("no training samples: the data sources are empty")
        if config.width % 64 or config.height % 64:
            raise TrainDataError(f"training size {config.width}x{config.height}: both sides must be multiples of 64")
        if config.num_depth % 8:
            raise TrainDataError(f"--num-depth {config.num_depth}: must be a multiple of 8")
        if augment:
            self._warn_upsampling()

    def _warn_upsampling(self) -> None:
        """Warn when the training size makes crops larger than the scenes' images: such samples are
        upsampled, i.e. blurrier than any real input at that size (a 640x512 run on 640x512 renders
        with quarter turns needs 512x640 crops: 1.25x; --scale-jitter zooms further)."""
        cfg = self.config
        turned = cfg.rotate_fraction > 0
        scales = [(crop_scale(size, crop_size(cfg, q)), size) for size in {vs.image_size for vs in self.scenes}
                  for q in ((0, 1) if turned else (0,))]
        worst, (W, H) = max(scales, default=(0.0, (0, 0)))
        if worst > 1.0:
            log.warning("training size %dx%d%s: samples of the %dx%d scene images are upsampled %.2fx "
                        "(up to %.2fx with --scale-jitter %g), blurrier than real inputs; use a smaller --size "
                        "or scenes rendered larger", cfg.width, cfg.height,
                        " with quarter turns" if turned else "", W, H, worst, worst * (1 + cfg.scale_jitter),
                        cfg.scale_jitter)

    def __len__(self) -> int:
        return len(self.items)

    # stream addressing -------------------------------------------------------------------------
    def item_of(self, k: int) -> tuple[int, int, int]:
        """The (scene, ref, light) of stream index k (epoch k // N, seeded permutation)."""
        n = len(self.items)
        epoch, pos = divmod(int(k), n)
        perm = np.random.default_rng([self.config.seed, 7919, epoch]).permutation(n)
        return self.items[perm[pos]]

    def scene(self, si: int) -> ViewSet:
        if si < len(self.scenes):
            return self.scenes[si]
        return self.lazy.get(self.lazy.seeds[si - len(self.scenes)])

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        cfg = self.config
        rng = np.random.default_rng([cfg.seed, int(k)])
        si, ref, light = self.item_of(k)
        for attempt in range(20):
            sample = self.make_sample(self.scene(si), ref, light, rng)
            if sample is not None:
                return sample
            si, ref, light = self.items[int(rng.integers(len(self.items)))]  # too little valid GT: another view
        raise TrainDataError(f"stream item {k}: 20 samples in a row had less than {cfg.min_valid_fraction:.0%} valid ground truth")

    def make_sample(self, vs: ViewSet, ref: int, light: int, rng: np.random.Generator) -> dict[str, torch.Tensor] | None:
        """One sample of reference ``ref`` in ``vs`` (None when its valid GT is too small)."""
        cfg = self.config
        nsrc = cfg.num_views - 1
        ranked = vs.ranked_sources[ref]
        if len(ranked) < nsrc:
            raise TrainDataError(f"{vs.name}: {vs.num_views} views, but {cfg.num_views} are needed per sample")
        pool = ranked[:max(nsrc, cfg.source_pool if self.augment else nsrc)]
        pick = sorted(rng.choice(len(pool), size=nsrc, replace=False).tolist()) if len(pool) > nsrc else list(range(nsrc))
        views = [ref] + [pool[i] for i in pick]

        W, H = vs.image_size
        quarters = 0  # drawn only when on, so the sample streams of older runs stay the same
        if vs.quarters is not None:
            quarters = int(vs.quarters[ref]) % 4
        elif self.augment and cfg.rotate_fraction > 0 and rng.random() < cfg.rotate_fraction:
            quarters = int(rng.integers(1, 4))
        tw, th = crop_size(cfg, quarters)  # the crop, before the turn
        s = crop_scale((W, H), (tw, th))
        if self.augment and cfg.scale_jitter > 0:
            s *= float(rng.uniform(1.0, 1.0 + cfg.scale_jitter))
        nw, nh = max(tw, int(round(W * s))), max(th, int(round(H * s)))
        sx, sy = nw / W, nh / H
        if self.augment:
            x0, y0 = int(rng.integers(0, nw - tw + 1)), int(rng.integers(0, nh - th + 1))
        else:
            x0, y0 = (nw - tw) // 2, (nh - th) // 2

        if vs.self_supervised:
            gt = np.zeros((th, tw), np.float32)  # no ground truth: the loss is photometric (train.selfsup)
        else:
            depth = depth_io.read_pfm(vs.depth_paths[ref])
            depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
            mp = vs.mask_paths[ref] if vs.mask_paths else None
            if mp is not None and Path(mp).is_file():
                mask = imread(mp, cv2.IMREAD_GRAYSCALE)
                if mask is not None:
                    if mask.shape != depth.shape:
                        mask = cv2.resize(mask, (depth.shape[1], depth.shape[0]), interpolation=cv2.INTER_NEAREST)
                    depth = np.where(mask > 10, depth, 0).astype(np.float32)
            gt = gt_at_input(depth, vs.depth_scale, sx, sy, x0, y0, th, tw)

        D = cfg.num_depth
        fixed = vs.fixed_range[ref] if vs.fixed_range else None
        if fixed is not None:
            dmin, interval = fixed
        else:
            valid = gt[gt > 0]
            if valid.size < 16:
                return None
            lo, hi = np.percentile(valid, cfg.range_percentiles)
            a = rng.uniform(*cfg.range_low) if self.augment else float(np.mean(cfg.range_low))
            b = rng.uniform(*cfg.range_high) if self.augment else float(np.mean(cfg.range_high))
            dmin, dmax = lo * a, hi * b
            interval = (dmax - dmin) / (D - 1)
        inside = (gt > dmin + interval) & (gt <= dmin + (D - 2) * interval)
        if not vs.self_supervised and inside[2::4, 2::4].mean() < cfg.min_valid_fraction:
            return None

        imgs = []
        for v in views:
            p = vs.image_paths[v].format(light=light)
            img = imread(p, cv2.IMREAD_COLOR)  # EXIF Orientation ignored, as COLMAP does
            if img is None:
                raise TrainDataError(f"{p}: image missing or unreadable")
            if img.shape[1] != W or img.shape[0] != H:
                raise TrainDataError(f"{p}: image is {img.shape[1]}x{img.shape[0]}, the scene's cameras say {W}x{H}")
            if (nw, nh) != (W, H):
                img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_LINEAR)
            img = img[y0:y0 + th, x0:x0 + tw]
            if self.augment and not vs.self_supervised:  # the photometric loss needs the colours as taken
                img = photometric(img, rng, cfg.exposure_jitter, cfg.noise_sigma)
            imgs.append(np.ascontiguousarray(img.astype(np.float32).transpose(2, 0, 1)))
        K = crop_intrinsics(scale_intrinsics(vs.K[views], sx, sy), x0, y0)
        T = vs.cam_from_world[views]
        imgs = np.stack(imgs)  # [V, 3, th, tw]
        if quarters:  # turned clockwise: the cameras roll with the images
            K, T = turn_cameras(K, T, (tw, th), quarters)
            imgs, gt = turn_image(imgs, quarters), turn_image(gt, quarters)
        return {
            "images": torch.from_numpy(imgs),
            "K": torch.from_numpy(K.astype(np.float32)),
            "cam_from_world": torch.from_numpy(T.astype(np.float32)),
            "depth_values": torch.from_numpy((dmin + interval * np.arange(D)).astype(np.float32)),
            "depth_interval": torch.tensor(float(interval), dtype=torch.float32),
            "depth_gt": torch.from_numpy(gt)[None],
            "self_supervised": torch.tensor(vs.self_supervised),
        }


class StreamSampler(Sampler[int]):
    """Stream indices ``start, start + 1, ..., stop - 1`` (resuming = starting at the next index)."""

    def __init__(self, start: int, stop: int):
        self.start, self.stop = int(start), int(stop)

    def __iter__(self) -> Iterator[int]:
        return iter(range(self.start, self.stop))

    def __len__(self) -> int:
        return max(0, self.stop - self.start)
