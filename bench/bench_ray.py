"""Scaling of the Ray backend (issue 19.7; not a test): a synthetic project reconstructed locally and
with `--ray local` on 1 and 2 CPU actors: wall seconds per stage, peak memory of the driver, of each
depth actor and of Ray's own processes, and bytes through the object store per view.

Each configuration runs in a fresh process (this script with ``child``), whose process tree is
sampled every 0.2 s for RSS (psutil). Images go through the object store (``images="ship"``: the
no-shared-file-system case), so the bytes per view are the worst case.

    nice -n 10 python bench/bench_ray.py --views 200 --max-size 320 [--out /tmp/bench_ray] [--runs local,ray1,ray2]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path


def child(mode: str, project: Path, ws: Path, max_size: int, num_depth: int) -> None:
    """One reconstruct run (mode: local, ray1, ray2); prints its result as JSON."""
    from fastmvs_cli.config import FuseConfig, NetworkConfig, RayConfig, ReconstructConfig, SceneConfig, ViewConfig
    from fastmvs_cli.reconstruct import run_reconstruct

    rc = RayConfig()
    if mode != "local":
        actors = int(mode[3:])  # one core per actor: 2 threads for 1, 1 thread each for 2
        rc = RayConfig(address="local", actors=actors, threads=max(1, 2 // actors), local_cpus=2, images="ship",
                       object_store_mb=512)
    import threading

    import psutil

    me, stage, peaks, done = psutil.Process(), ["scene"], {}, threading.Event()

    def status_mb() -> dict:
        """RssAnon (the process's own heap and arrays) and RssShmem (shared memory it has touched:
        the object store's pages) from /proc/self/status, MiB."""
        out = {}
        for line in Path("/proc/self/status").read_text().splitlines():
            key, _, value = line.partition(":")
            if key in ("RssAnon", "RssShmem"):
                out[key] = int(value.split()[0]) / 1024
        return out

    def watch() -> None:     # the driver's peak RSS, USS, RssAnon and RssShmem per stage, and USS / RssAnon at its start
        while not done.is_set():
            m, st = me.memory_full_info(), status_mb()
            p = peaks.setdefault(stage[0], {"rss": 0.0, "uss": 0.0, "anon": 0.0, "shmem": 0.0,
                                            "uss_at_start": m.uss / 2**20, "anon_at_start": st.get("RssAnon", 0.0)})
            p["rss"], p["uss"] = max(p["rss"], m.rss / 2**20), max(p["uss"], m.uss / 2**20)
            p["anon"], p["shmem"] = max(p["anon"], st.get("RssAnon", 0.0)), max(p["shmem"], st.get("RssShmem", 0.0))
            time.sleep(0.1)

    threading.Thread(target=watch, daemon=True).start()
    t0 = time.perf_counter()
    res = run_reconstruct(project, workspace=ws, scene_config=SceneConfig(max_size=max_size),
                          view_config=ViewConfig(num_depth=num_depth), network=NetworkConfig(device="cpu"),
                          fuse_config=FuseConfig(), config=ReconstructConfig(overwrite=True), ray_config=rc,
                          progress=lambda st, *a: stage.__setitem__(0, st))
    done.set()
    print(json.dumps({"wall": time.perf_counter() - t0, "seconds": res.seconds, "views": res.views,
                      "points": res.points, "cache": res.feature_cache, "ray": res.ray, "driver_stages_mb": peaks}))


def sample(proc: subprocess.Popen) -> dict:
    """Peak RSS (MiB) of the driver, of each kind of descendant, until ``proc`` ends."""
    import psutil

    root = psutil.Process(proc.pid)
    peak = {"driver": 0.0, "depth actor (each)": 0.0, "task workers (sum)": 0.0, "ray processes (sum)": 0.0,
            "all (sum)": 0.0}
    while proc.poll() is None:
        try:
            now = {"driver": root.memory_info().rss, "depth actor (each)": 0, "task workers (sum)": 0,
                   "ray processes (sum)": 0}
            for p in root.children(recursive=True):
                try:
                    cmd, rss = " ".join(p.cmdline()), p.memory_info().rss
                except psutil.Error:
                    continue
                if "DepthWorker" in cmd:
                    now["depth actor (each)"] = max(now["depth actor (each)"], rss)
                elif cmd.startswith("ray::"):
                    now["task workers (sum)"] += rss
                else:
                    now["ray processes (sum)"] += rss
            now["all (sum)"] = now["driver"] + now["task workers (sum)"] + now["ray processes (sum)"]
            for k, v in now.items():
                peak[k] = max(peak[k], v / 2**20)
        except psutil.Error:
            pass
        time.sleep(0.2)
    return peak


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=200)
    ap.add_argument("--max-size", type=int, default=320)
    ap.add_argument("--num-depth", type=int, default=48)
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_ray"))
    ap.add_argument("--runs", default="local,ray1,ray2")
    args = ap.parse_args()
    from fastmvs_cli.synthetic import make_scene

    project = args.out / f"object{args.views}"
    if not (project / "sparse").is_dir():
        t = time.perf_counter()
        make_scene(project, kind="object", num_views=args.views, size=(args.max_size, args.max_size * 4 // 5), seed=0)
        print(f"rendered {args.views} views in {time.perf_counter() - t:.0f} s", flush=True)
    rows = {}
    for mode in args.runs.split(","):
        cmd = [sys.executable, __file__, "child", mode, str(project), str(args.out / f"ws_{mode}"),
               str(args.max_size), str(args.num_depth)]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
        peak = sample(proc)
        out = proc.stdout.read().strip().splitlines()
        if proc.returncode:
            raise SystemExit(f"{mode} failed ({proc.returncode})")
        rows[mode] = {**json.loads(out[-1]), "peak_mb": peak}
        print(mode, json.dumps(rows[mode]), flush=True)
    plys = {m: (args.out / f"ws_{m}" / "fused.ply").read_bytes() for m in rows}
    print("PLY identical to local:", {m: plys[m] == plys.get("local") for m in rows})
    (args.out / "bench_ray.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "child":
        child(sys.argv[2], Path(sys.argv[3]), Path(sys.argv[4]), int(sys.argv[5]), int(sys.argv[6]))
    else:
        main()
