"""Source views and depth hypotheses per reference view.

Source views (MVSNet's score): for views i, j and every sparse point p both observe,
``theta = angle(C_i - p, C_j - p)`` in degrees and ``score(i, j) = sum_p exp(-(theta - theta0)^2
/ (2 sigma^2))`` with ``sigma = sigma_low`` for ``theta <= theta0`` and ``sigma_high`` above.
Computed for all pairs at once over the (view, point) observations (numpy, chunked over points);
a model with more observation pairs than ``score_pair_budget`` (long tracks: their pairs grow as the
square of the track) is scored on a weighted random sample of its long-track points, so the cost
stays linear in the observations (:func:`_score_sample`).
A view's sources are its best-scored views with a score of at least ``min_score`` (about one
point at the ideal angle; a view at the same position scores ~0); score 0 is never chosen; past the
second, only those with at least ``min_score_ratio`` of the best one's score.
Where fewer than ``num_src`` views reach it (a thin sparse model), the rest are filled by
:func:`geometric_scores` (the same score on points the view sees, not only shared ones). A view
left out by ``min_score_ratio`` can come back there: the fill takes it when it sees the reference's
surface within ``fill_angles`` (its score was low for lack of shared points, not of geometry);
views that are weak by both, as entry-P10's last views' far sources, stay out.

Depth range (the rule, with defaults from :class:`~fastmvs_cli.config.ViewConfig`):
1. z of the sparse points the view observes (z > 0), sorted.
2. Separated tails are dropped: if the farthest (or nearest) points, at most ``tail_fraction``
   of them, are separated from the rest by a gap in log-depth wider than both
   ``log(tail_min_ratio)`` and ``tail_gap`` times the log-depth span of the central 80 %, they
   are left out (a few far background points must not stretch a fixed set of D planes), unless
   the cells of a ``tail_grid`` x ``tail_grid`` grid over the image that hold no other point of the
   view and two or more of its points at like depths (within ``tail_cell_agree``) make up
   ``tail_keep_area`` of the picture: trimmed, that part of the picture would have no surface in
   range (a rendered far wall behind an object: 6-15 of 64 cells). A few strays (DTU's background:
   at most 4 cells) and far outliers, scattered among the other points or one to a bare cell (2 %
   of a view's points on DTU, castle-P30, the temple or lund_door: at most 3), are still trimmed.
3. ``depth_min = P(percentile_low) * margin_low`` and ``depth_max = P(percentile_high) *
   margin_high`` of what is left (COLMAP: 1st/99th percentile x 0.75 / x 1.25; we use 1/99 and
   0.9 / 1.1, which brackets DTU's objects like DTU's usual 425-935 mm).
   A range sampled in inverse depth ('auto' where far/near >= ``inverse_ratio``) keeps at least
   ``inverse_end_margin`` of its inverse-depth span beyond each end: x 1.1 on a far wall at 7x the
   nearest depth is under one plane of the 48, and the network finds no surface on the last planes
   of its volume (a rendered far wall behind an object: 2 -> 26 % of its pixels within 1 %).
4. Views observing fewer than ``min_points`` points take the rule over the points of their best
   neighbours (or, failing that, all points) that project into their image, with a warning; where
   fewer than 3 reach their image (a view of the sky), the span of their sources' ranges; with no
   source either, the view has no range (NoDepthRange) and plan_views skips it with a warning, as
   COLMAP skips a view it cannot use.
User overrides (``depth_min``, ``depth_max``, ``depth_interval``, ``num_depth``) replace any part.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from fastmvs_cli.config import ViewConfig
from fastmvs_cli.errors import ViewError
from fastmvs_cli.orientation import scene_up, source_quarters, upright_quarters
from fastmvs_cli.scene import Scene, View

log = logging.getLogger("fastmvs")

#: Pair entries (observation x observation of one point) handled at once by view_scores.
_PAIR_CHUNK = 4_000_000


@dataclass(frozen=True)
class DepthRange:
    """Depth hypotheses from depth_min to depth_max, num_depth of them: evenly spaced in depth
    (``sampling`` 'linear': d_k = depth_min + k * depth_interval) or in inverse depth ('inverse':
    1/d_k = 1/depth_min + k * (1/depth_max - 1/depth_min) / (D - 1); depth_interval is then the
    mean spacing, informational, as in the MVSNet cam.txt)."""

    depth_min: float
    depth_interval: float
    num_depth: int
    depth_max: float  # depth_min + (num_depth - 1) * depth_interval
    origin: str = "points"  # 'points' (own sparse points), 'neighbours', 'sources', 'fixed' (all given by the user)
    num_points: int = 0  # sparse points the automatic part was computed from
    sampling: str = "linear"  # 'linear' or 'inverse'
    second_pass: tuple[float, float, float, float] | None = None
    """(low percentile, high percentile, margin, min confidence) when this view gets a second pass
    over its narrowed range (ViewConfig.second_pass_ratio; narrowed_range), else None."""
    tails: tuple[int, int, int, int] = (0, 0, 0, 0)
    """Sparse points of separated tails (trim_tails): (near, far) left out of the automatic range,
    then (near, far) kept in it as the surface the view sees where no other point falls."""

    def values(self) -> np.ndarray:
        """[D] float64 hypotheses, increasing."""
        k = np.arange(self.num_depth, dtype=np.float64)
        if self.sampling == "inverse" and self.num_depth > 1:
            a, b = 1.0 / self.depth_min, 1.0 / self.depth_max
            v = 1.0 / (a + (b - a) * k / (self.num_depth - 1))
            v[0], v[-1] = self.depth_min, self.depth_max
            return v
        return self.depth_min + self.depth_interval * k


#: Depth-sampling names (ViewConfig.depth_sampling).
DEPTH_SAMPLINGS = ("linear", "inverse", "auto")


def sampling_for(dmin: float, dmax: float, config: ViewConfig) -> str:
    """'linear' or 'inverse' for a range under ``config.depth_sampling`` ('auto': by far/near)."""
    if config.depth_sampling == "auto":
        return "inverse" if dmax / dmin >= config.inverse_ratio else "linear"
    return config.depth_sampling


def narrowed_range(r: DepthRange, depth: np.ndarray, conf: np.ndarray) -> DepthRange | None:
    """The range of a second pass (``r.second_pass`` settings): percentiles of the first pass's
    depths [h, w] where its confidence [h, w] is high enough, widened by the margin and kept within
    ``r``; same D and sampling rule (linear, as the narrowed range is no longer wide). None when
    the view has no second pass, too few confident pixels (< 5 %), or the range would not shrink."""
    if r.second_pass is None:
        return None
    lo_p, hi_p, margin, min_conf = r.second_pass
    ok = np.isfinite(depth) & (depth > 0) & (conf >= min_conf)
    if ok.sum() < 0.05 * depth.size:
        return None
    lo, hi = np.percentile(depth[ok], [lo_p, hi_p])
    lo, hi = max(float(lo) * (1 - margin), r.depth_min), min(float(hi) * (1 + margin), r.depth_max)
    if hi <= lo or (hi - lo) >= 0.9 * (r.depth_max - r.depth_min):
        return None
    D = r.num_depth
    return DepthRange(lo, (hi - lo) / (D - 1), D, hi, r.origin, r.num_points, "linear", None, r.tails)


@dataclass(frozen=True)
class ViewPlan:
    """A reference view, its source views (best first, with their scores) and its depth hypotheses."""

    ref: View
    sources: list[tuple[View, float]]
    depth: DepthRange
    quarters: int = 0
    """Clockwise quarter turns of the reference before the network (fastmvs_cli.orientation); its
    depth maps are turned back by as many."""
    source_turns: tuple[int, ...] | None = None
    """Quarter turns of each source (in ``sources`` order); None: all turned like the reference."""

    @property
    def view_quarters(self) -> list[int]:
        """Quarter turns of every view in ``views`` order (0-3)."""
        turns = self.source_turns if self.source_turns is not None else [self.quarters] * len(self.sources)
        return [self.quarters % 4] + [int(q) % 4 for q in turns]

    @property
    def views(self) -> list[View]:
        """Reference first, then the sources."""
        return [self.ref] + [v for v, _ in self.sources]


# --- source views --------------------------------------------------------------------------------


def _observations(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """(view index [M], point index [M]) of every distinct observation, sorted by point."""
    vi = np.concatenate([np.full(len(v.point3D_ids), k, dtype=np.int64) for k, v in enumerate(scene.views)])
    ids = np.concatenate([v.point3D_ids for v in scene.views]).astype(np.int64, copy=False)
    pi = np.searchsorted(scene.point_ids, ids)
    pi = np.clip(pi, 0, max(len(scene.point_ids) - 1, 0))
    ok = scene.point_ids[pi] == ids if len(scene.point_ids) else np.zeros(len(ids), bool)
    vi, pi = vi[ok], pi[ok]
    key = np.sort(pi * len(scene.views) + vi)  # sorted by point, then view (np.unique is 10x slower here)
    key = key[np.concatenate([[True], key[1:] != key[:-1]])] if len(key) else key  # duplicates gone
    return key % len(scene.views), key // len(scene.views)


def mvsnet_score(theta_deg: np.ndarray, config: ViewConfig = ViewConfig()) -> np.ndarray:
    """MVSNet's weight of triangulation angles (degrees), a piecewise Gaussian around ``theta0``:
    ``exp(-(theta - theta0)^2 / (2 sigma^2))``, sigma = sigma_low at or below theta0, else sigma_high.
    theta_deg: [...] -> [...] float64."""
    theta = np.asarray(theta_deg, dtype=np.float64)
    sigma = np.where(theta <= config.theta0, config.sigma_low, config.sigma_high)
    return np.exp(-((theta - config.theta0) ** 2) / (2.0 * sigma**2))


def _score_sample(counts: np.ndarray, config: ViewConfig) -> np.ndarray:
    """Weight per point [N] for the MVSNet score: 1 (exact), 0 (left out) or 1/q for a point kept with
    probability q = min(1, c / pairs) (see ``ViewConfig.score_pair_budget``); deterministic."""
    pairs = counts * (counts - 1) / 2.0  # [N]
    total = float(pairs.sum())
    if total <= config.score_pair_budget:
        return np.ones(len(counts))
    # the cap c (pairs per point) with sum(min(pairs, c)) = budget, never below an exact short track
    srt = np.sort(pairs)
    below = np.cumsum(srt)  # sum of the k+1 smallest
    n = len(srt)
    # with c in [srt[k-1], srt[k]]: sum = below[k-1] + c * (n - k)
    k = int(np.searchsorted(below + srt * (n - 1 - np.arange(n)), config.score_pair_budget))
    prev = below[k - 1] if k > 0 else 0.0
    c = (config.score_pair_budget - prev) / max(n - k, 1)
    c = max(c, config.score_exact_track * (config.score_exact_track - 1) / 2.0)
    q = np.minimum(1.0, c / np.maximum(pairs, 1.0))
    u = np.random.default_rng(0).random(len(counts))
    return np.where(u < q, 1.0 / q, 0.0)


def view_scores(scene: Scene, config: ViewConfig = ViewConfig()) -> np.ndarray:
    """MVSNet view-selection scores [V, V] (symmetric, zero diagonal), index = position in scene.views.

    One pass over the observations; a model with more observation pairs than
    ``config.score_pair_budget`` is scored on a weighted sample of its long-track points."""
    ck = ("scores", config.theta0, config.sigma_low, config.sigma_high, config.score_pair_budget,
          config.score_exact_track)
    if ck in scene._cache:
        return scene._cache[ck]
    V = len(scene.views)
    centres = np.stack([v.centre for v in scene.views])  # [V, 3]
    vi, pi = _observations(scene)  # [M]
    counts = np.bincount(pi, minlength=len(scene.point_ids))  # [N] track lengths
    weight = _score_sample(counts, config)  # [N]
    if not np.all(weight == 1.0):
        keep = weight[pi] > 0
        vi, pi = vi[keep], pi[keep]
        counts = np.bincount(pi, minlength=len(scene.point_ids))
    rays = centres[vi] - scene.points_xyz[pi]  # [M, 3] point -> camera centre
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-12)
    starts = np.cumsum(counts) - counts  # [N] first observation of each point
    # every observation a is paired with the later observations b of its point (a < b)
    n_after = starts[pi] + counts[pi] - np.arange(len(pi)) - 1  # [M]
    scores = np.zeros(V * V, dtype=np.float64)
    lo = 0
    cum = np.cumsum(n_after)
    while lo < len(pi):
        hi = int(np.searchsorted(cum, (cum[lo - 1] if lo else 0) + _PAIR_CHUNK, side="right"))
        hi = max(hi, lo + 1)
        na = n_after[lo:hi]
        a = np.repeat(np.arange(lo, hi), na)  # [Q]
        first = np.cumsum(na) - na
        b = a + 1 + (np.arange(len(a)) - np.repeat(first, na))  # [Q]
        ra, rb = rays[a], rays[b]
        d, m = ra - rb, ra + rb  # |d| = 2 sin(theta/2), |m| = 2 cos(theta/2) for unit rays
        # accurate for small angles too (arccos is not), cheaper than a cross product
        theta = np.degrees(2.0 * np.arctan2(np.sqrt(np.einsum("qk,qk->q", d, d)), np.sqrt(np.einsum("qk,qk->q", m, m))))
        w = mvsnet_score(theta, config) * weight[pi[a]]
        scores += np.bincount(vi[a] * V + vi[b], weights=w, minlength=V * V)
        lo = hi
    S = scores.reshape(V, V)
    S = S + S.T
    np.fill_diagonal(S, 0.0)
    scene._cache[ck] = S
    return S


def geometric_scores(scene: Scene, config: ViewConfig = ViewConfig(), grid: int = 8,
                     max_points: int = 256) -> np.ndarray:
    """View-geometry scores [V, V] in [0, 2) (row i: how well view j serves as a source of view i),
    for views that share too few sparse points for the MVSNet score to rank them.

    Measured on points that view i sees rather than on shared ones: a ``grid`` x ``grid`` of its
    pixels back-projected at the median depth of its sparse points, plus up to ``max_points`` of its
    observed points. A point counts for view j when it projects into j's image in front of it, at a
    distance within 2x of view i's (resolution), with a triangulation angle in ``config.fill_angles``;
    the score is the share of points that count (frustum overlap) plus their mean MVSNet angle weight
    (so among equal overlaps the angle nearer theta0 wins). Not symmetric.
    """
    ck = ("geo_scores", grid, max_points, config.theta0, config.sigma_low, config.sigma_high, config.fill_angles)
    if ck in scene._cache:
        return scene._cache[ck]
    V = len(scene.views)
    T = np.stack([v.cam_from_world for v in scene.views])  # [V, 4, 4]
    Ks = np.stack([v.camera.K for v in scene.views])  # [V, 3, 3]
    size = np.array([[v.camera.width, v.camera.height] for v in scene.views], np.float64)  # [V, 2]
    centres = np.stack([v.centre for v in scene.views])  # [V, 3]
    G = np.zeros((V, V))
    for i, v in enumerate(scene.views):
        z = view_depths(scene, v)
        if z.size == 0:
            continue
        idx = np.searchsorted(scene.point_ids, v.point3D_ids)
        idx = idx[idx < len(scene.point_ids)]
        own = scene.points_xyz[idx[:: max(1, len(idx) // max_points)]]
        w, h = size[i]
        u, vv = np.meshgrid((np.arange(grid) + 0.5) * w / grid, (np.arange(grid) + 0.5) * h / grid)
        rays = np.linalg.inv(Ks[i]) @ np.stack([u.ravel(), vv.ravel(), np.ones(grid * grid)])  # [3, g*g], z = 1
        pts = (T[i, :3, :3].T @ (rays * float(np.median(z)) - T[i, :3, 3:4])).T  # [g*g, 3] world
        X = np.concatenate([pts, own])  # [P, 3]
        xc = np.einsum("vab,pb->vpa", T[:, :3, :3], X) + T[:, None, :3, 3]  # [V, P, 3] in each camera
        zc = xc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.einsum("vab,vpb->vpa", Ks[:, :2, :], xc) / zc[..., None]  # [V, P, 2]
        inside = (zc > 0) & (uv >= 0).all(-1) & (uv < size[:, None, :]).all(-1)
        ra = centres[i][None] - X  # [P, 3]
        rb = centres[:, None, :] - X[None]  # [V, P, 3]
        cos = np.einsum("pk,vpk->vp", ra, rb)
        theta = np.degrees(np.arctan2(np.linalg.norm(np.cross(ra[None], rb), axis=-1), cos))
        ratio = np.linalg.norm(rb, axis=-1) / np.maximum(np.linalg.norm(ra, axis=-1), 1e-12)[None]  # [V, P]
        ok = inside & (ratio >= 0.5) & (ratio <= 2.0) & (theta >= config.fill_angles[0]) & (theta <= config.fill_angles[1])
        wgt = mvsnet_score(theta, config)
        n_ok = ok.sum(1)
        G[i] = n_ok / len(X) + (wgt * ok).sum(1) / np.maximum(n_ok, 1)
        G[i, i] = 0.0
    scene._cache[ck] = G
    return G


def select_sources(scene: Scene, ref: View, config: ViewConfig = ViewConfig(),
                   sources: list[str | int] | None = None) -> list[tuple[View, float]]:
    """The sources of ``ref``: explicit ones (in the given order) or the ``num_src`` best-scored (score > 0)."""
    S = view_scores(scene, config)
    i = scene.index(ref)
    if sources:
        out, seen = [], set()
        for key in sources:
            v = scene.view(key)
            if v is ref:
                raise ViewError(f"--sources: {v.name} is the reference view itself; give other views")
            if v.image_id in seen:
                continue
            seen.add(v.image_id)
            s = float(S[i, scene.index(v)])
            if s <= 0:
                log.warning("source %s shares no well-triangulated points with %s (score 0)", v.name, ref.name)
            out.append((v, s))
        return out
    if config.num_src < 1:
        raise ViewError(f"--num-src {config.num_src}: need at least one source view")
    order = [int(j) for j in np.argsort(-S[i], kind="stable") if j != i and S[i, j] > 0]
    good = [j for j in order if S[i, j] >= config.min_score]
    if good:  # past the second, weak sources (a share of the best's score) are left out
        floor = config.min_score_ratio * float(S[i, good[0]])
        good = good[:2] + [j for j in good[2:] if S[i, j] >= floor]
    good = good[: config.num_src]
    if len(good) < config.num_src:
        # few shared points (a thin sparse model): fill up by view geometry (else smaller scores);
        # a view that shares no point with any other is not connected to them, and gets nothing
        fill = []
        if order:
            G = geometric_scores(scene, config)
            fill = [int(j) for j in np.argsort(-G[i], kind="stable")
                    if j != i and G[i, j] >= config.fill_min_overlap and j not in good]
        if not good and order:
            log.warning("view %s: no source reaches the score %g; using views with smaller scores",
                        ref.name, config.min_score)
            fill += [j for j in order if j not in fill]
        extra = fill[: config.num_src - len(good)]
        if extra:
            log.info("view %s: %d sources from shared points, %d more by view geometry (%s)", ref.name,
                     len(good), len(extra), ", ".join(scene.views[j].name for j in extra))
        good += extra
    if len(good) < config.num_src:
        log.info("view %s: %d source views of the %d asked (no other view sees it within %g degrees)", ref.name,
                 len(good), config.num_src, config.fill_angles[1])
    return [(scene.views[j], float(S[i, j])) for j in good]


# --- depth ranges --------------------------------------------------------------------------------


def view_depths(scene: Scene, view: View, point_index: np.ndarray | None = None,
                in_image: bool = False) -> np.ndarray:
    """z (> 0) in ``view`` of sparse points: those it observes, or the given point indices [K].

    in_image: keep only points that project inside the view's network image.
    """
    return view_samples(scene, view, point_index, in_image)[0]


def view_samples(scene: Scene, view: View, point_index: np.ndarray | None = None, in_image: bool = False,
                 grid: int = ViewConfig.tail_grid) -> tuple[np.ndarray, np.ndarray]:
    """(z [K'], cell [K']) of the points of :func:`view_depths`: each one's cell of a ``grid`` x ``grid``
    partition of the network image (row-major; -1 where it projects outside)."""
    if point_index is None:
        point_index = np.searchsorted(scene.point_ids, view.point3D_ids)
        point_index = point_index[point_index < len(scene.point_ids)]
    X = scene.points_xyz[point_index]  # [K, 3]
    T = view.cam_from_world
    xc = X @ T[:3, :3].T + T[:3, 3]  # [K, 3]
    z = xc[:, 2]
    K = view.camera.K
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * xc[:, 0] / z + K[0, 1] * xc[:, 1] / z + K[0, 2]
        v = K[1, 1] * xc[:, 1] / z + K[1, 2]
    inside = (u >= 0) & (u < view.camera.width) & (v >= 0) & (v < view.camera.height)
    ok = (z > 0) & inside if in_image else z > 0
    cell = np.full(len(z), -1, np.int64)
    cu = np.floor(u[inside] * grid / view.camera.width).astype(np.int64)
    cv = np.floor(v[inside] * grid / view.camera.height).astype(np.int64)
    cell[inside] = cv * grid + cu
    return z[ok], cell[ok]


def _tail_cut(z: np.ndarray, config: ViewConfig, cells: np.ndarray | None) -> tuple[np.ndarray, int, int, int, int]:
    """(sorted z, lo, hi, lo_gap, hi_gap): z[lo:hi] is what trim_tails keeps, z[lo_gap:hi_gap] what is
    left without the separated tails."""
    z = np.asarray(z, dtype=np.float64)
    order = np.argsort(z, kind="stable")
    z = z[order]
    n = len(z)
    max_tail = int(np.floor(config.tail_fraction * n))
    if n < 4 or max_tail < 1:
        return z, 0, n, 0, n
    lz = np.log(z)
    core = float(np.percentile(lz, 90) - np.percentile(lz, 10))
    thr = max(config.tail_gap * core, float(np.log(config.tail_min_ratio)))
    gaps = np.diff(lz)  # [n-1]; gap k lies between z[k] and z[k+1]
    k = np.arange(n - 1)
    far = np.flatnonzero((gaps > thr) & (n - 1 - k <= max_tail))  # points above gap k: n-1-k
    near = np.flatnonzero((gaps > thr) & (k + 1 <= max_tail))  # points below gap k: k+1
    hi_gap = int(far[0]) + 1 if len(far) else n
    lo_gap = int(near[-1]) + 1 if len(near) else 0
    lo, hi = lo_gap, hi_gap
    if cells is not None:
        c = np.asarray(cells)[order]

        def alone(tail: slice, rest: np.ndarray) -> float:
            """Share of the image's cells holding none of the rest's points and two or more of the
            tail's within tail_cell_agree of each other in depth (a surface there, not a lone stray)."""
            tc, tz = c[tail], z[tail]  # tz sorted
            count = 0
            for cell in np.setdiff1d(tc[tc >= 0], rest):
                zz = tz[tc == cell]
                count += bool(len(zz) >= 2 and np.any(zz[1:] <= zz[:-1] * config.tail_cell_agree))
            return count / config.tail_grid ** 2

        hi = n if hi < n and alone(slice(hi, n), c[:hi]) >= config.tail_keep_area else hi
        lo = 0 if lo > 0 and alone(slice(0, lo), c[lo:]) >= config.tail_keep_area else lo
    return z, lo, hi, lo_gap, hi_gap


