"""Saving and resuming a mapping run: the MapBuilder (maps, keyframe database, rand-list,
poses, loop-closure state) and the map publisher's version, in one file.

The PLY files are the interchange format for the map; this file is what a restarted mapper
needs to go on where it stopped. It is a pickle (torch.save): load only files you wrote.
Writes go to a temporary file renamed over the old one, so a crash while saving leaves the
previous state intact.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

STATE_FILE = "mapper_state.pt"
FORMAT = 1


class StateError(RuntimeError):
    pass


def save_state(path: str | Path, **parts: Any) -> Path:
    """Write `parts` (for example builder=..., publisher=...) to path (a folder or a file)."""
    path = _file(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(path.suffix + ".partial")
    torch.save({"format": FORMAT, **parts}, partial)
    os.replace(partial, path)
    return path


def load_state(path: str | Path, device: torch.device | str = "cpu") -> dict[str, Any]:
    path = _file(path)
    if not path.exists():
        raise StateError(f"{path}: no saved mapper state")
    try:
        state = torch.load(path, map_location=device, weights_only=False)
    except Exception as exc:          # truncated or not ours
        raise StateError(f"{path}: cannot read the saved state: {exc}") from exc
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise StateError(f"{path}: not a rigsplat mapper state of format {FORMAT}")
    return state


def _file(path: str | Path) -> Path:
    path = Path(path)
    return path / STATE_FILE if path.suffix != ".pt" else path
