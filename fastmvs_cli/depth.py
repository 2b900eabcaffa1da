"""Per-view inference: one reference view -> depth and confidence maps on disk.

Files in ``DIR/depth/`` (see :mod:`fastmvs_cli.depth_io`): ``<stem>.pfm`` (refined depth),
``<stem>.conf.pfm`` (confidence at the same resolution), ``<stem>_cam.txt`` (that map's camera:
world->camera extrinsic, K at the depth map's resolution, depth range), ``<stem>.png`` (preview:
coloured depth beside confidence), ``<stem>.made_with.json`` (weights, precision, sources, depth
range, its spacing when not linear: a rerun redoes a view whose file differs). ``--save-stages`` adds ``<stem>.coarse.pfm`` and
``<stem>.propagated.pfm``.

Sizes: the view's network image (``view.camera``, :mod:`fastmvs_cli.scene`: the resized image with
even sides) is turned upright, padded to the network input (a multiple of ``SceneConfig.multiple``,
``SceneConfig.pad`` 'edge' or 'reflect', :func:`fastmvs_cli.scene.input_padding`; K shifted by the
left/top padding), and every output map is cropped back to the network image at its own scale and
turned back. So the refined depth and the confidence are exactly half the network image,
``(ceil(W1 / 2), ceil(H1 / 2))`` for a resized image of W1 x H1 (every resized pixel has depth),
and their K is the network K scaled by 1/2 (pixel centres at +0.5 make this exact); the coarse and
propagated stages are ``ceil`` of 1/8 and 1/4 of it.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from fastmvs_cli import depth_io
from fastmvs_cli.errors import DepthFileError, FastMVSError, ViewError
from fastmvs_cli.devices import resolve_device  # noqa: F401  (re-exported for callers)
from fastmvs_cli.geometry import (crop_intrinsics, mirror_image, mirror_intrinsics, mirror_poses, scale_intrinsics,
                                  turn_cameras, turn_image)
from fastmvs_cli.json_io import json_ready, write_json
from fastmvs_cli.sizing import input_padding, pad_array

log = logging.getLogger("fastmvs")

#: Output stages saved with --save-stages: key in the network's outputs -> file suffix.
STAGE_FILES = {"coarse_depth": ".coarse.pfm", "propagated_depth": ".propagated.pfm"}


def depth_paths(out_dir: Path, view_name: str) -> dict[str, Path]:
    """Paths of one view's depth files in ``out_dir`` (the workspace's depth/ folder)."""
    stem = depth_io.stem_of(view_name)
    return {
        "depth": out_dir / f"{stem}.pfm",
        "conf": out_dir / f"{stem}.conf.pfm",
        "cam": out_dir / f"{stem}_cam.txt",
        "preview": out_dir / f"{stem}.png",
        "made_with": out_dir / f"{stem}.made_with.json",
    }


def made_with(plan, estimator, pad: str = "edge") -> dict:
    """Everything besides the images that decides a view's depth map: weights (and the base weights
    of adapted ones), precision, Gauss-Newton steps, network image size and padding
    (``SceneConfig.pad``), sources, turn and depth hypotheses. Written beside the maps
    (``<stem>.made_with.json``) so that a rerun redoes a view made with other settings instead of
    keeping it."""
    from fastmvs_cli.devices import precision_name

    r = plan.depth
    cam = plan.ref.camera
    return {"weights": estimator.weights_id, "precision": precision_name(estimator.precision),
            "size": [int(cam.width), int(cam.height)], "pad": pad, "sources": [v.name for v, _ in plan.sources],
            "quarters": int(plan.quarters), "source_quarters": plan.view_quarters[1:],
            "depth": [float(r.depth_min), float(r.depth_interval), int(r.num_depth), float(r.depth_max)],
            **_sampling_settings(r), **_gn_settings(estimator), **_adapted_settings(estimator),
            **_choice_settings(estimator, plan), **_spatial_settings(estimator)}


def _gn_settings(estimator) -> dict:
    """made_with entry of the Gauss-Newton steps: none for the paper's one step (what every map made
    before the setting existed had), so those maps are redone at another count and kept at one."""
    return {"gn_steps": int(estimator.run.gn_steps)} if estimator.run.gn_steps != 1 else {}


def _adapted_settings(estimator) -> dict:
    """made_with entry of scene-adapted weights (fastmvs_cli.adapt): the base weights' id beside
    ``weights`` (the adapted file's); none for plain weights, so other files stay valid."""
    return {"adapted_from": estimator.adapted_from} if estimator.adapted_from else {}


def _choice_settings(estimator, plan) -> dict:
    """made_with entry of a per-pixel choice with another estimator (fastmvs_cli.depth_choice):
    its weights and the window, and the candidates' network size where it is not the view's
    (candidate_size); none without one."""
    alt = estimator.alternative
    if alt is None:
        return {}

    def mirrored(e):  # absent for the base weights, as before
        return {"mirrored": True} if e.mirrored else {}

    # more candidates (the alternative's own alternative, ...) under "also"; none with one, as before
    also = [{"weights": e.weights_id, **mirrored(e)} for e in estimator.candidates[1:]]
    size = candidate_size(plan.ref.camera.size, estimator.choice_max_size)
    return {"choice": {"weights": alt.weights_id, **mirrored(alt), "window": int(estimator.choice_window),
                       "margin": float(estimator.choice_margin), **({"also": also} if also else {}),
                       **({"size": list(size)} if size else {})}}


def _spatial_settings(estimator) -> dict:
    """made_with entry of the spatial propagation (fastmvs_cli.spatial_propagation); none without
    one, so maps made without it stay valid for runs without it."""
    sp = estimator.spatial
    if not sp.sweeps:
        return {}
    return {"spatial_propagation": {"sweeps": [list(map(int, s)) for s in sp.sweeps], "window": int(sp.window),
                                    "margin": float(sp.margin)}}


def _sampling_settings(r) -> dict:
    """made_with entries of uneven or two-pass hypotheses (none for plain linear planes, so the
    files of earlier runs stay valid): the cam.txt interval does not tell inverse-depth planes."""
    out = {}
    if r.sampling != "linear":
        out["sampling"] = r.sampling
    if r.second_pass is not None:
        out["second_pass"] = list(r.second_pass)
    return out


def made_with_matches(out_dir: Path, view_name: str, settings: dict) -> bool:
    """True when this view's ``<stem>.made_with.json`` records exactly ``settings`` (made_with)."""
    try:
        return json.loads(depth_paths(out_dir, view_name)["made_with"].read_text()) == json_ready(settings)
    except (OSError, ValueError):
        return False


def outputs_valid(out_dir: Path, view_name: str, settings: dict | None = None) -> bool:
    """True when this view's depth, confidence and camera files exist and agree in size, and, when
    ``settings`` (made_with) is given, were made with exactly those settings."""
    p = depth_paths(out_dir, view_name)
    if not all(p[k].is_file() for k in ("depth", "conf", "cam")):
        return False
    if settings is not None and not made_with_matches(out_dir, view_name, settings):
        return False
    try:
        d = depth_io.read_pfm(p["depth"])
        c = depth_io.read_pfm(p["conf"])
        cam = depth_io.read_cam_txt(p["cam"])
    except DepthFileError:
        return False
    return d.shape == c.shape and cam.num_depth > 0 and np.isfinite(d).all()


def depth_camera(plan, depth_shape: tuple[int, int]) -> depth_io.DepthCamera:
    """Camera of the refined depth map: network K scaled to the depth map's size (exact with +0.5 centres)."""
    cam = plan.ref.camera
    h, w = depth_shape
    K = scale_intrinsics(cam.K, w / cam.width, h / cam.height)
    r = plan.depth
    return depth_io.DepthCamera(plan.ref.cam_from_world, K, r.depth_min, r.depth_interval, r.num_depth, r.depth_max)


def preview_image(depth: np.ndarray, conf: np.ndarray, dmin: float, dmax: float) -> np.ndarray:
    """Coloured depth beside confidence, BGR uint8 [h, 2w, 3]. depth, conf: [h, w]."""
    x = np.clip((depth - dmin) / max(dmax - dmin, 1e-12), 0, 1)
    dcol = cv2.applyColorMap((255 * (1 - x)).astype(np.uint8), cv2.COLORMAP_TURBO)
    dcol[~(depth > 0)] = 0
    ccol = cv2.applyColorMap((255 * np.clip(conf, 0, 1)).astype(np.uint8), cv2.COLORMAP_INFERNO)
    return np.concatenate([dcol, ccol], axis=1)


def preview_png(plan, depth: np.ndarray, conf: np.ndarray) -> bytes:
    """The ``<stem>.png`` preview of a view's depth [h, w] and confidence [h, w], PNG-encoded."""
    cam = depth_camera(plan, depth.shape)
    ok, buf = cv2.imencode(".png", preview_image(depth, conf, cam.depth_min, cam.depth_max))
    if not ok:
        raise RuntimeError(f"cannot encode the preview of view {plan.ref.name}")
    return buf.tobytes()


def write_view_outputs(out_dir: Path, plan, outputs: dict[str, np.ndarray], save_stages: bool = False,
                       settings: dict | None = None, preview: bytes | None = None) -> dict[str, Path]:
    """Write one view's files atomically (each file: temporary name, then rename). outputs: [h, w]
    float32 maps; settings: made_with, written as ``<stem>.made_with.json``; preview: the PNG of
    :func:`preview_png` when already encoded (by a Ray worker), else encoded here."""
    out_dir.mkdir(parents=True, exist_ok=True)
    p = depth_paths(out_dir, plan.ref.name)
    for k in ("cam", "made_with"):  # an earlier run's files must not vouch for half-replaced maps
        p[k].unlink(missing_ok=True)
    depth = outputs["refined_depth"]
    conf = outputs["confidence"]
    cam = depth_camera(plan, depth.shape)
    # The camera file goes last: outputs_valid() needs all three, so a kill mid-way leaves the view "not done".
    depth_io.write_pfm(p["depth"], depth)
    depth_io.write_pfm(p["conf"], conf)
    png = preview if preview is not None else preview_png(plan, depth, conf)
    with depth_io.atomic_file(p["preview"]) as tmp:
        tmp.write_bytes(png)
    if save_stages:
        stem = depth_io.stem_of(plan.ref.name)
        for key, suffix in STAGE_FILES.items():
            if key in outputs:
                p[key] = out_dir / f"{stem}{suffix}"
                depth_io.write_pfm(p[key], outputs[key])
    if settings is not None:
        write_json(p["made_with"], settings)
    depth_io.write_cam_txt(p["cam"], cam)
    return p


@dataclass
class DepthResult:
    """What one view's inference produced."""

    view: str
    paths: dict[str, Path]
    seconds: dict[str, float] = field(default_factory=dict)
    skipped: bool = False


def network_input(img: np.ndarray, K: np.ndarray, config) -> tuple[np.ndarray, np.ndarray, tuple[int, int, int, int]]:
    """A (turned) network image padded to the network input, a multiple of ``config.multiple``
    (``config.pad``: 'edge' or 'reflect'; :func:`fastmvs_cli.scene.input_padding`).

    img: [C, H, W], K: [3, 3] at H x W -> (img [C, Hp, Wp], K at Hp x Wp, (left, top, right, bottom)).
    """
    pads = input_padding((img.shape[-1], img.shape[-2]), config.multiple)
    mode = "edge" if config.pad == "crop" else config.pad
    return pad_array(img, *pads, mode), crop_intrinsics(K, -pads[0], -pads[1]), pads


def crop_output(a: np.ndarray, pads: tuple[int, int, int, int], input_size: tuple[int, int]) -> np.ndarray:
    """An output map [..., h, w] of the padded network input (size (Wp, Hp)) cropped back to the
    network image at the map's own scale f = Wp / w (2, 4, 8): rows top/f .. top/f + ceil(H/f),
    columns left/f .. left/f + ceil(W/f), where (W, H) is the network image (before padding)."""
    left, top, right, bottom = pads
    Wp, Hp = input_size
    h, w = a.shape[-2:]
    fx, fy = Wp // w, Hp // h
    if fx * w != Wp or fy * h != Hp or left % fx or top % fy:
        raise ValueError(f"output map {w}x{h} does not divide the network input {Wp}x{Hp} with padding {pads}")
    W, H = Wp - left - right, Hp - top - bottom
    x0, y0 = left // fx, top // fy
    return np.ascontiguousarray(a[..., y0:y0 + -(-H // fy), x0:x0 + -(-W // fx)])


def map_shape(size: tuple[int, int]) -> tuple[int, int]:
    """(h, w) of the refined depth and confidence maps of a network image of ``size`` (W, H): half
    of it, rounded up (:func:`crop_output` at scale 2; turns do not change it: infer_view turns the
    maps back)."""
    return -(-size[1] // 2), -(-size[0] // 2)


def image_tensor(scene, view, size: tuple[int, int] | None = None) -> tuple[torch.Tensor, np.ndarray]:
    """A view's network image as raw BGR floats [3, H, W] and its K [3, 3].

    ``size`` (W, H): views of another camera are resized to the reference's network size (K scaled
    with them) so that all views of one forward pass stack into one tensor.
    """
    img = scene.load_image(view)  # [H, W, 3] uint8 BGR
    K = view.camera.K
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        sx, sy = size[0] / img.shape[1], size[1] / img.shape[0]
        img = cv2.resize(img, tuple(size), interpolation=cv2.INTER_LINEAR)
        K = scale_intrinsics(K, sx, sy)
    return torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))).float(), np.asarray(K, np.float64)


class FeatureCache:
    """Per-image feature maps, computed once per run and reused by every reference view that
    uses that image (bounded to ``capacity`` images).

    Eviction: when the coming requests are known (``expect``, as reconstruct does), the image
    needed again furthest in the future goes first (Belady's rule, optimal for a known order);
    otherwise the least recently used one. Only valid with running BatchNorm statistics (bn_mode
    'eval'): with batch statistics the features of an image depend on the other images of its
    batch, so the cache is not used.
    """

    def __init__(self, estimator, scene, capacity: int = 12):
        self.estimator, self.scene, self.capacity = estimator, scene, capacity
        self._items: dict[tuple, tuple] = {}  # (image id, size, quarters, multiple, pad) -> item
        self._small: dict[tuple, tuple] = {}  # (image id, size, map shape) -> depth_choice.small_view
        self._future: list[int] = []      # image ids of the coming requests, in order
        self._pos = 0
        self.hits = self.misses = 0
        alt = getattr(estimator, "alternative", None)
        #: The same cache for the estimator's alternative (its own features), when it has one.
        self.alternative = FeatureCache(alt, scene, capacity) if alt is not None else None

    def expect(self, plans) -> None:
        """The plans that will be run, in order (their views are the coming requests)."""
        self._future = [v.image_id for p in plans for v in p.views]
        self._pos = 0
        if self.alternative is not None:
            self.alternative.expect(plans)

    def _compute(self, view, size: tuple[int, int], quarters: int = 0):
        img, K = image_tensor(self.scene, view, size)
        img = img.numpy()
        if quarters:
            K, _ = turn_cameras(K, view.cam_from_world, size, quarters)
            img = turn_image(img, quarters)
        img, K = mirrored_input(self.estimator, *network_input(img, K, self.scene.config)[:2])
        img = torch.from_numpy(img)[None].to(self.estimator.device)
        return img, self.estimator.extract_features(img[:, None]), K

    def _victim(self):
        """Key to drop: needed furthest ahead (or never again) per expect(), else the oldest."""
        if self._pos >= len(self._future):
            return next(iter(self._items))
        ahead = self._future[self._pos:]

        def next_use(key):
            try:
                return ahead.index(key[0])
            except ValueError:
                return len(ahead)
        return max(self._items, key=next_use)       # ties: the least recently used (dict order)

    @property
    def usable(self) -> bool:
        return self.estimator.caches_features

    def small_view(self, view, size: tuple[int, int], shape: tuple[int, int]):
        """depth_choice.small_view of a view, decoded once for every reference view that uses it
        while it is among the ``capacity`` most recent (the photometric steps after the network
        read each view's sources; the features above need no decoded image when cached)."""
        from fastmvs_cli.depth_choice import small_view

        key = (view.image_id, size, shape)
        item = self._small.pop(key, None)
        if item is None:
            item = small_view(self.scene, view, size, shape)
        self._small[key] = item  # most recent last
        while len(self._small) > self.capacity:
            self._small.pop(next(iter(self._small)))
        return item

    def get(self, view, size: tuple[int, int], quarters: int = 0):
        """(image [1, 3, Hp, Wp], FeatureSet of 1 view, K [3, 3]) for a view at network size ``size``,
        turned ``quarters`` times clockwise, then padded to the network input (:func:`network_input`)."""
        cfg = getattr(self.scene, "config", None)  # the padding decides the input, so the features
        key = (view.image_id, tuple(size), quarters % 4, cfg and (cfg.multiple, cfg.pad))
        if self._pos < len(self._future) and self._future[self._pos] == view.image_id:
            self._pos += 1
        if key in self._items:
            self.hits += 1
            item = self._items.pop(key)
        else:
            self.misses += 1
            item = self._compute(view, size, quarters)
        self._items[key] = item  # most recent last
        while len(self._items) > self.capacity:
            self._items.pop(self._victim())
        return item


def mirrored_input(estimator, img: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A network input (img [C, Hp, Wp], K [3, 3] at Hp x Wp) as ``estimator`` takes it: mirrored
    left to right for a mirrored one (DepthEstimator.mirrored, geometry.mirror_cameras), else as is."""
    if not getattr(estimator, "mirrored", False):  # test stand-ins may lack the field
        return img, K
    return mirror_image(img), mirror_intrinsics(K, img.shape[-1])


@torch.inference_mode()
def infer_view(estimator, scene, plan, cache: FeatureCache | None = None,
               size: tuple[int, int] | None = None) -> dict[str, np.ndarray]:
    """Run the network (a :class:`fastmvs_cli.estimator.DepthEstimator`) on one plan. -> maps [h, w]
    float32: refined_depth, confidence (both at half the view's network size, the padding cropped
    off), coarse_depth, propagated_depth (1/8, 1/4, rounded up); the seconds per stage are left in
    estimator.stage_times. size: (W, H) of the network images instead of the reference's own
    (every view resized to it, as sources of another camera always are: :func:`image_tensor`)."""
    from fastmvs_cli.network.fastmvsnet import FeatureSet

    if not plan.sources:
        raise ViewError(f"view {plan.ref.name} has no source views; pass --sources or pick another view")
    views = plan.views
    device = estimator.device
    size = tuple(size) if size is not None else plan.ref.camera.size
    turns = plan.view_quarters  # each view turned (fastmvs_cli.orientation); outputs turned back below
    q = turns[0]
    T = np.stack([turn_cameras(np.eye(3), v.cam_from_world, size, t)[1] for v, t in zip(views, turns)])  # [V, 4, 4]
    mirrored = getattr(estimator, "mirrored", False)
    if mirrored:  # the views mirrored after their turns, the world with them (mirrored_input)
        T = mirror_poses(T)
    T = torch.from_numpy(T).float()[None].to(device)  # [1, V, 4, 4] the rolls; each path below turns its K
    dv = torch.from_numpy(plan.depth.values()).float()[None].to(device)  # [1, D]
    t0 = time.perf_counter()
    if cache is not None and cache.usable:
        items = [cache.get(v, size, t) for v, t in zip(views, turns)]
        t_features = time.perf_counter() - t0
        K = torch.from_numpy(np.stack([k for _, _, k in items])).float()[None].to(device)  # [1, V, 3, 3]
        features = FeatureSet.cat([f for _, f, _ in items], estimator.run.scratch)
        out = estimator.forward_from_features(items[0][0], features, K, T, dv)
        estimator.run.stage_times = {"features": t_features, **estimator.run.stage_times}
    else:
        pairs = [image_tensor(scene, v, size) for v in views]
        padded = [mirrored_input(estimator, *network_input(turn_image(p[0].numpy(), t),
                                                           turn_cameras(p[1], v.cam_from_world, size, t)[0],
                                                           scene.config)[:2]) for p, v, t in zip(pairs, views, turns)]
        images = np.stack([p[0] for p in padded])  # [V, 3, Hp, Wp]
        K = np.stack([p[1] for p in padded])  # [V, 3, 3] at Hp x Wp
        out = estimator.forward(torch.from_numpy(images)[None].to(device), torch.from_numpy(K).float()[None].to(device),
                                T, dv)
    # the views' turned sizes agree (sources turn by 0 or 2 quarters more than the reference)
    turned = size if q % 2 == 0 else (size[1], size[0])
    pads = input_padding(turned, scene.config.multiple)
    input_size = (turned[0] + pads[0] + pads[2], turned[1] + pads[1] + pads[3])
    keys = ("refined_depth", "confidence", "coarse_depth", "propagated_depth")
    unmirror = mirror_image if mirrored else (lambda a: a)
    return {k: turn_image(crop_output(unmirror(out[k][0, 0].float().cpu().numpy()), pads, input_size), -q)
            for k in keys if k in out}


def infer_two_pass(estimator, scene, plan, cache: FeatureCache | None = None):
    """infer_view, then, for a view with a second pass (``plan.depth.second_pass``), infer_view again
    over the range narrowed to its confident first-pass depths (views.narrowed_range); with an
    ``estimator.alternative``, the same with it (and with its alternative, ...:
    estimator.candidates), and each pixel's depth chosen among them (fastmvs_cli.depth_choice); then
    the spatial propagation (``estimator.spatial``, fastmvs_cli.spatial_propagation). -> (maps, the
    plan of the last pass: its range goes into the cam.txt)."""
    from fastmvs_cli.depth_choice import choose_depth, view_inputs

    maps, last = infer_one_network(estimator, scene, plan, cache)
    inputs = None  # the views at the maps' size, read once for the choice and the propagation
    if estimator.alternative is not None:
        maps = {k: v.copy() for k, v in maps.items()}  # the passes may share buffers (reuse_buffers)
        others, alt_cache = [], cache
        size = candidate_size(plan.ref.camera.size, estimator.choice_max_size)
        for alt in estimator.candidates:  # the alternative, its alternative, ...
            alt_cache = alt_cache.alternative if alt_cache is not None else None
            other = infer_one_network(alt, scene, plan, alt_cache, size)[0]
            others.append({k: resized_map(other[k], maps[k].shape) for k in ("refined_depth", "confidence")})
        inputs = view_inputs(scene, plan, maps["refined_depth"].shape, cache)
        maps, shares = choose_depth(scene, plan, maps, others, estimator.choice_window, estimator.choice_margin,
                                    inputs)
        log.info("depth %s: %s", plan.ref.name, ", ".join(
            f"{100 * sh:.1f} % of the pixels from {alt.weights_id}{' mirrored' if alt.mirrored else ''}"
            for sh, alt in zip(shares, estimator.candidates)))
    if estimator.spatial.sweeps:
        from fastmvs_cli.spatial_propagation import propagate

        t0 = time.perf_counter()
        if inputs is None:
            inputs = view_inputs(scene, plan, maps["refined_depth"].shape, cache)
        maps, share = propagate(inputs, maps, estimator.spatial, estimator.device)
        estimator.stage_times["spatial_propagation"] = time.perf_counter() - t0
        log.info("depth %s: spatial propagation changed %.1f %% of the pixels", plan.ref.name, 100 * share)
    return maps, last


def infer_one_network(estimator, scene, plan, cache: FeatureCache | None = None,
                      size: tuple[int, int] | None = None):
    """One estimator's maps of ``plan`` (infer_view, at ``size`` if given), again over the narrowed
    range for a view with a second pass; no choice, no propagation: what each candidate of the
    choice costs. -> (maps, the plan of the last pass)."""
    from dataclasses import replace

    from fastmvs_cli.views import narrowed_range

    maps = infer_view(estimator, scene, plan, cache, size)
    narrow = narrowed_range(plan.depth, maps["refined_depth"], maps["confidence"])
    if narrow is not None:
        plan = replace(plan, depth=narrow)
        maps = infer_view(estimator, scene, plan, cache, size)
    return maps, plan


def candidate_size(size: tuple[int, int], max_size: int) -> tuple[int, int] | None:
    """Network size (W, H) of the choice's other candidates for a reference of network size ``size``:
    the reference's network image fitted to longest side ``max_size`` as a project's images are
    (sizing.network_fit, a pad mode: the aspect kept, even sides); None where the reference is no
    larger (or ``max_size`` is 0): the reference's own size."""
    from fastmvs_cli.config import SceneConfig
    from fastmvs_cli.sizing import network_fit

    if max_size <= 0 or max(size) <= max_size:
        return None
    return network_fit(*size, SceneConfig(max_size=max_size, multiple=8, pad="edge")).size


def resized_map(a: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A depth or confidence map [h', w'] resized (bilinear, pixel centres aligned) to ``shape``
    (h, w); a copy where it has that shape (the passes may share buffers)."""
    if a.shape == tuple(shape):
        return a.copy()
    return cv2.resize(a, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)


def run_depth(scene, plan, estimator, workspace: Path, save_stages: bool = False, overwrite: bool = True,
              cache: FeatureCache | None = None) -> DepthResult:
    """Depth and confidence of one reference view into ``workspace/depth/`` (skipped when valid
    outputs made with the same settings exist and not ``overwrite``)."""
    out_dir = Path(workspace) / "depth"
    settings = made_with(plan, estimator, scene.config.pad)
    if not overwrite and outputs_valid(out_dir, plan.ref.name, settings):
        return DepthResult(plan.ref.name, depth_paths(out_dir, plan.ref.name), skipped=True)
    t0 = time.perf_counter()
    maps, plan = infer_two_pass(estimator, scene, plan, cache)
    t1 = time.perf_counter()
    paths = write_view_outputs(out_dir, plan, maps, save_stages, settings)
    seconds = dict(estimator.stage_times)
    seconds.update(network=t1 - t0, write=time.perf_counter() - t1)
    log.info("depth %s: %.2f s", plan.ref.name, t1 - t0)
    return DepthResult(plan.ref.name, paths, seconds)


# --- memory of the depth stage (issue 17) -----------------------------------------------------------
#
# The peak memory one view's inference adds to the process, as a function of the network input
# (Wp x Hp pixels, padded to SceneConfig.multiple), the number D of depth planes and the number V
# of views (reference + sources): every map scales with the pixels; the cost volume and the
# regulariser with D, the features and the warped sources with V:
#
#     bytes = Wp * Hp * (MEMORY_PER_PIXEL + MEMORY_PER_PIXEL_VIEW * V + MEMORY_PER_PIXEL_PLANE * D)
#
# fitted (least squares) to the peak RSS of `fastmvs depth` on the CPU (bench/depth_memory.py,
# docs/measurements.md "Bad inputs (issue 17)"); the process' own memory (torch, the weights) is
# already in use when the available memory is read, so it is not part of the estimate. On CUDA the
# same estimate is compared with the free GPU memory (torch.cuda.mem_get_info).

#: Bytes per input pixel, per pixel and view, per pixel and depth plane: the least-squares fit to 20
#: runs (128x64 .. 1024x768, D 16/48, 2/4 sources; 283, 48.5 and 0.82 B, residuals within +-100 MiB
#: over a 387 MiB process), rounded up (checked at 1280x960, D 96, 4 sources: 782 MiB measured,
#: 813 MiB estimated). On the CPU the planes cost little (the cost volume is sparse,
#: Fast-MVSNet's point); docs/measurements.md has the numbers.
MEMORY_PER_PIXEL = 300.0
MEMORY_PER_PIXEL_VIEW = 50.0
MEMORY_PER_PIXEL_PLANE = 1.5
#: Share of the available memory the depth stage may plan to use (the rest: images, fusion, others).
MEMORY_SHARE = 0.8
#: Environment variable: the available memory in MiB, instead of what the system reports.
MEMORY_LIMIT_ENV = "FASTMVS_MEMORY_LIMIT_MB"


def depth_memory_bytes(width: int, height: int, num_depth: int, num_src: int) -> int:
    """Estimated peak bytes one view's inference adds, for a network input of ``width`` x ``height``
    (after padding), ``num_depth`` planes and ``num_src`` sources (formula above)."""
    pixels = float(width) * float(height)
    views = num_src + 1
    return int(pixels * (MEMORY_PER_PIXEL + MEMORY_PER_PIXEL_VIEW * views + MEMORY_PER_PIXEL_PLANE * num_depth))


def available_memory(device: torch.device | str = "cpu") -> tuple[int, str]:
    """(bytes, where the figure comes from): ``$FASTMVS_MEMORY_LIMIT_MB`` when set; on CUDA the free
    GPU memory; else psutil's available memory when psutil is installed, else the available
    physical pages (os.sysconf SC_AVPHYS_PAGES, which does not count the reclaimable page cache)."""
    import os

    limit = os.environ.get(MEMORY_LIMIT_ENV)
    if limit:
        try:
            return int(float(limit) * 2**20), f"${MEMORY_LIMIT_ENV}"
        except ValueError:
            raise ViewError(f"${MEMORY_LIMIT_ENV}={limit!r}: give the available memory in MiB (e.g. 4096)") from None
    if torch.device(device).type == "cuda":
        return int(torch.cuda.mem_get_info(torch.device(device))[0]), "free GPU memory"
    try:
        import psutil

        return int(psutil.virtual_memory().available), "available memory"
    except ImportError:
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")), "free physical memory"


def network_input_sizes(scene, scene_config) -> list[tuple[int, int]]:
    """The distinct network inputs (Wp, Hp) the scene's views get under ``scene_config`` (resized
    by :func:`fastmvs_cli.scene.network_fit`, then padded to ``multiple``), largest first."""
    from fastmvs_cli.sizing import network_fit

    out = set()
    for w, h in {(v.image_camera.width, v.image_camera.height) for v in scene.views}:
        fw, fh = network_fit(w, h, scene_config).size
        l, t, r, b = input_padding((fw, fh), scene_config.multiple)
        out.add((fw + l + r, fh + t + b))
    return sorted(out, key=lambda s: -s[0] * s[1])


def fit_to_memory(scene, scene_config, view_config, device: torch.device | str = "cpu"):
    """``scene_config`` with ``max_size`` lowered (in steps of ``multiple``) until the depth stage's
    estimate (:func:`depth_memory_bytes` of the largest network input) fits ``MEMORY_SHARE`` of
    :func:`available_memory`, with a warning naming --max-size; ``scene_config`` itself when it
    already fits. ViewError when not even ``--max-size multiple`` fits."""
    import dataclasses

    budget, source = available_memory(device)
    allowed = MEMORY_SHARE * budget
    from fastmvs_cli.views import planes_for_size

    S = view_config.num_src

    def need(config) -> tuple[int, tuple[int, int]]:
        size = network_input_sizes(scene, config)[0]
        return depth_memory_bytes(*size, planes_for_size(max(size), view_config), S), size

    first, first_size = need(scene_config)
    if first <= allowed:
        return scene_config
    for max_size in range(scene_config.max_size - scene_config.multiple, scene_config.multiple - 1,
                          -scene_config.multiple):
        config = dataclasses.replace(scene_config, max_size=max_size)
        try:
            est, size = need(config)
        except FastMVSError:                        # e.g. an image that no longer reaches the multiple
            break
        if est <= allowed:
            log.warning("--max-size %d: the depth stage would need about %.0f MiB (network input %dx%d, %d planes, "
                        "%d sources) but %s is %.4g MiB; lowered to --max-size %d (%dx%d, about %.0f MiB). Pass "
                        "--max-size (or a smaller --num-depth) to choose yourself", scene_config.max_size,
                        first / 2**20, *first_size, planes_for_size(max(first_size), view_config), S, source,
                        budget / 2**20, max_size, *size, est / 2**20)
            return config
    raise ViewError(f"--max-size {scene_config.max_size}: the depth stage would need about {first / 2**20:.0f} MiB but "
                    f"{source} is {budget / 2**20:.4g} MiB, and not even --max-size {scene_config.multiple} fits; "
                    "lower --num-depth or --num-src, or free memory")


def load_scene_within_memory(project, images, workspace, scene_config, view_config, device):
    """``load_scene``, then again at the lower ``--max-size`` :func:`fit_to_memory` chooses when the
    depth stage would not fit (with its warning). -> (scene, the scene config used)."""
    from fastmvs_cli.scene import load_scene

    scene = load_scene(project, images=images, workspace=workspace, config=scene_config)
    fitted = fit_to_memory(scene, scene_config, view_config, device)
    if fitted != scene_config:
        scene = load_scene(project, images=images, workspace=workspace, config=fitted)
    return scene, fitted
