"""Saving and resuming a mapping run: the MapBuilder (maps, optimiser moments, keyframe
database, rand-list, poses, loop edges) and the map publisher's version, in one file.

The file holds data, never code: tensors, numbers, strings, lists and dicts, written with
torch.save and read with `torch.load(weights_only=True)`, whose unpickler refuses every
Python object but those. The classes are rebuilt here from that data, so a crafted file
can at worst be refused. Format 1 (a pickle of the objects themselves, which ran whatever a
crafted file asked for) is refused with a message that says so.

The PLY files are the interchange format for the map; this file is what a restarted mapper
needs to go on where it stopped. Writes are atomic and durable (gs_core.durable).

The mapper saves before it acknowledges each frame, so a save must cost little. The stored
frames' images, most of the bytes and never changed once stored, go to one file each in
`frames-<run>/` beside the state, written once; the state file names them. `<run>` is drawn
when a builder is first saved (and kept through a resume), so a folder reused by another run
never lends it the wrong images.
"""
from __future__ import annotations

import dataclasses
import math
import pickle
import re
import shutil
import uuid
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .config import ConfigError, SlamConfig
from .durable import atomic_write
from .frames import CameraImage, ImageTime, RigFrameData
from .gaussian_map import GaussianMap, PARAMETER_NAMES
from .keyframes import StoredFrame
from .loop.pose_graph import Edge
from .map_sync import FIELDS as BLOCK_FIELDS, MAX_ID, GaussianBlock, MapPublisher
from .pipeline import MapBuilder
from .rig import CalibrationError, Rig

STATE_FILE = "mapper_state.pt"
FORMAT = 2
KIND = "rigsplat-mapper-state"
FRAMES_PREFIX = "frames-"
RUN_PATTERN = re.compile(r"[0-9a-f]{16}")
MAX_STAMP_S = 2.0 ** 31       # seconds: where a ROS time's int32 seconds wrap


class StateError(RuntimeError):
    pass


def save_state(path: str | Path, builder: MapBuilder, publisher: MapPublisher) -> Path:
    """Write the builder and publisher to `path` (a folder, or a file ending in .pt)."""
    path = _file(path)
    run = getattr(builder, "state_run", None) or uuid.uuid4().hex[:16]
    builder.state_run = run
    frames_dir = path.parent / f"{FRAMES_PREFIX}{run}"
    for stored in builder.keyframes.keyframes + builder.keyframes.rand_list:
        _write_images_once(frames_dir / _images_name(stored), stored)
    state = {"format": FORMAT, "kind": KIND, "run": run, "builder": _builder_data(builder),
             "publisher": _publisher_data(publisher)}
    atomic_write(path, lambda handle: torch.save(state, handle))
    for other in path.parent.glob(FRAMES_PREFIX + "*"):     # left by an earlier run in this folder
        if other.is_dir() and other != frames_dir:
            shutil.rmtree(other, ignore_errors=True)
    return path


def load_state(path: str | Path, device: torch.device | str = "cpu") -> tuple[MapBuilder, MapPublisher]:
    """The builder and publisher a save_state wrote; StateError for anything else."""
    path = _file(path)
    if not path.exists():
        raise StateError(f"{path}: no saved mapper state")
    if not path.is_file():                 # a FIFO would block the load for ever
        raise StateError(f"{path}: not a regular file (a FIFO, a device or a folder); refused")
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:
        # torch.save writes a zip archive; one whose pickle the safe unpickler refuses holds objects.
        if isinstance(exc, pickle.UnpicklingError) and zipfile.is_zipfile(path):
            raise StateError(f"{path}: holds Python objects, not data (a format 1 state of an older rigsplat, "
                             f"or not ours); refused, since reading it could run code. Start without resume "
                             f"(or delete the file) and replay the sequence.") from exc
        raise StateError(f"{path}: cannot read the saved state: {exc}") from exc
    if not isinstance(state, dict) or state.get("kind") != KIND or state.get("format") != FORMAT:
        raise StateError(f"{path}: not a rigsplat mapper state of format {FORMAT}")
    try:
        run = str(state["run"])
        if not RUN_PATTERN.fullmatch(run):
            raise ValueError(f"run name {run!r}")
        builder = _builder_from(state["builder"], torch.device(device), path.parent / f"{FRAMES_PREFIX}{run}")
        builder.state_run = run
        return builder, _publisher_from(state["publisher"])
    except (KeyError, TypeError, ValueError, IndexError, AttributeError, RuntimeError, OverflowError,
            ConfigError, CalibrationError) as exc:
        raise StateError(f"{path}: inconsistent saved state: {exc!r}") from exc


