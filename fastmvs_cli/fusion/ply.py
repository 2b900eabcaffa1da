"""Binary PLY files of fused clouds."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fastmvs_cli.depth_io import atomic_file
from fastmvs_cli.errors import FusionError
from fastmvs_cli.fusion.cloud import PLY_PROPERTIES, VERTEX, FusedCloud


def ply_header(path: Path) -> tuple[str, int, list[str]]:
    """(format, vertex count, vertex property names) of a PLY file's header."""
    with open(path, "rb") as fh:
        if fh.readline().strip() != b"ply":
            raise FusionError(f"{path}: not a PLY file")
        fmt, count, props, in_vertex = "", 0, [], False
        for raw in fh:
            line = raw.decode("ascii", "replace").split()
            if not line:
                continue
            if line[0] == "format":
                fmt = line[1]
            elif line[0] == "element":
                in_vertex = line[1] == "vertex"
                if in_vertex:
                    count = int(line[2])
            elif line[0] == "property" and in_vertex:
                props.append(line[-1])
            elif line[0] == "end_header":
                break
    return fmt, count, props


def ply_header_bytes(count: int) -> bytes:
    """The header of a fused cloud's PLY with ``count`` :data:`VERTEX` records behind it."""
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {count}"]
    header += [f"property float {k}" for k in PLY_PROPERTIES[:6]] + [f"property uchar {k}" for k in PLY_PROPERTIES[6:]]
    return ("\n".join(header + ["end_header"]) + "\n").encode("ascii")


def write_ply(path: Path, cloud: FusedCloud) -> Path:
    """Binary little-endian PLY with x y z nx ny nz (float) red green blue (uchar), atomically: the
    cloud's :data:`VERTEX` records are the file's vertex bytes, written in one call (open3d's
    writer converts every point to double and back, several times slower; tests read it with open3d)."""
    path = Path(path)
    with atomic_file(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(ply_header_bytes(cloud.num_points))
            np.ascontiguousarray(cloud.vertices, VERTEX).tofile(fh)
    return path