def trim_tails(z: np.ndarray, config: ViewConfig = ViewConfig(), cells: np.ndarray | None = None) -> np.ndarray:
    """Sorted depths with separated near/far tails (at most tail_fraction each) removed. z: [K] -> [K'].

    cells: [K] each depth's image cell (:func:`view_samples`, grid ``config.tail_grid``); a tail that
    alone has points, two or more at like depths (``tail_cell_agree``), in at least ``tail_keep_area``
    of the cells is what the view sees there, kept."""
    z, lo, hi, _, _ = _tail_cut(z, config, cells)
    return z[lo:hi]


def robust_range(z: np.ndarray, config: ViewConfig = ViewConfig(), cells: np.ndarray | None = None) -> tuple[float, float]:
    """(near, far) of a view from the depths of its sparse points (the module's rule, steps 2-3;
    cells: the points' image cells, for trim_tails)."""
    return _auto_range(z, config, cells)[0]


def _auto_range(z: np.ndarray, config: ViewConfig,
                cells: np.ndarray | None) -> tuple[tuple[float, float], tuple[int, int, int, int]]:
    """(robust_range, DepthRange.tails: (near, far) points left out, then (near, far) points of
    separated tails kept) from one pass over the tails."""
    z, lo, hi, lo_gap, hi_gap = _tail_cut(z, config, cells)
    return _range_of(z[lo:hi], config), (lo, len(z) - hi, lo_gap - lo, hi - hi_gap)


