"""Scene adaptation benchmark (not a test): ``fastmvs reconstruct --adapt`` against the base weights on
every real scene in ../shared/data, the table of issue 20; on request also on bench_cloud's
synthetic kinds (rendered into OUT/scenes/), scored against their exact ground truth.

    python bench/bench_adapt.py --out runs/bench_adapt                      # both weights, every real scene
    python bench/bench_adapt.py --scenes lund_door --weights ours --minutes 4
    python bench/bench_adapt.py --scenes syn_table syn_room syn_lowtex --weights ours --out runs/bench_adapt_syn

For each scene and weights (ours: the shipped weights/; official: ../shared's checkpoint) it runs
what a user runs, the installed ``fastmvs`` as a subprocess: ``reconstruct SCENE -o WS --max-size
640 --device cpu`` with and without ``--adapt`` (every other setting at its default), then ``fastmvs
eval`` (DTU with ``--thresholds 1,2,10``, in mm, inside its masks). Columns: the share of sparse
points (track >= 3) whose depth is within 1 %, DTU also the median error and the share beyond 10
mm; the fused cloud by bench_cloud's real-scene score (share of sparse points with a cloud point
within 0.5 % of their depth, DTU mask recall at 1 mm); the adapt stage's seconds, steps and decision
(WS/adapt/adapt.json); reconstruct's wall time and peak RSS (its process's, os.wait4). Workspaces
are kept under --out: a rerun only scores (reconstruct skips finished work, adapt reuses its
record). Writes OUT/results.json and OUT/table.md. Synthetic kinds:
the share of pixels whose depth is within 1 % of the exact depth (eval's depth_vs_gt) and the fused
cloud's F-score at 0.5 % of the median depth (bench_cloud's synthetic score).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench_cloud import OFFICIAL, SCENES, Truth, project_dir
from fastmvs_cli.eval.cloud import read_points
from fastmvs_cli.json_io import write_json
from fastmvs_cli.scene import load_scene
from fastmvs_cli.config import AdaptConfig, SceneConfig

REAL = [s for s in SCENES if not s.synthetic]
FASTMVS = shutil.which("fastmvs") or str(Path(sys.executable).with_name("fastmvs"))


def run(cmd: list[str]) -> tuple[float, float]:
    """Run a fastmvs command (output kept out of the table) -> (seconds, its peak RSS in GB: the
    process's own, from os.wait4, which subprocess.run does not give); a failure stops the bench."""
    t = time.perf_counter()
    with tempfile.TemporaryFile("w+") as out:
        p = subprocess.Popen([FASTMVS, *cmd], stdout=out, stderr=subprocess.STDOUT, text=True)
        _, status, usage = os.wait4(p.pid, 0)
        p.returncode = os.waitstatus_to_exitcode(status)
        if p.returncode:
            out.seek(0)
            sys.exit(f"{' '.join(cmd)} failed ({p.returncode}):\n{out.read()[-4000:]}")
    return time.perf_counter() - t, usage.ru_maxrss / 2 ** 20  # ru_maxrss: KiB on Linux


def one(spec, label: str, weights: Path | None, adapt: bool, a) -> dict:
    project = project_dir(spec, a.out)
    ws = a.out / label / ("adapt" if adapt else "base") / spec.name
    cmd = ["reconstruct", str(project), "-o", str(ws), "--max-size", str(a.max_size), "--device", "cpu"]
    if weights is not None:
        cmd += ["--weights", str(weights)]
    if adapt:
        cmd += ["--adapt", "--adapt-minutes", str(a.minutes), "--adapt-choice-with", a.choice_with]
    seconds, peak_gb = run(cmd)
    ev = ["eval", str(project), "-o", str(ws)]
    if spec.name == "dtu_scan65":
        ev += ["--thresholds", "1,2,10"]
    run(ev)
    report = json.loads((ws / "eval.json").read_text())
    s = report["depth_vs_sparse"]
    row = {"within_1%": 100 * s["within_rel"]["0.01"], "median_abs": s["median_abs"],
           "beyond_abs": 100 * s["beyond_abs"] if s["within_abs"] else None, "reconstruct_s": seconds,
           "peak_rss_gb": peak_gb}
    if spec.synthetic:  # the exact depth instead of the sparse points
        row["within_1%"] = 100 * report["depth_vs_gt"]["within_rel"]["0.01"]
    scene = load_scene(project, workspace=ws, config=SceneConfig())
    row.update(Truth(spec, scene, project).score(read_points(ws / "fused.ply")))
    record = ws / "adapt" / "adapt.json"
    if adapt and record.is_file():
        r = json.loads(record.read_text())
        row.update(adapt_s=r.get("seconds"), steps=r.get("steps"), result=r.get("result"),
                   held_out=r.get("held_out"))
    return row


def cell(r: dict | None, dtu: bool) -> str:
    if not r:
        return "-"
    s = f"{r['within_1%']:.1f} %"
    if dtu:
        s += f" ({r['median_abs']:.3f} mm, {r['beyond_abs']:.2f} %)"
    return s


def cloud_cell(r: dict | None, dtu: bool) -> str:
    if not r:
        return "-"
    if "F@0.5%" in r:  # synthetic
        return f"{r['F@0.5%']:.1f}"
    s = f"{r['cover@0.5%']:.1f} %"
    if dtu and "mask_R@1mm" in r:
        s += f" / R@1mm {r['mask_R@1mm']:.1f} %"
    return s


def adapt_cell(r: dict | None) -> str:
    if not r or r.get("steps") is None:
        return "-"
    kept = "adapted" if r.get("result") == "adapted" else "base kept"
    return f"{r['adapt_s'] / 60:.1f} min, {r['steps']} steps, {kept}"


def run_cell(r: dict | None, dtu: bool) -> str:
    """reconstruct's wall minutes and peak RSS (a rerun that found the work done: its own)."""
    if not r or r.get("peak_rss_gb") is None:
        return "-"
    return f"{r['reconstruct_s'] / 60:.1f} min, {r['peak_rss_gb']:.2f} GB"


def table(results: dict) -> str:
    cols = [("ours", "base"), ("ours", "adapt"), ("official", "base"), ("official", "adapt")]
    head = "| scene | " + " | ".join(f"{w} {'--adapt' if m == 'adapt' else ''}".strip() for w, m in cols)
    lines = [head + " | adapt stage (ours / official) |", "|" + " --- |" * 6]
    for parts, fn in ((("depth within 1 %", "exact depth within 1 %"), cell),
                      (("cloud cover@0.5 %", "cloud F-score@0.5 %"), cloud_cell),
                      (("reconstruct: wall, peak RSS",) * 2, run_cell)):
        for spec in SCENES:
            part = parts[spec.synthetic]
            rs = [results.get(w, {}).get(m, {}).get(spec.name) for w, m in cols]
            if not any(rs):
                continue
            dtu = spec.name == "dtu_scan65"
            extra = (f"{adapt_cell(rs[1])} / {adapt_cell(rs[3])}" if fn is cell else "")
            lines.append(f"| {spec.name}, {part} | " + " | ".join(fn(r, dtu) for r in rs) + f" | {extra} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", nargs="*", default=[s.name for s in REAL],
                    help="default: the real scenes; bench_cloud's synthetic kinds (syn_*) too by name")
    ap.add_argument("--weights", nargs="*", default=["ours", "official"])
    ap.add_argument("--modes", nargs="*", default=["base", "adapt"])
    ap.add_argument("--minutes", type=float, default=AdaptConfig.minutes, help="--adapt-minutes")
    ap.add_argument("--choice-with", default=AdaptConfig.choice_with, help="--adapt-choice-with")
    ap.add_argument("--max-size", type=int, default=640)
    ap.add_argument("--out", type=Path, default=Path("runs/bench_adapt"))
    a = ap.parse_args(argv)
    results_path = a.out / "results.json"
    results = json.loads(results_path.read_text()) if results_path.is_file() else {}
    for label in a.weights:
        weights = None if label == "ours" else (OFFICIAL if label == "official" else Path(label))
        for spec in [s for s in SCENES if s.name in a.scenes]:
            for mode in a.modes:
                row = one(spec, label, weights, mode == "adapt", a)
                results.setdefault(label, {}).setdefault(mode, {})[spec.name] = row
                print(label, mode, spec.name, json.dumps({k: (round(v, 4) if isinstance(v, float) else v)
                                                          for k, v in row.items()}), flush=True)
                a.out.mkdir(parents=True, exist_ok=True)
                write_json(results_path, results)
    (a.out / "table.md").write_text(table(results))
    print(table(results))


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
