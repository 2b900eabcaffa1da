"""Time the synthetic data engine: 20-view 640x512 scenes of each kind (wall and CPU seconds per stage).

    python bench/bench_synthetic.py [--views 20] [--size 640x512] [--kinds object,facade,room] [--repeat 1]

The machine is shared: the 1-minute load average is printed with each result.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from fastmvs_cli.synthetic import make_scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--size", default="640x512")
    ap.add_argument("--kinds", default="object,facade,room")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--options", default="", help="extra make_scene options, e.g. shadows=False,supersample=2")
    args = ap.parse_args()
    w, h = (int(x) for x in args.size.lower().split("x"))
    opts = {}
    for item in filter(None, args.options.split(",")):
        k, v = item.split("=")
        opts[k] = {"True": True, "False": False}.get(v, v if not v.replace(".", "").isdigit() else float(v) if "." in v else int(v))
    with tempfile.TemporaryDirectory() as tmp:
        for kind in args.kinds.split(","):
            for r in range(args.repeat):
                t, c = time.perf_counter(), time.process_time()
                s = make_scene(Path(tmp) / f"{kind}{r}", kind=kind, num_views=args.views, size=(w, h), seed=r, **opts)
                wall, cpu = time.perf_counter() - t, time.process_time() - c
                stages = " ".join(f"{k}={v:.2f}" for k, v in s.timings.items() if k != "total")
                print(f"{kind:7s} seed {r}: {args.views} views {w}x{h}: wall {wall:.2f}s cpu {cpu:.2f}s "
                      f"({len(s.point_ids)} points) [{stages}] load {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