def _range_of(kept: np.ndarray, config: ViewConfig) -> tuple[float, float]:
    """(near, far) from the depths left after trim_tails (the module's rule, step 3)."""
    lo, hi = (float(x) for x in np.percentile(kept, [config.percentile_low, config.percentile_high]))
    near, far = lo * config.margin_low, hi * config.margin_high
    if hi > lo and config.inverse_end_margin > 0 and sampling_for(near, far, config) == "inverse":
        a, b = 1.0 / lo, 1.0 / hi  # inverse depths of the nearest and farthest points
        room = config.inverse_end_margin * (a - b)
        # the far end at most 20x the farthest points: beyond that the planes are all at "infinity"
        near, far = min(near, 1.0 / (a + room)), max(far, 1.0 / max(b - room, b / 20.0))
    return near, far


def _neighbour_depths(scene: Scene, view: View, config: ViewConfig) -> tuple[np.ndarray, np.ndarray]:
    """(z, cell) in ``view`` of the points its best neighbours observe (projecting into its image)."""
    S = view_scores(scene, config)
    i = scene.index(view)
    order = [int(j) for j in np.argsort(-S[i], kind="stable") if S[i, j] > 0 and j != i]
    if not order:  # no shared points at all: nearest camera centres
        d = np.linalg.norm(np.stack([v.centre for v in scene.views]) - view.centre, axis=1)
        order = [int(j) for j in np.argsort(d) if j != i]
    nb = order[: max(config.num_src, 1)]
    ids = np.unique(np.concatenate([scene.views[j].point3D_ids for j in nb])) if nb else np.zeros(0, np.int64)
    idx = np.searchsorted(scene.point_ids, ids)
    idx = idx[idx < len(scene.point_ids)]
    z, cells = view_samples(scene, view, idx, in_image=True, grid=config.tail_grid)
    if len(z) < config.min_points:
        z, cells = view_samples(scene, view, np.arange(len(scene.point_ids)), in_image=True, grid=config.tail_grid)
    return z, cells


