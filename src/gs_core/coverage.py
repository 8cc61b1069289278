"""Which waiting frame a mapper that has fallen behind maps next (gs_mapper's `order`)."""
from __future__ import annotations

import numpy as np


def next_to_map(waiting: dict[int, tuple], mapped: dict[int, np.ndarray], order: str,
                min_gap_deg: float = 0.0) -> int:
    """The index of the waiting frame to map next: by arrival, the first that came; by
    coverage, the one whose rig rotation is furthest from every mapped frame's (the lowest
    index among equals, and first of all the lowest), as long as that is more than
    min_gap_deg, else by arrival. A frame of a part of the room not yet mapped costs several
    times one beside the map (it adds a whole view of Gaussians), so coverage only leads
    where it fills a gap."""
    if order == "arrival":
        return next(iter(waiting))
    if not mapped:
        return min(waiting)
    rotations = np.stack([T[:3, :3] for T in mapped.values()])

    def gap(index: int) -> float:
        R = waiting[index][2][:3, :3]
        cosines = (np.einsum("nij,ij->n", rotations, R) - 1.0) / 2.0     # trace(R_m^T R) per mapped frame
        return float(np.arccos(np.clip(cosines.max(), -1.0, 1.0)))
    best = max(sorted(waiting), key=gap)
    return best if gap(best) > np.radians(min_gap_deg) else next(iter(waiting))
