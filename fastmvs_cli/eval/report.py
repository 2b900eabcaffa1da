"""The ``fastmvs eval`` report: written as JSON, shown as a table."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from fastmvs_cli.json_io import write_json

REPORT_NAME = "eval.json"


def write_report(report: dict[str, Any], path: Path) -> Path:
    """Write the report as JSON (NaN -> null, threshold keys as '%g' strings), atomically."""
    return write_json(path, report)


def _pct(x: float, digits: int = 1) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{100 * x:.{digits}f} %"


def _num(x: float) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.4g}"


def report_rows(report: dict[str, Any]) -> list[tuple[str, str, str]]:
    """(section, metric, value) rows for a terminal table."""
    rows: list[tuple[str, str, str]] = []
    for key, title in (("depth_vs_gt", "depth vs GT depth"), ("depth_vs_sparse", "depth vs sparse points")):
        s = report.get(key)
        if not s:
            continue
        unit = "pixels" if key == "depth_vs_gt" else "points"
        rows.append((title, f"views / {unit} compared", f"{s['views']} / {s['count']}"))
        rows.append((title, "completeness" if key == "depth_vs_gt" else "points with an estimate", _pct(s["completeness"])))
        rows.append((title, "mean / median abs error", f"{_num(s['mean_abs'])} / {_num(s['median_abs'])}"))
        rows.append((title, "median relative error", _pct(s["median_rel"], 3)))
        for t, v in s["within_rel"].items():
            rows.append((title, f"within {100 * t:g} %", _pct(v)))
        for t, v in s["within_abs"].items():
            rows.append((title, f"within {t:g} units", _pct(v)))
        if s["within_abs"]:
            rows.append((title, f"off by > {max(s['within_abs']):g} units", _pct(s["beyond_abs"])))
    c = report.get("cloud_vs_gt")
    if c:
        t = "cloud vs GT"
        rows.append((t, "points (pred / GT)", f"{c['pred_points']} / {c['gt_points']}"))
        rows.append((t, "accuracy mean / median", f"{_num(c['accuracy_mean'])} / {_num(c['accuracy_median'])}"))
        rows.append((t, "completeness mean / median", f"{_num(c['completeness_mean'])} / {_num(c['completeness_median'])}"))
        for th in c["fscore"]:
            rows.append((t, f"P / R / F @ {th:g}",
                         f"{_pct(c['precision'][th])} / {_pct(c['recall'][th])} / {_pct(c['fscore'][th])}"))
        r = c.get("relative", {})
        for th in r.get("fscore", {}):
            rows.append((t, f"P / R / F @ {100 * th:g} % of the camera distance",
                         f"{_pct(r['precision'][th])} / {_pct(r['recall'][th])} / {_pct(r['fscore'][th])}"))
    c = report.get("cloud_vs_sparse")
    if c:
        t = "cloud vs sparse points"
        rows.append((t, "sparse points / cloud points", f"{c['sparse_points']} / {c['pred_points']}"))
        rows.append((t, "distance mean / median", f"{_num(c['mean'])} / {_num(c['median'])}"))
        for th, v in c["recall"].items():
            rows.append((t, f"recall @ {th:g}", _pct(v)))
        for th, v in c.get("recall_rel", {}).items():
            rows.append((t, f"recall @ {100 * th:g} % of the camera distance", _pct(v)))
    return rows


__all__ = ["REPORT_NAME", "write_report", "report_rows"]