def check_config(config: ViewConfig) -> None:
    """Refuse view options that cannot work, before any work (one-line ViewError naming the option)."""
    if config.num_src < 1:
        raise ViewError(f"--num-src {config.num_src}: need at least one source view")
    _check_depth_options(config)


def planes_for_size(long_side: int, config: ViewConfig = ViewConfig()) -> int:
    """D for a network image whose longest side is ``long_side`` pixels: ``config.num_depth`` when
    given, else planes_per_640 per 640 pixels rounded to a multiple of 8, at least min_planes
    (the plane spacing in pixels of disparity, not in depth, stays what the network was trained on)."""
    if config.num_depth is not None:
        return config.num_depth
    d = 8 * int(config.planes_per_640 * long_side / 640 / 8 + 0.5)  # halves up (round() takes them to even)
    return max(config.min_planes, d)


def planes_for(view: View, config: ViewConfig = ViewConfig()) -> int:
    """D of a reference view (:func:`planes_for_size` of its network image)."""
    return planes_for_size(max(view.camera.width, view.camera.height), config)


def _check_depth_options(config: ViewConfig) -> None:
    D = config.num_depth
    if config.depth_sampling not in DEPTH_SAMPLINGS:
        raise ViewError(f"--depth-sampling {config.depth_sampling}: must be one of {', '.join(DEPTH_SAMPLINGS)}")
    if not config.inverse_ratio > 1:
        raise ViewError(f"inverse_ratio {config.inverse_ratio:g}: must be above 1 (far/near of a wide range)")
    if not config.tail_keep_area > 0 or config.tail_grid < 1 or not config.tail_cell_agree >= 1:
        raise ViewError(f"tail_keep_area {config.tail_keep_area:g}, tail_grid {config.tail_grid}, tail_cell_agree "
                        f"{config.tail_cell_agree:g}: the share must be above 0 (above 1: trim every separated tail), "
                        "the grid at least 1 cell, the depth ratio at least 1")
    if not 0 <= config.inverse_end_margin < 1:
        raise ViewError(f"inverse_end_margin {config.inverse_end_margin:g}: must be in 0 .. 1 (share of the inverse-depth span)")
    if config.second_pass_ratio is not None and not config.second_pass_ratio >= 1:
        raise ViewError(f"--second-pass {config.second_pass_ratio:g}: must be a far/near ratio of at least 1")
    if D is not None and (D < 8 or D % 8):
        raise ViewError(f"--num-depth {D}: must be a positive multiple of 8 (e.g. 48 or 96)")
    if config.planes_per_640 < 8 or config.min_planes < 8 or config.min_planes % 8:
        raise ViewError(f"planes_per_640 {config.planes_per_640}, min_planes {config.min_planes}: at least 8, "
                        "min_planes a multiple of 8")
    dmin, dmax, step = config.depth_min, config.depth_max, config.depth_interval
    for name, value in (("--depth-min", dmin), ("--depth-max", dmax), ("--depth-interval", step)):
        if value is not None and not (np.isfinite(value) and value > 0):
            raise ViewError(f"{name} {value:g}: must be a positive depth in scene units")
    if step is not None and dmin is not None and dmax is not None:
        raise ViewError("--depth-min, --depth-max and --depth-interval together over-determine the range with "
                        "--num-depth; give at most two of them")
    if dmin is not None and dmax is not None and dmax <= dmin:
        raise ViewError(f"--depth-max {dmax:g} is not above --depth-min {dmin:g}; swap or fix them")


