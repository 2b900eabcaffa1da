"""Peak memory of the depth stage (issue 17): one `fastmvs depth` per point, as a subprocess, on a
synthetic object ring (fastmvs_cli.synthetic, 6 views) whose images are the network input size; the peak resident set size of
that process (resource.getrusage(RUSAGE_CHILDREN).ru_maxrss in a small wrapper process per run, so
each run's peak is its own). The peak minus that of the smallest run is what the depth stage added. The fit of
fastmvs_cli.depth.depth_memory_bytes comes from these numbers (docs/measurements.md).

    python bench/depth_memory.py [--sizes 256x192,512x384] [--depths 16,48] [--sources 2,4]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from fastmvs_cli.config import DEFAULT_WEIGHTS
from fastmvs_cli.synthetic import make_scene


#: Runs argv[1:] and prints its peak RSS in KiB (Linux ru_maxrss) as the last line.
_WRAP = ("import resource, subprocess, sys; r = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL); "
         "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss); sys.exit(r.returncode)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="128x64,256x192,512x384")
    ap.add_argument("--depths", default="16,48")
    ap.add_argument("--sources", default="2,4")
    a = ap.parse_args()
    fastmvs = Path(sys.executable).parent / "fastmvs"
    env = dict(os.environ, FASTMVS_MEMORY_LIMIT_MB="1000000")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for size in a.sizes.split(","):
            w, h = map(int, size.split("x"))
            proj = Path(tmp) / size
            view = make_scene(proj, kind="object", num_views=6, size=(w, h), seed=0, dense_points=False).names[0]
            for d in map(int, a.depths.split(",")):
                for s in map(int, a.sources.split(",")):
                    res = subprocess.run([sys.executable, "-c", _WRAP, str(fastmvs), "depth", str(proj), "--view", view, "--max-size", str(w),
                                          "--num-depth", str(d), "--num-src", str(s), "--device", "cpu",
                                          "--weights", str(DEFAULT_WEIGHTS), "--output", str(proj / f"ws{d}_{s}")],
                                         capture_output=True, text=True, env=env)
                    assert res.returncode == 0, res.stderr[-2000:]
                    peak = int(res.stdout.strip().splitlines()[-1])
                    rows.append((w, h, d, s, peak))
                    print(f"{w}x{h} D={d} sources={s}: peak RSS {peak / 1024:.0f} MiB", flush=True)


if __name__ == "__main__":
    main()