def _file(path: str | Path) -> Path:
    path = Path(path)
    return path / STATE_FILE if path.suffix != ".pt" else path


# --- to data --------------------------------------------------------------------------------
def _array(values) -> torch.Tensor:
    return torch.from_numpy(np.array(values, copy=True))


def _builder_data(builder: MapBuilder) -> dict[str, Any]:
    keyframes = builder.keyframes
    return {
        "rig": _rig_data(builder.rig),
        "config": builder.config.to_dict(),
        "map": _map_data(builder.map),
        "tracking_map": _map_data(builder.tracking_map),
        "optimizer": builder.mapper.optimizer.state_dict(),
        "keyframes": [_stored_data(s) for s in keyframes.keyframes],
        "rand_list": [_stored_data(s) for s in keyframes.rand_list],
        "keyframe_rng": keyframes._rng.bit_generator.state,
        "keyframe_visits": keyframes.visits,
        "poses": {i: _array(T) for i, T in builder.poses.items()},
        "timestamps": {i: float(t) for i, t in builder.timestamps.items()},
        "motor_angles": {i: float(a) for i, a in builder.motor_angles.items()},
        "loop_edges": [{"i": e.i, "j": e.j, "T_ij": _array(e.T_ij), "kind": e.kind}
                       for e in builder.loop_applier.edges],
        "stations": builder.stations,
    }


def _rig_data(rig: Rig) -> dict[str, Any]:
    # The YAML's quaternions do not give back the extrinsics to the bit; a resumed run must.
    return {"yaml": rig.to_yaml(), "T_base_cam": {cam.name: _array(cam.T_base_cam) for cam in rig.cameras}}


def _map_data(gmap: GaussianMap) -> dict[str, Any]:
    data = {name: getattr(gmap, name).detach().cpu().clone() for name in PARAMETER_NAMES}
    data.update(anchor_frame=gmap.anchor_frame.cpu().clone(), anchor_time=gmap.anchor_time.cpu().clone(),
                ids=gmap.ids.cpu().clone(), next_id=int(gmap.next_id))
    return data


def _stored_data(stored: StoredFrame) -> dict[str, Any]:
    frame = stored.frame
    return {"index": stored.index, "timestamp": float(stored.timestamp), "T_world_rig": _array(stored.T_world_rig),
            "kind": stored.kind, "frame_index": frame.index, "frame_timestamp": float(frame.timestamp),
            "motor_angle": float(frame.motor_angle), "images_file": _images_name(stored),
            "cameras": sorted(frame.images), "last_mapped": stored.last_mapped, "visit_order": stored.visit_order,
            "ground_truth": None if frame.T_world_rig_gt is None else _array(frame.T_world_rig_gt),
            # stored frames hold depth moved to colour time (gs_core.image_time): one time a camera
            "color_times": {name: [float(image.color_time.stamp), float(image.color_time.motor_angle)]
                            for name, image in frame.images.items() if image.color_time is not None},
            "exposures": {name: [float(v) for v in image.exposure]
                          for name, image in frame.images.items() if image.exposure is not None}}


def _images_name(stored: StoredFrame) -> str:
    return f"{stored.kind}-{stored.index:08d}.pt"


def _write_images_once(path: Path, stored: StoredFrame) -> None:
    if path.exists():
        return
    images = {name: {"rgb": _array(image.rgb), "depth": _array(image.depth)}
              for name, image in stored.frame.images.items()}
    atomic_write(path, lambda handle: torch.save(images, handle))


def _publisher_data(publisher: MapPublisher) -> dict[str, Any]:
    sent = publisher._sent
    return {"version": int(publisher.version), "tolerance": float(publisher.tolerance),
            "sent": {name: _array(getattr(sent, name)) for name in BLOCK_FIELDS}}