def need_two_views(scene: Scene) -> None:
    """ViewError when the model has fewer than two registered images: MVS compares views."""
    if len(scene.views) < 2:
        only = f" ({scene.views[0].name})" if scene.views else ""
        raise ViewError(f"{scene.model_path}: only one registered image{only}; multi-view stereo needs at least "
                        "two overlapping images of the scene: add images and rerun COLMAP's mapper")


class NoDepthRange(ViewError):
    """A view whose depth range cannot be found (too few sparse points in it, in its neighbours'
    points that reach its image, and no source with a range): plan_views skips it."""


#: Fewest depths a range is computed from.
_MIN_RANGE_POINTS = 3


def _source_range(scene: Scene, view: View, config: ViewConfig,
                  sources: list[tuple[View, float]] | None) -> tuple[float, float] | None:
    """(near, far) spanning the ranges its sources find from their own sparse points (rule steps
    1-3), the last fallback of a view that sees almost nothing; None when no source has one."""
    if sources is None:
        sources = select_sources(scene, view, config)
    ranges = [robust_range(z, config, c) for z, c in (view_samples(scene, v, grid=config.tail_grid) for v, _ in sources)
              if len(z) >= max(config.min_points, _MIN_RANGE_POINTS)]
    if not ranges:
        return None
    return min(r[0] for r in ranges), max(r[1] for r in ranges)


