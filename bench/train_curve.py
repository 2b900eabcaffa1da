"""Summarise a training log (OUT/train_log.jsonl) for the model card: loss at milestones.

    python bench/train_curve.py runs/train_v1/train_log.jsonl [--points 12] [--window 100]

Each row averages the ``--window`` steps before it (the log holds averages over log_every steps).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def read_log(path: Path) -> tuple[list[dict], list[dict]]:
    rows, events = [], []
    for line in Path(path).read_text().splitlines():
        r = json.loads(line)
        (events if "event" in r else rows).append(r)
    return rows, events


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("log", type=Path)
    ap.add_argument("--points", type=int, default=12)
    ap.add_argument("--window", type=int, default=100)
    args = ap.parse_args()
    rows, events = read_log(args.log)
    # a resumed run may repeat steps after its last checkpoint: keep the latest record of each step
    by_step = {}
    for r in rows:
        by_step[r["step"]] = r
    rows = [by_step[s] for s in sorted(by_step)]
    if not rows:
        raise SystemExit(f"{args.log}: no step records")
    last = rows[-1]["step"]
    marks = sorted({max(1, round(last * (i + 1) / args.points)) for i in range(args.points)})
    print("| step | samples | train time (min) | stage | lr | loss | prop (intervals) | refined (intervals) | s/step |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    shown = set()
    for m in marks:
        win = [r for r in rows if m - args.window < r["step"] <= m]
        if not win or win[-1]["step"] in shown:
            continue
        shown.add(win[-1]["step"])
        avg = lambda k: sum(r.get(k, 0.0) for r in win if k in r) / max(1, sum(k in r for r in win))
        r = win[-1]
        ref = f"{avg('refined'):.3f}" if any("refined" in x for x in win) else "-"
        print(f"| {r['step']} | {r['samples']} | {r['wall_s'] / 60:.1f} | {r['stage']} | {r['lr']:.2e} | "
              f"{avg('loss'):.3f} | {avg('prop'):.3f} | {ref} | {avg('step_s'):.2f} |")
    resumes = [e for e in events if e["event"] == "resume"]
    print(f"\n{last} steps, {rows[-1]['samples']} samples, {rows[-1]['wall_s'] / 3600:.2f} h of training, "
          f"{len(resumes)} resumes")


if __name__ == "__main__":
    main()
