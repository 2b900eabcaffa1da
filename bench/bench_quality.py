"""Quality benchmark (not a test): one comparison table of weights files on a fixed set of scenes.

    python bench/bench_quality.py                       # official checkpoint (+ weights/ when present)
    python bench/bench_quality.py --weights A.pth B.safetensors --out runs/bench_quality
    python bench/bench_quality.py --full                # DTU scan65 at 1280x960 / D=96 instead of 640x448 / D=48

The fixed set (every scene uses the project's own view selection, 4 sources, and the per-view
depth range from the sparse points):

- held-out synthetic scenes (``fastmvs_cli.synthetic.make_scene``, seeds 9_000_001.. that training
  never uses: training renders seeds from ``train.variety.TRAIN_SEED_START`` = 100_000 upwards,
  bench/eval_weights.py uses 900-905): an object on a table (DTU-like ring), a facade, a room, and
  a low-texture object (weak textures, half the materials flat white/grey, glossy ones); 8 views at
  640x512, D=48. Scored against the exact GT depth (``fastmvs eval``: median abs / relative error,
  share of pixels within 0.5 / 1 / 2 %, completeness) and the fused cloud against the GT cloud
  (accuracy and completeness medians, F-score at the eval's middle threshold, 0.3 % of the median
  depth);
- DTU scan65 (49 views, every view; default 640x448 / D=48, the setting of the training issue;
  ``--full``: 1280x960 / D=96) against its triangulated points (true poses): median error in mm,
  share within 1 / 2 mm, share off by more than 10 mm, share within 1 %; for all points and for the
  points inside every object mask (``points3D_ids_inside_all_masks.txt``);
- lund_door (12 views, SIMPLE_RADIAL undistorted by pycolmap, max side 640 -> 384x640) and
  templeSparseRing (16 views, 640x448) against their sparse points (median abs error in scene
  units, median relative error, share within 1 %). lund_door's points come from SfM (estimated
  poses), so they are a weaker reference than DTU's or the temple's.

Cached and resumable: everything goes under ``--out`` (default runs/bench_quality), one folder per
(weights content hash, scene and settings); each view's depth files are skipped when valid, and
a scene's scores (``result.json``) are reused when its key matches, so a re-run only computes what
is missing. ``--force`` recomputes the scores (not the depth maps; delete the folder for that).
Writes ``OUT/results.json`` and ``OUT/table.md`` (the table as Markdown, for the model card; with
``--full``: ``results_full.json``, ``table_full.md``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch

from fastmvs_cli.config import DEFAULT_WEIGHTS, EvalConfig, FuseConfig, SceneConfig, ViewConfig, to_dict
from fastmvs_cli.json_io import write_json
from fastmvs_cli.weights import file_sha256

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
OFFICIAL = SHARED / "reference" / "fastmvsnet_official" / "pretrained.pth"
BENCH_VERSION = 2  # bump when the scores computed change meaning (invalidates cached result.json)
log = logging.getLogger("fastmvs")


@dataclass(frozen=True)
class SceneSpec:
    """One scene of the fixed set."""

    name: str
    kind: str  # 'synthetic' or 'real'
    max_size: int = 640
    num_depth: int = 48
    project: str | None = None  # real: folder name in ../shared/data
    seed: int | None = None  # synthetic
    scene_kind: str = "object"  # synthetic: make_scene kind
    num_views: int = 8  # synthetic
    size: tuple[int, int] = (640, 512)  # synthetic (W, H)
    options: tuple[tuple[str, object], ...] = ()  # synthetic: make_scene options
    thresholds: tuple[float, ...] | None = None  # eval absolute thresholds (None: automatic)
    masks: bool = False  # also score inside the project's masks
    fuse: bool = False  # fuse and score the cloud
    pad: str = "crop"  # SceneConfig.pad: the recorded tables were made with the centre crop (issue 16.4 made 'edge' the default)


def scene_set(full: bool) -> list[SceneSpec]:
    """The fixed benchmark set (``full``: DTU at 1280x960 / D=96)."""
    low_texture = (("texture_richness", 0.2), ("untextured_fraction", 0.5), ("glossy_fraction", 0.3))
    syn = [
        SceneSpec("syn_object", "synthetic", seed=9_000_001, scene_kind="object", fuse=True),
        SceneSpec("syn_facade", "synthetic", seed=9_000_002, scene_kind="facade", fuse=True),
        SceneSpec("syn_room", "synthetic", seed=9_000_003, scene_kind="room", fuse=True),
        SceneSpec("syn_lowtex", "synthetic", seed=9_000_004, scene_kind="object", options=low_texture, fuse=True),
    ]
    dtu = SceneSpec("dtu_scan65", "real", project="dtu_scan65", thresholds=(1.0, 2.0, 10.0), masks=True,
                    max_size=1280 if full else 640, num_depth=96 if full else 48)
    real = [SceneSpec("lund_door", "real", project="lund_door"),
            SceneSpec("templeSparseRing", "real", project="templeSparseRing")]
    return syn + [dtu] + real


def _short_hash(data: object, n: int = 8) -> str:
    return hashlib.sha1(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:n]


@dataclass
class WeightsEntry:
    path: Path
    label: str
    sha: str
    model: object = None  # loaded lazily, only when some view needs computing
    settings: object = None

    @property
    def folder(self) -> str:
        """Cache folder: the file's stem (or 'official') and content hash, whatever the table label."""
        base = "official" if self.path.suffix not in (".safetensors", ".json") else self.path.stem
        return f"{base}-{self.sha[:10]}"

    def load(self, device: torch.device):
        """The DepthEstimator of these weights (loaded once, float32)."""
        if self.model is None:
            from fastmvs_cli.api import load_model

            self.model = load_model(self.path, device, "float32")
            self.settings = self.model.settings
        return self.model