def depth_range(scene: Scene, view: View, config: ViewConfig = ViewConfig(),
                sources: list[tuple[View, float]] | None = None) -> DepthRange:
    """The depth hypotheses of a reference view (automatic range, then the user's overrides).

    Automatic: its own sparse points; with fewer than ``min_points``, its neighbours' points that
    reach its image; with fewer than 3 of those, the span of its sources' ranges (``sources``, or
    the chosen ones); else NoDepthRange (a ViewError)."""
    _check_depth_options(config)
    D = planes_for(view, config)
    dmin, dmax, step = config.depth_min, config.depth_max, config.depth_interval
    origin, npts, tails = "fixed", 0, (0, 0, 0, 0)
    need_auto = not ((dmin is not None and (dmax is not None or step is not None))
                     or (dmax is not None and step is not None))
    if need_auto:
        z, cells = view_samples(scene, view, grid=config.tail_grid)
        origin = "points"
        auto = None
        if len(z) < config.min_points:
            z_nb, cells_nb = _neighbour_depths(scene, view, config)
            if len(z_nb) >= _MIN_RANGE_POINTS:
                log.warning("view %s observes only %d sparse points; taking its depth range from its neighbours",
                            view.name, len(z))
                z, cells, origin = z_nb, cells_nb, "neighbours"
            else:
                auto = _source_range(scene, view, config, sources)
                if auto is None:
                    raise NoDepthRange(f"view {view.name}: too few sparse points in view to find a depth range "
                                       f"({len(z)} of its own, {len(z_nb)} of its neighbours' in its image, no source "
                                       "with a range); pass --depth-min and --depth-max")
                log.warning("view %s observes only %d sparse points and its neighbours' points miss its image; "
                            "taking its depth range from its sources' ranges", view.name, len(z))
                origin = "sources"
        npts = len(z)
        (auto_min, auto_max), tails = (auto, tails) if auto is not None else _auto_range(z, config, cells)
    if step is not None:
        if dmin is None and dmax is not None:
            dmin = dmax - (D - 1) * step
        elif dmin is None:
            dmin = auto_min
        dmax = dmin + (D - 1) * step
    else:
        dmin = auto_min if dmin is None else dmin
        dmax = auto_max if dmax is None else dmax
    if not (np.isfinite(dmin) and np.isfinite(dmax)) or dmin <= 0:
        raise ViewError(f"view {view.name}: depth range {dmin:g}..{dmax:g} is not positive; "
                        "check --depth-min/--depth-max/--depth-interval")
    if dmax <= dmin:
        raise ViewError(f"view {view.name}: depth_max {dmax:g} is not above depth_min {dmin:g}; "
                        "check --depth-min/--depth-max")
    step = (dmax - dmin) / (D - 1)
    dmax = dmin + (D - 1) * step
    ratio = config.second_pass_ratio
    second = (None if ratio is None or dmax / dmin < ratio else
              (*map(float, config.second_pass_percentiles), float(config.second_pass_margin),
               float(config.second_pass_min_confidence)))
    return DepthRange(float(dmin), float(step), int(D), float(dmax), origin, npts,
                      sampling_for(dmin, dmax, config), second, tuple(int(t) for t in tails))


