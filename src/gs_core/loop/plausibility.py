"""Is a loop correction one a real drift can need? The check a process runs before it moves
its map or its poses by a correction that came from elsewhere (another process, the domain).

A pose graph over one turn of a rig moves frames by millimetres to centimetres and by tenths
of a degree; a message that moves them by metres or tens of degrees, or that moves the first
frame (whose pose was given: the gauge), is a bug or an attack, and is refused whole.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import invert


@dataclass(frozen=True)
class CorrectionLimits:
    max_translation_m: float = 0.5
    max_rotation_deg: float = 10.0
    max_gauge_shift_m: float = 1e-3       # how far the first frame may move (numerical slack)


def rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))


def implausible_correction(new_poses: dict[int, np.ndarray], old_poses: dict[int, np.ndarray],
                           limits: CorrectionLimits = CorrectionLimits()) -> str | None:
    """Why `new_poses` cannot be a loop correction of `old_poses` (None if they can)."""
    if not new_poses:
        return "no poses"
    unknown = set(new_poses) - set(old_poses)
    if unknown:
        return f"moves frames never seen here: {sorted(unknown)[:5]}"
    for index, T in new_poses.items():
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            return f"frame {index}: not a finite 4x4 pose"
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0 or \
                not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
            return f"frame {index}: not a rigid transform"
        change = invert(np.asarray(old_poses[index], dtype=np.float64)) @ T
        shift, turn = float(np.linalg.norm(change[:3, 3])), rotation_deg(change)
        if shift > limits.max_translation_m or turn > limits.max_rotation_deg:
            return (f"frame {index} would move {shift:.3f} m and {turn:.2f} deg (limits "
                    f"{limits.max_translation_m} m, {limits.max_rotation_deg} deg)")
    first = min(old_poses)
    if first in new_poses:
        shift = float(np.linalg.norm(new_poses[first][:3, 3] - old_poses[first][:3, 3]))
        if shift > limits.max_gauge_shift_m:
            return f"the first frame ({first}), whose pose is given, would move {1000 * shift:.1f} mm"
    return None
