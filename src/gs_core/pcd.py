"""The map as a PCD point cloud (PCL's format, version 0.7, binary), for tools that take
point clouds rather than Gaussians: x y z, rgb packed into a float as PCL does, and the
opacity. Opacity below `min_opacity` is left out: a nearly transparent Gaussian is no surface."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .durable import atomic_write

PCD_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4"), ("opacity", "<f4")])


def write_pcd(path: str | Path, means: np.ndarray, colors: np.ndarray, opacities: np.ndarray,
              min_opacity: float = 0.0) -> int:
    """Write the points; returns how many were written."""
    keep = (np.asarray(opacities) >= min_opacity) & np.isfinite(means).all(axis=1)
    n = int(keep.sum())
    points = np.zeros(n, dtype=PCD_DTYPE)
    for axis, name in enumerate("xyz"):
        points[name] = means[keep, axis]
    rgb8 = (np.clip(colors[keep], 0.0, 1.0) * 255.0 + 0.5).astype(np.uint32)
    points["rgb"] = ((rgb8[:, 0] << 16) | (rgb8[:, 1] << 8) | rgb8[:, 2]).astype(np.uint32).view(np.float32)
    points["opacity"] = np.asarray(opacities)[keep]
    header = ("# .PCD v0.7 - Point Cloud Data file format (rigsplat Gaussian centres)\n"
              "VERSION 0.7\nFIELDS x y z rgb opacity\nSIZE 4 4 4 4 4\nTYPE F F F F F\nCOUNT 1 1 1 1 1\n"
              f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n")
    atomic_write(path, lambda handle: (handle.write(header.encode("ascii")), handle.write(points.tobytes())))
    return n


def read_pcd(path: str | Path) -> np.ndarray:
    """The points of a file write_pcd wrote (structured, PCD_DTYPE); ValueError for any other."""
    data = Path(path).read_bytes()
    end = data.find(b"DATA binary\n")
    if not data.startswith(b"# .PCD v0.7") or end < 0:
        raise ValueError(f"{path}: not a binary PCD 0.7 file")
    header = dict(line.split(" ", 1) for line in data[:end].decode("ascii").splitlines()[1:])
    if header.get("FIELDS") != " ".join(PCD_DTYPE.names):
        raise ValueError(f"{path}: fields {header.get('FIELDS')!r}, expected {' '.join(PCD_DTYPE.names)!r}")
    n = int(header["POINTS"])
    body = data[end + len(b"DATA binary\n"):]
    if len(body) != n * PCD_DTYPE.itemsize:
        raise ValueError(f"{path}: {len(body)} bytes of data for {n} points")
    return np.frombuffer(body, dtype=PCD_DTYPE)