# --- plans ---------------------------------------------------------------------------------------


def plan_view(scene: Scene, ref: str | int | View, config: ViewConfig = ViewConfig(),
              sources: list[str | int] | None = None, allow_no_sources: bool = False) -> ViewPlan:
    """Sources and depth hypotheses of one reference view (by image id or name)."""
    return _plan(scene, ref, config, sources, allow_no_sources, _scene_up(scene, config))


def _scene_up(scene: Scene, config: ViewConfig) -> np.ndarray | None:
    """World up for turning views upright (None: not estimated, or ``config.upright`` off)."""
    return scene_up(np.stack([v.cam_from_world for v in scene.views]), config) if config.upright else None


def _plan(scene: Scene, ref: str | int | View, config: ViewConfig, sources: list[str | int] | None,
          allow_no_sources: bool, up: np.ndarray | None, src: list[tuple[View, float]] | None = None) -> ViewPlan:
    view = ref if isinstance(ref, View) else scene.view(ref)
    if not allow_no_sources:
        need_two_views(scene)
    if src is None:
        src = select_sources(scene, view, config, sources)
    if not src and not allow_no_sources:
        raise ViewError(f"view {view.name} shares no sparse points with any other view, so it has no source "
                        "views; pass --sources or skip this view")
    depth = depth_range(scene, view, config, src)
    quarters = upright_quarters(view.cam_from_world, up, config.ring_min_in_plane)
    turns = tuple(source_quarters(view.cam_from_world, quarters, v.cam_from_world, config.ring_min_in_plane)
                  if config.upright else quarters for v, _ in src)
    return ViewPlan(view, src, depth, quarters, turns)