def weights_entries(paths: list[Path]) -> list[WeightsEntry]:
    out = []
    for p in paths:
        p = Path(p).expanduser().resolve()
        if not p.is_file():
            raise SystemExit(f"{p}: weights file not found")
        label = "official" if p.suffix not in (".safetensors", ".json") else p.stem
        out.append(WeightsEntry(p, label, file_sha256(p)))
    seen: dict[str, int] = {}
    for e in out:
        seen[e.label] = seen.get(e.label, 0) + 1
    for e in out:
        if seen[e.label] > 1:
            e.label = f"{e.label}@{e.sha[:6]}"
    return out


def synthetic_project(spec: SceneSpec, root: Path) -> Path:
    """Render (once) the held-out synthetic scene into root/<name>-<hash>/ (atomic: .partial, then rename)."""
    from fastmvs_cli.synthetic import make_scene

    key = {"seed": spec.seed, "kind": spec.scene_kind, "views": spec.num_views, "size": spec.size,
           "options": spec.options}
    final = root / f"{spec.name}-{_short_hash(key, 6)}"
    if (final / "gt" / "depth").is_dir() and (final / "sparse" / "0").is_dir():
        return final
    tmp = final.with_name(final.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    t = time.perf_counter()
    make_scene(tmp, kind=spec.scene_kind, num_views=spec.num_views, size=spec.size, seed=spec.seed,
               **dict(spec.options))
    tmp.rename(final)
    print(f"  rendered {final.name} in {time.perf_counter() - t:.1f} s", flush=True)
    return final


def _loadavg() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


def _pick(d: dict, t: float):
    """A dict keyed by thresholds (floats, or '%g' strings after JSON) at threshold t."""
    for k, v in d.items():
        if math.isclose(float(k), t, rel_tol=1e-9):
            return v
    return None


def depth_scores(section: dict, thresholds: list[float]) -> dict:
    """The numbers of the table from an eval report's depth section."""
    if not section:
        return {}
    out = {k: section[k] for k in ("count", "reference_count", "completeness", "median_abs", "mean_abs", "median_rel")}
    out["views"] = section.get("views")
    for t in (0.005, 0.01, 0.02):
        out[f"within_{100 * t:g}pct"] = _pick(section["within_rel"], t)
    for t in thresholds:
        out[f"within_abs_{t:g}"] = _pick(section["within_abs"], t)
    out["beyond_abs_max"] = section.get("beyond_abs")
    return out


def cloud_scores(section: dict, thresholds: list[float]) -> dict:
    if not section:
        return {}
    mid = thresholds[len(thresholds) // 2]
    return {"pred_points": section["pred_points"], "gt_points": section["gt_points"],
            "accuracy_median": section["accuracy_median"], "completeness_median": section["completeness_median"],
            "threshold": mid, "precision": _pick(section["precision"], mid), "recall": _pick(section["recall"], mid),
            "fscore": _pick(section["fscore"], mid)}


def run_scene(spec: SceneSpec, w: WeightsEntry, out: Path, device: torch.device, force: bool) -> dict:
    """Depth (resumable), fusion where asked, and eval of one (weights, scene). -> result dict (cached)."""
    from fastmvs_cli import api
    from fastmvs_cli.eval.run import run_eval, write_report

    if spec.kind == "synthetic":
        project = synthetic_project(spec, out / "scenes")
    else:
        project = SHARED / "data" / spec.project
    scene_cfg = SceneConfig(max_size=spec.max_size, pad=spec.pad)
    view_cfg = replace(ViewConfig(), num_depth=spec.num_depth)
    fuse_cfg = FuseConfig()
    eval_cfg = replace(EvalConfig(), thresholds=spec.thresholds)
    # the key names a synthetic project by its folder name, so a cache folder can be moved
    key = {"bench": BENCH_VERSION, "weights_sha": w.sha, "scene": asdict(spec),
           "project": project.name if spec.kind == "synthetic" else str(project),
           "scene_config": to_dict(scene_cfg), "view_config": to_dict(view_cfg),
           "fuse_config": to_dict(fuse_cfg) if spec.fuse else None, "eval_config": to_dict(eval_cfg)}
    folder = out / w.folder / f"{spec.name}-{_short_hash({k: v for k, v in key.items() if k != 'eval_config'}, 6)}"
    result_path = folder / "result.json"
    if result_path.is_file() and not force:
        cached = json.loads(result_path.read_text())
        if cached.get("key") == json.loads(json.dumps(key, default=str)):
            cached["cached"] = True
            return cached

    load0 = _loadavg()
    t_all = time.perf_counter()
    scene = api.load_scene(project, workspace=folder / "workspace", config=scene_cfg)
    t = time.perf_counter()

    def tell(stage, done, total, message):
        if done:
            print(f"\r  {w.label} {spec.name}: depth {done}/{total}", end="", flush=True)
    run = api.compute_depth_maps(scene, w.load(device), view_config=view_cfg, progress=tell)
    todo = run.computed
    if todo:
        print(flush=True)
    secs_depth = time.perf_counter() - t
    seconds = {"depth": secs_depth, "depth_per_view": secs_depth / len(todo) if todo else None,
               "views_computed": len(todo)}
    if spec.fuse:
        fused = Path(scene.workspace) / "fused.ply"
        t = time.perf_counter()
        if todo or not fused.is_file():
            api.fuse(scene.workspace, project, config=fuse_cfg, view_config=view_cfg, scene_config=scene_cfg,
                     device=device)
        seconds["fuse"] = time.perf_counter() - t
    else:
        (Path(scene.workspace) / "fused.ply").unlink(missing_ok=True)  # so eval scores depth maps only
    t = time.perf_counter()
    gt = project / "gt" if spec.kind == "synthetic" else None
    reports = {"all": run_eval(project, gt=gt, config=eval_cfg, use_masks=False, scene=scene)}
    if spec.masks:
        reports["masks"] = run_eval(project, gt=gt, config=eval_cfg, use_masks=True, scene=scene)
    for name, rep in reports.items():
        write_report(rep, folder / f"eval_{name}.json")
    seconds["eval"] = time.perf_counter() - t
    seconds["total"] = time.perf_counter() - t_all
    size = scene.views[0].camera
    res = {"key": key, "scene": spec.name, "weights": str(w.path), "label": w.label, "project": str(project),
           "views": len(run.computed) + run.skipped, "network_size": [size.width, size.height], "num_depth": spec.num_depth,
           "seconds": seconds, "loadavg_start": load0, "loadavg_end": _loadavg(), "torch_threads": torch.get_num_threads()}
    for name, rep in reports.items():
        th = rep["thresholds"]
        sec = {"thresholds": th}
        if "depth_vs_gt" in rep:
            sec["depth_vs_gt"] = depth_scores(rep["depth_vs_gt"], th)
        if "depth_vs_sparse" in rep:
            sec["depth_vs_sparse"] = depth_scores(rep["depth_vs_sparse"], th)
        if "cloud_vs_gt" in rep:
            sec["cloud_vs_gt"] = cloud_scores(rep["cloud_vs_gt"], th)
        res[name] = sec
    write_json(result_path, res)
    return json.loads(result_path.read_text())


# --- the table ---------------------------------------------------------------------------------------


def _pct(x, digits: int = 1) -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{100 * x:.{digits}f} %"


def _num(x, digits: int = 3) -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{digits}g}"


def table_rows(spec: SceneSpec, res: dict) -> list[tuple[str, str]]:
    """(metric, value) rows of one scene's result."""
    rows: list[tuple[str, str]] = []
    a = res.get("all", {})
    if spec.kind == "synthetic":
        d = a.get("depth_vs_gt", {})
        rows += [("depth vs GT: median abs / rel", f"{_num(d.get('median_abs'))} / {_pct(d.get('median_rel'), 2)}"),
                 ("depth vs GT: <=0.5 / 1 / 2 %", " / ".join(_pct(d.get(k)) for k in
                                                        ("within_0.5pct", "within_1pct", "within_2pct"))),
                 ("depth vs GT: mean abs", _num(d.get("mean_abs")))]
        c = a.get("cloud_vs_gt", {})
        if c:
            rows += [("cloud: points", f"{c['pred_points']:,}"),
                     ("cloud: acc / comp median", f"{_num(c['accuracy_median'])} / {_num(c['completeness_median'])}"),
                     (f"cloud: P / R / F @ {c['threshold']:g}",
                      f"{_pct(c['precision'])} / {_pct(c['recall'])} / {_pct(c['fscore'])}")]
    elif spec.name == "dtu_scan65":
        for sect, tag in (("all", "all pts"), ("masks", "in masks")):
            d = res.get(sect, {}).get("depth_vs_sparse", {})
            rows += [(f"{tag}: median mm", _num(d.get("median_abs"))),
                     (f"{tag}: <=1 / <=2 mm", f"{_pct(d.get('within_abs_1'))} / {_pct(d.get('within_abs_2'))}"),
                     (f"{tag}: >10 mm", _pct(d.get("beyond_abs_max"))),
                     (f"{tag}: <=1 % (points)", f"{_pct(d.get('within_1pct'))} ({d.get('count', 0):,})")]
    else:
        d = a.get("depth_vs_sparse", {})
        rows += [("vs sparse: median abs / rel", f"{_num(d.get('median_abs'))} / {_pct(d.get('median_rel'), 2)}"),
                 ("vs sparse: <=1 % (points)", f"{_pct(d.get('within_1pct'))} ({d.get('count', 0):,})")]
    spv = res["seconds"].get("depth_per_view")
    rows.append(("s/view (load)", "cached" if spv is None else
                 f"{spv:.2f} ({res['loadavg_start'][0] if res.get('loadavg_start') else '?'})"))
    return rows


def print_table(specs: list[SceneSpec], weights: list[WeightsEntry], results: dict, plain: bool) -> str:
    """Print the comparison table; returns it as Markdown."""
    header = ["scene", "metric"] + [w.label for w in weights]
    body = []
    for spec in specs:
        per_w = {w.label: dict(table_rows(spec, results[w.label][spec.name]))
                 for w in weights if spec.name in results[w.label]}
        if not per_w:
            continue
        first = next(iter(per_w.values()))
        r0 = results[weights[0].label].get(spec.name) or next(results[w.label][spec.name] for w in weights
                                                               if spec.name in results[w.label])
        title = f"{spec.name} ({r0['views']}v {r0['network_size'][0]}x{r0['network_size'][1]} D{r0['num_depth']})"
        for i, metric in enumerate(first):
            body.append([title if i == 0 else "", metric] + [per_w.get(w.label, {}).get(metric, "-") for w in weights])
        body.append(None)
    syn = [s for s in specs if s.kind == "synthetic"]
    if syn:  # the synthetic scenes in one line each: unweighted means over the scenes
        def mean_of(label: str, get) -> str:
            vals = [get(results[label][s.name]["all"]) for s in syn if s.name in results[label]]
            vals = [v for v in vals if v is not None]
            return _pct(sum(vals) / len(vals)) if vals else "-"

        body.append([f"synthetic, mean of {len(syn)} scenes", "depth vs GT: <=1 %"]
                    + [mean_of(w.label, lambda a: a.get("depth_vs_gt", {}).get("within_1pct")) for w in weights])
        body.append(["", "cloud: F-score"]
                    + [mean_of(w.label, lambda a: a.get("cloud_vs_gt", {}).get("fscore")) for w in weights])
        body.append(None)
    md = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    md += ["| " + " | ".join(r) + " |" for r in body if r is not None]
    if plain:
        widths = [max(len(str(r[i])) for r in [header] + [b for b in body if b]) for i in range(len(header))]
        print("  ".join(h.ljust(wd) for h, wd in zip(header, widths)))
        for r in body:
            print("" if r is None else "  ".join(str(c).ljust(wd) for c, wd in zip(r, widths)))
    else:
        from rich.console import Console
        from rich.table import Table

        t = Table(title="fastmvs quality benchmark", title_justify="left")
        for i, h in enumerate(header):
            t.add_column(h, justify="right" if i >= 2 else "left")
        for r in body:
            if r is None:
                t.add_section()
            else:
                t.add_row(*r)
        Console(width=max(120, 40 + 34 * len(weights))).print(t)
    return "\n".join(md) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", nargs="+", type=Path, default=None,
                    help="weights files to compare (default: the official checkpoint, and weights/fastmvsnet.safetensors "
                         "when it exists)")
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "bench_quality", help="cache and results folder")
    ap.add_argument("--full", action="store_true", help="DTU scan65 at 1280x960 / D=96 (default 640x448 / D=48)")
    ap.add_argument("--scenes", nargs="+", default=None, help="only these scenes (names as in the table)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    ap.add_argument("--force", action="store_true", help="recompute the scores (depth maps stay cached)")
    ap.add_argument("--plain", action="store_true", help="plain-text table instead of rich")
    ap.add_argument("--json", type=Path, default=None, help="results JSON (default OUT/results.json; with --full "
                    "OUT/results_full.json and OUT/table_full.md)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)

    paths = args.weights
    if paths is None:
        paths = [OFFICIAL] + ([DEFAULT_WEIGHTS] if DEFAULT_WEIGHTS.is_file() else [])
    weights = weights_entries(paths)
    specs = scene_set(args.full)
    if args.scenes:
        unknown = set(args.scenes) - {s.name for s in specs}
        if unknown:
            raise SystemExit(f"unknown scene(s) {sorted(unknown)}; choose from {[s.name for s in specs]}")
        specs = [s for s in specs if s.name in args.scenes]
    args.out.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict] = {}
    t0 = time.perf_counter()
    for w in weights:
        results[w.label] = {}
        for spec in specs:
            if spec.kind == "real" and not (SHARED / "data" / spec.project).is_dir():
                print(f"skipping {spec.name}: {SHARED / 'data' / spec.project} missing")
                continue
            t = time.perf_counter()
            r = run_scene(spec, w, args.out, device, args.force)
            results[w.label][spec.name] = r
            print(f"{w.label} {spec.name}: {'cached' if r.get('cached') else f'{time.perf_counter() - t:.0f} s'}",
                  flush=True)
        w.model = None  # free memory before the next weights
    md = print_table(specs, weights, results, args.plain)
    print(f"total {time.perf_counter() - t0:.0f} s, load average now {_loadavg()}")
    tag = "_full" if args.full else ""
    table_md = args.out / f"table{tag}.md"
    table_md.write_text(md)
    summary = {"weights": [{"label": w.label, "path": str(w.path), "sha256": w.sha} for w in weights],
               "full": args.full, "scenes": [asdict(s) for s in specs], "results": results}
    out_json = args.json or args.out / f"results{tag}.json"
    write_json(out_json, summary)
    print(f"wrote {out_json} and {table_md}")


if __name__ == "__main__":
    main()