# --- from data ------------------------------------------------------------------------------
def _matrix(tensor) -> np.ndarray:
    T = _finite(tensor, "pose").astype(np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"a pose of shape {T.shape}")
    return T


def _frame_index(value) -> int:
    index = int(value)
    if not 0 <= index < MAX_ID:
        raise ValueError(f"frame index {index}")
    return index


def _stamp(value) -> float:
    stamp = float(value)
    if not (math.isfinite(stamp) and 0.0 <= stamp < MAX_STAMP_S):
        raise ValueError(f"timestamp {stamp!r}")
    return stamp


def _finite(tensor, what: str) -> np.ndarray:
    values = tensor.cpu().numpy() if isinstance(tensor, torch.Tensor) else np.asarray(tensor)
    if values.dtype.kind == "f" and not np.isfinite(values).all():
        raise ValueError(f"non-finite values in {what}")
    return values


def _builder_from(data: dict[str, Any], device: torch.device, frames_dir: Path) -> MapBuilder:
    rig = _rig_from(data["rig"])
    config = SlamConfig.from_dict(data["config"], "saved state")
    builder = MapBuilder(rig, config, device)
    _fill_map(builder.map, data["map"])
    _fill_map(builder.tracking_map, data["tracking_map"])
    builder.mapper.bind(builder.map)
    builder.mapper.optimizer.load_state_dict(data["optimizer"])
    keyframes = builder.keyframes
    keyframes.keyframes = [_stored_from(s, rig, frames_dir) for s in data["keyframes"]]
    keyframes.rand_list = [_stored_from(s, rig, frames_dir) for s in data["rand_list"]]
    keyframes._rng.bit_generator.state = data["keyframe_rng"]
    visits = float(data.get("keyframe_visits", 0))
    if not (math.isfinite(visits) and 0 <= visits < MAX_ID):
        raise ValueError(f"keyframe visits {visits!r}")
    keyframes.visits = int(visits)
    builder.poses = {_frame_index(i): _matrix(T) for i, T in data["poses"].items()}
    builder.timestamps = {_frame_index(i): _stamp(t) for i, t in data["timestamps"].items()}
    builder.motor_angles = {_frame_index(i): float(a) for i, a in data["motor_angles"].items()}
    if set(builder.timestamps) != set(builder.poses) or set(builder.motor_angles) != set(builder.poses):
        raise ValueError("poses, timestamps and motor angles name different frames")
    builder.loop_applier.edges = [Edge(int(e["i"]), int(e["j"]), _matrix(e["T_ij"]), str(e["kind"]))
                            for e in data["loop_edges"]]
    if builder.poses:
        # The encoder poses are anchored at the first frame, as MapBuilder.add did.
        first = min(builder.poses)
        builder.encoder.start(builder.poses[first], builder.motor_angles[first])
    # A state saved before stations were kept has none.
    builder.stations = [dict(entry) for entry in data.get("stations", [])]
    for entry in builder.stations:
        start = entry.get("first_index")
        if entry.get("registered") and start in builder.poses:
            builder.start_station(start, builder.poses[start], builder.motor_angles[start])
    return builder


def _rig_from(data: dict[str, Any]) -> Rig:
    rig = Rig.from_yaml(str(data["yaml"]), "saved state")
    exact = {name: _matrix(T) for name, T in data["T_base_cam"].items()}
    if set(exact) != set(rig.camera_names):
        raise ValueError("the saved extrinsics name other cameras than the saved rig")
    return dataclasses.replace(rig, cameras=tuple(dataclasses.replace(cam, T_base_cam=exact[cam.name])
                                                  for cam in rig.cameras))