def plan_views(scene: Scene, config: ViewConfig = ViewConfig(), allow_no_sources: bool = False,
               skipped: dict[str, str] | None = None) -> list[ViewPlan]:
    """Plans of every registered view. Views without any source (unless ``allow_no_sources``: kept
    with an empty source list) and views without a depth range (NoDepthRange) are skipped with a
    warning; ``skipped`` (if given) receives name -> why for each."""
    plans = []
    up = _scene_up(scene, config)  # one estimate for all views
    for v in scene.views:
        src = select_sources(scene, v, config)
        if not src and not allow_no_sources:
            log.warning("view %s has no source views (no shared sparse points); skipped", v.name)
            if skipped is not None:
                skipped[v.name] = "no source views"
            continue
        try:
            p = _plan(scene, v, config, None, True, up, src)
        except NoDepthRange as exc:
            log.warning("%s; skipped", exc)
            if skipped is not None:
                skipped[v.name] = "no depth range"
            continue
        plans.append(p)
    short = [p for p in plans if len(p.sources) < config.num_src]
    if short and config.num_src > 0:
        log.warning("%d of %d views have fewer than --num-src %d source views (e.g. %s: %d): no further view "
                    "scores %g %% of their best source or sees them at a triangulation angle of %g-%g degrees",
                    len(short), len(plans), config.num_src, short[0].ref.name, len(short[0].sources),
                    100 * config.min_score_ratio, *config.fill_angles)
    return plans


__all__ = ["DepthRange", "DEPTH_SAMPLINGS", "sampling_for", "narrowed_range", "ViewPlan", "NoDepthRange", "check_config", "need_two_views", "mvsnet_score", "view_scores", "geometric_scores",
           "select_sources", "view_depths", "view_samples", "trim_tails",
           "robust_range", "planes_for_size", "planes_for", "depth_range", "plan_view", "plan_views"]
