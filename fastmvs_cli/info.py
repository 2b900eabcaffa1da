"""``fastmvs info``: what a COLMAP project becomes for the network, as tables and as JSON.

The JSON report (``views`` is the part scripts rely on)::

    {"project": ..., "model": ..., "images": ..., "workspace": ..., "undistorted": false, "undistort_pending": false,
     "cameras": [{"camera_id": 1, "model": "SIMPLE_RADIAL", "width": ..., "height": ..., "params": [...]}],
     "num_images": 49, "num_registered": 49, "unregistered": [],
     "points": {"count": 9335, "mean_track_length": 6.4, "mean_reprojection_error": 0.54},
     "views": [{"image_id": 2, "name": "000000.jpg",
                "camera": {"model": "PINHOLE", "width": 1280, "height": 960, "params": [fx, fy, cx, cy]},
                "sources": [{"image_id": 4, "name": "000001.jpg", "score": 812.4}, ...],
                "depth_min": 436.1, "depth_max": 931.0, "num_depth": 96, "depth_interval": 5.2,
                "depth_origin": "points", "num_points": 1031, "camera_id": 1, "path": "..."}, ...],
     "scene_config": {...}, "view_config": {...}}

``camera`` is the network-ready camera (after undistortion, resizing and cropping). Info writes
nothing into the project: for distorted cameras it computes the cameras pycolmap's undistortion
will give (``undistort_pending``: the images are not written yet; ``path`` is where they will be).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fastmvs_cli.config import SceneConfig, ViewConfig, to_dict
from fastmvs_cli.scene import Scene, load_scene, verify_images
from fastmvs_cli.views import ViewPlan, plan_view, plan_views


#: Cameras listed in the table (the JSON has all).
MAX_CAMERA_ROWS = 12


def _r(x: float, nd: int = 4) -> float:
    return float(round(float(x), nd))


def plan_dict(plan: ViewPlan) -> dict:
    """One view of the report."""
    v, d = plan.ref, plan.depth
    return {
        "image_id": v.image_id,
        "name": v.name,
        "camera": {"model": v.camera.model, "width": v.camera.width, "height": v.camera.height,
                   "params": [float(p) for p in v.camera.params]},
        "sources": [{"image_id": s.image_id, "name": s.name, "score": _r(sc, 3), "turn_deg": 90 * q}
                    for (s, sc), q in zip(plan.sources, plan.view_quarters[1:])],
        "depth_min": float(d.depth_min),
        "depth_max": float(d.depth_max),
        "num_depth": int(d.num_depth),
        "depth_interval": float(d.depth_interval),
        "depth_origin": d.origin,
        "depth_sampling": d.sampling,  # 'linear' or 'inverse' (planes even in 1/depth; ViewConfig.depth_sampling)
        # sparse points far apart from the rest (views.trim_tails): [near, far] left out of the range or kept in it
        "depth_tails": {"left_out": [int(d.tails[0]), int(d.tails[1])], "kept": [int(d.tails[2]), int(d.tails[3])]},
        "turn_deg": 90 * (plan.quarters % 4),  # clockwise, before the network (fastmvs_cli.orientation)
        "num_points": int(len(v.point3D_ids)),
        "camera_id": v.camera_id,
        "path": str(v.path),
    }


def scene_report(scene: Scene, plans: list[ViewPlan], view_config: ViewConfig = ViewConfig()) -> dict:
    """The info report of a scene and its view plans (JSON-ready)."""
    n = len(scene.point_ids)
    return {
        "project": str(scene.project),
        "model": str(scene.model_path),
        "images": str(scene.images_dir),
        "workspace": str(scene.workspace),
        "undistorted": bool(scene.undistorted),
        "undistort_pending": bool(scene.undistort_pending),
        "cameras": [{"camera_id": c.camera_id, "model": c.model, "width": c.width, "height": c.height,
                     "params": [float(p) for p in c.params]} for c in sorted(scene.cameras.values(), key=lambda c: c.camera_id)],
        "num_images": len(scene.views) + len(scene.unregistered),
        "num_registered": len(scene.views),
        "unregistered": list(scene.unregistered),
        "points": {
            "count": n,
            "mean_track_length": _r(np.mean(scene.track_length), 3) if n and scene.track_length is not None else 0.0,
            "mean_reprojection_error": _r(np.mean(scene.points_error), 4) if n and scene.points_error is not None else 0.0,
        },
        "views": [plan_dict(p) for p in plans],
        "scene_config": to_dict(scene.config),
        "view_config": to_dict(view_config),
    }


def run_info(project: Path, images: Path | None = None, workspace: Path | None = None,
             scene_config: SceneConfig = SceneConfig(), view_config: ViewConfig = ViewConfig(),
             views: list[str] | None = None, sources: list[str] | None = None,
             check_images: bool = True) -> tuple[Scene, dict]:
    """Read the project, plan its views (or only ``views``) and build the report. Writes nothing:
    distorted cameras get the pinhole cameras pycolmap's undistortion will give them (the images are
    undistorted by ``depth`` / ``reconstruct``, or reused from an earlier run)."""
    scene = load_scene(project, images, workspace, scene_config, write=False)
    if check_images:
        verify_images(scene)
    if views:
        plans = [plan_view(scene, k, view_config, sources=sources, allow_no_sources=True) for k in views]
    else:
        plans = plan_views(scene, view_config, allow_no_sources=True)
    return scene, scene_report(scene, plans, view_config)


def render(report: dict) -> list:
    """Rich renderables of the report: summary, cameras, and one row per view."""
    from rich.table import Table

    out = []
    summary = Table(title="Project", show_header=False, box=None)
    summary.add_row("model", report["model"])
    summary.add_row("images", f"{report['images']}  ({report['num_registered']} registered of {report['num_images']})")
    pts = report["points"]
    summary.add_row("points", f"{pts['count']}  (mean track {pts['mean_track_length']:.2f}, "
                              f"reprojection error {pts['mean_reprojection_error']:.3f} px)")
    summary.add_row("workspace", report["workspace"])
    if report.get("undistort_pending"):
        summary.add_row("undistorted", "cameras as pycolmap's undistortion makes them; the images are undistorted "
                                       "into the workspace by depth/reconstruct (info writes nothing)")
    elif report["undistorted"]:
        summary.add_row("undistorted", "yes: images undistorted by pycolmap into the workspace")
    if report["unregistered"]:
        names = report["unregistered"]
        summary.add_row("unregistered", ", ".join(names[:6]) + (f" (+{len(names) - 6})" if len(names) > 6 else ""))
    out.append(summary)

    cams = Table(title="Cameras (as in the model)")
    for c in ("id", "model", "size", "params"):
        cams.add_column(c)
    shown = report["cameras"][:MAX_CAMERA_ROWS]
    for c in shown:
        cams.add_row(str(c["camera_id"]), c["model"], f"{c['width']}x{c['height']}",
                     ", ".join(f"{p:.6g}" for p in c["params"]))
    if len(report["cameras"]) > len(shown):
        cams.add_row("...", f"+{len(report['cameras']) - len(shown)} more", "", "(all of them in --json)")
    out.append(cams)

    views = Table(title="Views (network-ready cameras; depth range with D hypotheses)")
    views.add_column("id", justify="right")
    views.add_column("name", no_wrap=True)
    views.add_column("size", justify="right", no_wrap=True)
    views.add_column("points", justify="right")
    views.add_column("sources:score", min_width=16)
    views.add_column("depth range", justify="right", no_wrap=True)
    views.add_column("turn", justify="right")
    for v in report["views"]:
        cam = v["camera"]
        src = ", ".join(f"{s['name']}:{s['score']:.0f}" + (" +180°" if s["turn_deg"] != v["turn_deg"] else "")
                        for s in v["sources"]) or "[red]none[/]"
        origin = "" if v["depth_origin"] == "points" else f" [yellow]{v['depth_origin']}[/]"
        origin += " 1/d" if v.get("depth_sampling") == "inverse" else ""
        origin += _tails_note(v.get("depth_tails"))
        views.add_row(str(v["image_id"]), v["name"], f"{cam['width']}x{cam['height']}",
                      str(v["num_points"]), src,
                      f"{v['depth_min']:.4g}..{v['depth_max']:.4g} /{v['num_depth']}{origin}",
                      f"{v['turn_deg']}°" if v["turn_deg"] else "")
    out.append(views)
    return out


def _tails_note(t: dict | None) -> str:
    """' (22 far left out)', ' (97 far kept)', ... for the depth-range column; '' when there are none."""
    if not t:
        return ""
    notes = [f"{n} {end} {what}" for what, key in (("left out", "left_out"), ("kept", "kept"))
             for end, n in zip(("near", "far"), t[key]) if n]
    return f" ({', '.join(notes)})" if notes else ""


__all__ = ["run_info", "scene_report", "plan_dict", "render"]
