"""Gaussian maps as PLY files in the standard 3D Gaussian Splatting layout.

Binary little endian, one `vertex` element with x y z, nx ny nz, f_dc_0..2 (SH DC:
colour = 0.5 + C0 * f_dc), opacity (logit), scale_0..2 (log), rot_0..3 (w x y z): what splat
viewers read. Two extra properties carry each Gaussian's anchor: anchor_frame (int) and
anchor_time (double, seconds). Reading accepts exactly this layout and refuses anything else
with a PlyError that names the file.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .durable import atomic_write

SH_C0 = 0.28209479177387814
MAX_HEADER_BYTES = 64 * 1024

_FLOAT_PROPERTIES = ("x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
                     "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3")
_PROPERTIES = tuple((name, "float") for name in _FLOAT_PROPERTIES) + (
    ("anchor_frame", "int"), ("anchor_time", "double"))
_NUMPY_TYPES = {"float": "<f4", "int": "<i4", "double": "<f8"}
_TYPE_ALIASES = {"float32": "float", "int32": "int", "float64": "double"}
VERTEX_DTYPE = np.dtype([(name, _NUMPY_TYPES[kind]) for name, kind in _PROPERTIES])


class PlyError(ValueError):
    """A PLY file that is not a Gaussian map in this layout; the message names the file."""


def write_gaussians(path: str | Path, means: np.ndarray, log_scales: np.ndarray,
                    colors: np.ndarray, opacity_logits: np.ndarray, anchor_frame: np.ndarray,
                    anchor_time: np.ndarray) -> None:
    """Write N isotropic Gaussians: means (N, 3), log_scales (N,), colors (N, 3) in [0, 1]
    nominally, opacity_logits (N,), anchor_frame (N,) integers, anchor_time (N,) seconds."""
    n = len(means)
    frames = np.asarray(anchor_frame)
    if n and (frames.min() < np.iinfo(np.int32).min or frames.max() > np.iinfo(np.int32).max):
        raise PlyError(f"{path}: anchor frame indices do not fit the file's 32-bit field")
    vertices = np.zeros(n, dtype=VERTEX_DTYPE)
    for axis, name in enumerate("xyz"):
        vertices[name] = means[:, axis]
    for channel in range(3):
        vertices[f"f_dc_{channel}"] = (colors[:, channel] - 0.5) / SH_C0
        vertices[f"scale_{channel}"] = log_scales
    vertices["opacity"] = opacity_logits
    vertices["rot_0"] = 1.0
    vertices["anchor_frame"] = frames
    vertices["anchor_time"] = anchor_time
    header = ["ply", "format binary_little_endian 1.0",
              "comment rigsplat isotropic Gaussian map (3DGS layout, SH degree 0)",
              f"element vertex {n}"]
    header += [f"property {kind} {name}" for name, kind in _PROPERTIES]
    header.append("end_header")
    atomic_write(path, lambda handle: (handle.write(("\n".join(header) + "\n").encode("ascii")),
                                       handle.write(vertices.tobytes())))


def _parse_header(path: Path, head: bytes) -> tuple[int, int]:
    """(vertex count, header length in bytes) of a file that starts with `head`."""
    end = head.find(b"\nend_header\n") + 1
    if not head.startswith(b"ply\n") or end <= 0:
        raise PlyError(f"{path}: not a PLY file with a header ending in 'end_header' within "
                       f"the first {MAX_HEADER_BYTES} bytes")
    try:
        lines = head[:end].decode("ascii").split("\n")[1:-1]
    except UnicodeDecodeError as exc:
        raise PlyError(f"{path}: PLY header is not ASCII") from exc
    lines = [line.strip() for line in lines if not line.startswith(("comment", "obj_info"))]
    if not lines or lines[0] != "format binary_little_endian 1.0":
        raise PlyError(f"{path}: expected 'format binary_little_endian 1.0', got "
                       f"{lines[0] if lines else 'no format line'!r}")
    element = lines[1].split() if len(lines) > 1 else []
    if len(element) != 3 or element[:2] != ["element", "vertex"] or not element[2].isdigit():
        raise PlyError(f"{path}: expected 'element vertex <count>' after the format line")
    properties = []
    for line in lines[2:]:
        words = line.split()
        if len(words) != 3 or words[0] != "property":
            raise PlyError(f"{path}: unexpected header line {line!r} (only one vertex element "
                           "with scalar properties is supported)")
        properties.append((words[2], _TYPE_ALIASES.get(words[1], words[1])))
    if tuple(properties) != _PROPERTIES:
        raise PlyError(f"{path}: vertex properties {[name for name, _ in properties]} do not match "
                       f"the Gaussian map layout {[name for name, _ in _PROPERTIES]} "
                       "(with types float..., int anchor_frame, double anchor_time)")
    return int(element[2]), end + len(b"end_header\n")


def read_gaussians(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays write_gaussians took, keyed by its argument names."""
    path = Path(path)
    try:
        with path.open("rb") as handle:
            head = handle.read(MAX_HEADER_BYTES)
            count, header_bytes = _parse_header(path, head)
            data_bytes = path.stat().st_size - header_bytes
            expected = count * VERTEX_DTYPE.itemsize
            if data_bytes < expected:
                raise PlyError(f"{path}: header declares {count} vertices ({expected} bytes) but the "
                               f"file holds {data_bytes} bytes of vertex data (truncated?)")
            if data_bytes > expected:
                raise PlyError(f"{path}: {data_bytes - expected} bytes after the {count} declared "
                               "vertices")
            handle.seek(header_bytes)
            vertices = np.frombuffer(handle.read(expected), dtype=VERTEX_DTYPE, count=count)
    except OSError as exc:
        raise PlyError(f"{path}: cannot read: {exc}") from exc
    log_scales = np.stack([vertices[f"scale_{i}"] for i in range(3)], axis=1)
    numeric = [vertices[name] for name in _FLOAT_PROPERTIES] + [vertices["anchor_time"]]
    if not all(np.isfinite(column).all() for column in numeric):
        raise PlyError(f"{path}: NaN or infinite values in the vertex data")
    if count and not np.allclose(log_scales, log_scales[:, :1], rtol=0.0, atol=1e-5):
        raise PlyError(f"{path}: Gaussians with unequal scale_0..2: this map holds isotropic ones")
    return {
        "means": np.stack([vertices[name] for name in "xyz"], axis=1),
        "log_scales": log_scales[:, 0].copy(),
        "colors": 0.5 + SH_C0 * np.stack([vertices[f"f_dc_{i}"] for i in range(3)], axis=1),
        "opacity_logits": vertices["opacity"].copy(),
        "anchor_frame": vertices["anchor_frame"].astype(np.int64),
        "anchor_time": vertices["anchor_time"].copy(),
    }
