"""The files a SLAM run leaves in its output folder, offline (`rigsplat run`) and over DDS
(gs_mapper on shutdown), written by one function:

    trajectory.txt            rig poses (TUM, world <- rig base)
    trajectory_<camera>.txt   each camera's poses (world <- camera optical frame)
    keyframes.txt             indices of the keyframes
    map.ply                   the Gaussian map (standard 3DGS layout)

Each is written atomically.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from .dataset import write_trajectory
from .durable import atomic_write_text

if TYPE_CHECKING:
    from .pipeline import MapBuilder


def write_map_outputs(builder: MapBuilder, out_dir: str | Path) -> None:
    """The trajectory, each camera's trajectory, the keyframes and the map of `builder`."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    indices = sorted(builder.poses)
    stamps = [builder.timestamps[i] for i in indices]
    poses = [builder.poses[i] for i in indices]
    write_trajectory(out_dir / "trajectory.txt", stamps, poses)
    for cam in builder.rig.cameras:
        write_trajectory(out_dir / f"trajectory_{cam.name}.txt", stamps, [T @ cam.T_base_cam for T in poses])
    atomic_write_text(out_dir / "keyframes.txt", "".join(f"{k.index}\n" for k in builder.keyframes.keyframes))
    builder.map.save_ply(out_dir / "map.ply")