def _fill_map(gmap: GaussianMap, data: dict[str, Any]) -> None:
    n = int(data["means"].shape[0])
    shapes = {"means": (n, 3), "log_scales": (n,), "colors": (n, 3), "opacity_logits": (n,),
              "anchor_frame": (n,), "anchor_time": (n,), "ids": (n,)}
    for name, shape in shapes.items():
        if tuple(data[name].shape) != shape:
            raise ValueError(f"map field {name} has shape {tuple(data[name].shape)}, expected {shape}")
        _finite(data[name], f"map field {name}")
    for name in PARAMETER_NAMES:
        setattr(gmap, name, gmap._parameter(data[name]))
    gmap.anchor_frame = data["anchor_frame"].to(device=gmap.device, dtype=torch.int64)
    gmap.anchor_time = data["anchor_time"].to(device=gmap.device, dtype=torch.float64)
    gmap.ids = data["ids"].to(device=gmap.device, dtype=torch.int64)
    gmap.next_id = int(data["next_id"])
    if n and ((gmap.ids[1:] <= gmap.ids[:-1]).any() or int(gmap.ids[-1]) >= gmap.next_id or int(gmap.ids[0]) < 0):
        raise ValueError("map ids must increase, be non-negative and stay below next_id")


def _stored_pair(table: dict, name: str, what: str, valid) -> tuple[float, float] | None:
    """Two numbers stored for a camera (None where it has none); ValueError where they are not."""
    if name not in table:
        return None
    try:
        first, second = (float(v) for v in table[name])
    except (TypeError, ValueError) as exc:
        raise ValueError(f"stored {what} of camera {name}: {exc}") from exc
    if not valid(first, second):
        raise ValueError(f"stored {what} of camera {name}: {first}, {second}")
    return first, second


def _stored_from(data: dict[str, Any], rig: Rig, frames_dir: Path) -> StoredFrame:
    name = str(data["images_file"])
    if Path(name).name != name:
        raise ValueError(f"stored images named {name!r}")
    if not (frames_dir / name).is_file():
        raise ValueError(f"stored images {frames_dir.name}/{name}: missing, or not a regular file")
    try:
        saved = torch.load(frames_dir / name, map_location="cpu", weights_only=True)
    except (OSError, pickle.UnpicklingError, RuntimeError) as exc:
        raise ValueError(f"stored images {frames_dir.name}/{name}: {exc}") from exc
    if sorted(saved) != list(data["cameras"]):
        raise ValueError(f"stored images {name} hold cameras {sorted(saved)}, the state says {data['cameras']}")
    images = {}
    times, exposures = data.get("color_times", {}), data.get("exposures", {})
    for name, image in saved.items():
        cam = rig.camera(name)
        rgb = image["rgb"].cpu().numpy()
        depth = _finite(image["depth"], f"depth of camera {name}").astype(np.float32)
        if rgb.shape != (cam.height, cam.width, 3) or rgb.dtype != np.uint8 or depth.shape != (cam.height, cam.width):
            raise ValueError(f"stored images of camera {name} do not fit the rig")
        time = _stored_pair(times, name, "colour time", lambda stamp, angle: np.isfinite(stamp))
        exposure = _stored_pair(exposures, name, "exposure",
                                lambda gain, bias: np.isfinite(gain) and np.isfinite(bias) and 0 < gain < 10
                                and abs(bias) < 1)
        time = None if time is None else ImageTime(*time)
        # stored after it was moved into the colour view (slam._process)
        images[name] = CameraImage(rgb, depth, time, time, exposure, depth_in_color_view=True)
    truth = None if data["ground_truth"] is None else _matrix(data["ground_truth"])
    frame = RigFrameData(int(data["frame_index"]), float(data["frame_timestamp"]), float(data["motor_angle"]),
                         images, truth)
    kind = str(data["kind"])
    if kind not in ("keyframe", "rand"):
        raise ValueError(f"stored frame kind {kind!r}")
    return StoredFrame(int(data["index"]), float(data["timestamp"]), _matrix(data["T_world_rig"]), frame, kind,
                       int(data.get("last_mapped", -1)), int(data.get("visit_order", -1)))


def _publisher_from(data: dict[str, Any]) -> MapPublisher:
    tolerance, version = float(data["tolerance"]), int(data["version"])
    if not (math.isfinite(tolerance) and 0.0 <= tolerance < 1.0):
        raise ValueError(f"publisher tolerance {tolerance!r}")
    if not 0 <= version < MAX_ID:               # a version that wraps the messages' int64
        raise ValueError(f"map version {version}")
    publisher = MapPublisher(tolerance)
    publisher.version = version
    sent = data["sent"]
    publisher._sent = GaussianBlock(*(sent[name].cpu().numpy().copy() for name in BLOCK_FIELDS))
    publisher._sent.check()
    return publisher
