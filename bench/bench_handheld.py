"""A hand-held capture with far background (issue 16.2's 71-view scene, which is not in ../shared):
a measurement, not a test.

    python bench/bench_handheld.py --out /tmp/fastmvs_handheld                      # ours, this checkout
    python bench/bench_handheld.py --weights ours official --before /path/to/old/checkout

The scene: make_scene's object kind, 71 portrait views of 720x1280 (the issue's size), 5 degrees
apart around the object at 5-15 degrees of elevation, a textured wall and floor 4 camera distances
out (``backdrop``): each view sees the floor from just in front of the camera to the wall, so its
sparse points span about 2-27 units (far/near 10-15), as a walk around an object in a room.
Seed 9,100,011 (not used elsewhere). For each weights and checkout it runs what a user runs: the
``fastmvs reconstruct PROJECT -o WS --device cpu`` of that checkout (``python -m fastmvs_cli`` with
it first on PYTHONPATH; every setting at its default), then this checkout's ``fastmvs eval``, and
prints the share of sparse points (track >= 3) within 1 % of their depth, the share of pixels
within 1 % of the exact GT depth, the fused cloud's F-score at 1 % of each point's camera distance,
the views' worst and median share, and the five widest ranges. Workspaces stay under --out (a rerun
of reconstruct skips finished views).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from bench_cloud import OFFICIAL, REPO
SCENE = dict(kind="object", num_views=71, size=(720, 1280), seed=9_100_011, backdrop=4.0, elevation_deg=(5.0, 15.0),
             view_step_deg=5.0)


def fastmvs(checkout: Path, cwd: Path, *args) -> None:
    """``python -m fastmvs_cli ARGS`` with ``checkout`` first on the path, run in ``cwd`` (``-m`` puts
    the working folder before PYTHONPATH: never a checkout's); a failure stops the bench."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(checkout), os.environ.get("PYTHONPATH", "")]))
    p = subprocess.run([sys.executable, "-m", "fastmvs_cli", *map(str, args)], capture_output=True, text=True, env=env,
                       cwd=cwd)
    if p.returncode:
        sys.exit(f"{' '.join(map(str, args))} failed ({p.returncode}):\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}")


def scores(ws: Path) -> dict:
    """Pooled and per-view figures of ``ws/eval.json`` and each view's range (``ws/depth/*_cam.txt``)."""
    from fastmvs_cli.depth_io import read_cam_txt

    d = json.loads((ws / "eval.json").read_text())
    sparse, gt = d["depth_vs_sparse"], d["depth_vs_gt"]
    views = {}
    for name, r in sparse["per_view"].items():
        cam = read_cam_txt(ws / "depth" / f"{name.rsplit('.', 1)[0]}_cam.txt")
        views[name] = dict(sparse=100 * r["within_rel"]["0.01"], gt=100 * gt["per_view"][name]["within_rel"]["0.01"],
                           near=cam.depth_min, far=cam.depth_max)
    return dict(sparse=100 * sparse["within_rel"]["0.01"], gt=100 * gt["within_rel"]["0.01"],
                cloud_f=100 * d["cloud_vs_gt"]["relative"]["fscore"]["0.01"], views=views)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/fastmvs_handheld"))
    ap.add_argument("--weights", nargs="+", default=["ours"], help="ours and/or official")
    ap.add_argument("--before", type=Path, help="another checkout to compare (run from its own code)")
    a = ap.parse_args(argv)
    from fastmvs_cli.synthetic import make_scene

    a.out = a.out.resolve()
    a.out.mkdir(parents=True, exist_ok=True)
    proj = a.out / "proj"
    if not (proj / "sparse").is_dir():
        make_scene(proj, **SCENE)
    runs = [("now", REPO)] + ([("before", a.before.resolve())] if a.before else [])
    results = {}
    for w in a.weights:
        extra = ["--weights", OFFICIAL] if w == "official" else []
        for label, checkout in runs:
            ws = a.out / f"{w}_{label}"
            fastmvs(checkout, a.out, "reconstruct", proj, "-o", ws, "--device", "cpu", *extra)
            fastmvs(REPO, a.out, "eval", proj, "-o", ws)
            results[(w, label)] = r = scores(ws)
            per = np.array([v["sparse"] for v in r["views"].values()])
            print(f"{w} {label}: sparse within 1 % {r['sparse']:.1f} %, GT pixels within 1 % {r['gt']:.1f} %, "
                  f"cloud F@1 % of the distance {r['cloud_f']:.1f}; views: worst {per.min():.1f}, median "
                  f"{np.median(per):.1f} %", flush=True)
        if a.before:
            now, old = results[(w, "now")]["views"], results[(w, "before")]["views"]
            widest = sorted(old, key=lambda n: -old[n]["far"] / old[n]["near"])[:5]
            better = sum(now[n]["sparse"] > old[n]["sparse"] for n in now)
            worse = sum(now[n]["sparse"] < old[n]["sparse"] for n in now)
            print(f"{w}: views better / worse now (sparse within 1 %): {better} / {worse} of {len(now)}")
            for n in widest:
                o, v = old[n], now[n]
                print(f"  {n}: range {o['near']:.3g}-{o['far']:.3g} (far/near {o['far'] / o['near']:.1f}) -> "
                      f"{v['near']:.3g}-{v['far']:.3g}; sparse {o['sparse']:.1f} -> {v['sparse']:.1f} %, "
                      f"GT pixels {o['gt']:.1f} -> {v['gt']:.1f} %")


if __name__ == "__main__":
    main()
