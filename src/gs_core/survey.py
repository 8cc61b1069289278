"""`rigsplat run SEQ1 SEQ2 ...`: a survey's stations, one turn each, in one map.

The first station is run as a single sequence is. Each later station's frames are numbered on
from the last one's; the last station's loop is closed (the candidates still held, as at the
end of a sequence), and the new station's first frames are registered against the map
(gs_core.stations), with the base odometry's move since an earlier station as the prior
where the sequences have it, and its turn is tracked and mapped into the same map from
there: densification adds Gaussians only where the map is thin, so the overlap with earlier
stations costs little. Loop
detection splits history from novel Gaussians by anchor age, so an earlier station's
Gaussians are history to a later one and loops close across stations as within one. The
gauge stays with the first station's first pose.

A station that cannot be registered is not forced into the map. It is mapped on its own, as
a fragment, into `<out>/fragments/station_<k>/` (a `rigsplat run` of it alone).

Writes what `rigsplat run` writes, over all stations, and:
    trajectory_station_<k>.txt   station k's rig poses (TUM)
    panorama_station_<k>.png     its equirectangular panorama from its centre (gs_core.panorama),
    panorama_station_<k>_range.png  and the range along each ray (16-bit millimetres)
    stations.json                per station: how it was registered (method, overlap, residual),
                                 its frames, the Gaussians after it, its panorama's pose and PSNR
                                 against its keyframes and, with ground truth, its ATE
"""
from __future__ import annotations

import dataclasses
import itertools
import json
import logging
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from .config import SlamConfig
from .dataset import write_trajectory
from .durable import atomic_write_text
from .frames import RigFrameData
from .panorama import station_panorama
from .report import to_json_value, write_metrics_json
from .runner import SequenceRun, _progress_bar, run_sequence
from .sources import FrameSource, check_one_rig
from .station_start import FirstTurn, odometry_prior
from .stations import Registration
from .trajectory import ate
from .vignetting import calibrated_source

log = logging.getLogger("rigsplat.survey")


class StationsError(ValueError):
    """Sequences that cannot be stations of one survey; the message says why."""


def run_stations(sources: list[FrameSource], out_dir: str | Path, config: SlamConfig | None = None,
                 progress: bool = True, eval_stride: int = 10, calibrate: bool = True) -> dict[str, Any]:
    config = config or SlamConfig()
    if len(sources) == 1:
        return run_sequence(sources[0], out_dir, config, progress, eval_stride, calibrate)
    _check_one_rig(sources)
    if calibrate:
        sources = one_calibration(sources, config)
    out_dir = Path(out_dir)
    run = SequenceRun(sources[0].rig, config, eval_stride)
    stations: list[dict[str, Any]] = []
    first_index, last_stamp = 0, -np.inf
    for k, source in enumerate(sources):
        frames = _numbered(source.frames(), first_index)
        bar = _progress_bar(source.length, f"station {k}: {source.description}", progress)
        registration, indices = None, []
        head = _first_turn(frames, config.stations.register_span_deg if k else 0.0)
        if head and head[0].timestamp <= last_stamp:
            raise StationsError(f"station {k} ({source.description}) starts at {head[0].timestamp:.3f} s, before "
                                f"station {k - 1} ended ({last_stamp:.3f} s): a survey's turns follow "
                                "each other (simulated stations: rigsplat sim --start-s)")
        if k:
            # The last station's loop is closed first, as at the end of a sequence: its map
            # is what the next station is registered against (the node suite does the same,
            # gs_tracker asking gs_loop's ~/optimise).
            run.slam.finish()
            registration = run.slam.register_station(k, head, _odometry_prior(run, sources[:k], stations, source))
            log.info("station %d: %s", k, _describe(registration))
            if registration.registered:
                run.start_pose = registration.T_world_rig
        if registration is None or registration.registered:
            for frame in itertools.chain(head, frames):
                # Frames before the first usable one were counted as skipped by the registration.
                if registration is None or frame.index >= registration.index:
                    if run.step(frame) is not None:
                        indices.append(frame.index)
                        last_stamp = max(last_stamp, frame.timestamp)
                bar.update(1)
        bar.close()
        if k == 0:
            registration = Registration(0, True, "first station", run.slam.poses[min(run.slam.poses)]
                                        if run.slam.poses else None, overlap=1.0)
        entry = {**registration.summary(),
                 "sequence": source.description, "frames": len(indices),
                 "first_index": indices[0] if indices else None, "gaussians_after": len(run.slam.map)}
        if registration is not None and registration.registered:
            first_index = max(run.slam.poses, default=first_index - 1) + 1
        else:
            entry["fragment"] = str(Path("fragments") / f"station_{k}")
            fragment = run_sequence(source, out_dir / entry["fragment"], config, progress, eval_stride,
                                    calibrate=False)
            entry["fragment_gaussians"] = fragment["gaussians"]
        entry["indices"] = indices
        stations.append(entry)
    source = FrameSource(sources[0].rig, lambda: iter(()), sum(s["frames"] for s in stations),
                         " + ".join(source.description for source in sources))
    # The encoder-alone poses assume one mount: not a figure for several stations.
    metrics = run.finish(source, out_dir, progress, encoder_alone=False)
    if config.stations.panorama_height:
        _panoramas(run, stations, out_dir)
    _station_outputs(run, stations, out_dir)
    metrics["stations"] = stations
    write_metrics_json(out_dir / "metrics.json", metrics)
    return metrics


def one_calibration(sources: list[FrameSource], config: SlamConfig) -> list[FrameSource]:
    """The stations with the rig as calibrated from the first (its vignetting estimated from
    the first station's frames where rig.yaml gives none): a survey is one rig, and the map
    one set of cameras."""
    first = calibrated_source(sources[0], config.exposure)
    return [first] + [dataclasses.replace(source, rig=first.rig) for source in sources[1:]]


def _odometry_prior(run: SequenceRun, earlier: list[FrameSource], stations: list[dict[str, Any]],
                    source: FrameSource) -> np.ndarray | None:
    """T_world_base of the station from the base odometry, None without it: the odometry's
    move since the last registered station that has a reading, put where that station's
    first frame is now. Only the legs since then add their drift."""
    if source.T_odom_base is None:
        return None
    builder = run.slam.builder
    for before, entry in zip(reversed(earlier), reversed(stations)):
        first = entry["first_index"]
        if before.T_odom_base is None or not entry["registered"] or first not in builder.poses \
                or not np.isfinite(builder.motor_angles[first]):
            continue
        return odometry_prior(builder.rig.base_pose(builder.poses[first], builder.motor_angles[first]),
                              before.T_odom_base, source.T_odom_base)
    return None


def _first_turn(frames: Iterator[RigFrameData], span_deg: float) -> list[RigFrameData]:
    """The frames from the first on until the encoder has turned `span_deg` from the first
    reading (all of them when it never does)."""
    turn = FirstTurn(span_deg)
    for frame in frames:
        if turn.add(frame):
            break
    return turn.frames


def _describe(registration: Registration) -> str:
    if registration.registered:
        return (f"registered by {registration.method} in {registration.seconds:.1f} s: the map agrees with "
                f"{100 * registration.overlap:.0f} % of the depth of its first {registration.frames} frames "
                f"(next best pose "
                f"{100 * registration.runner_up:.0f} %), median residual {1000 * registration.residual_m:.1f} mm")
    return f"not registered ({registration.reason}); mapped as a fragment of its own"


def _numbered(frames: Iterator[RigFrameData], first_index: int) -> Iterator[RigFrameData]:
    for frame in frames:
        yield dataclasses.replace(frame, index=frame.index + first_index)


def _check_one_rig(sources: list[FrameSource]) -> None:
    try:
        check_one_rig(sources)
    except ValueError as exc:
        raise StationsError(str(exc)) from exc


def _panoramas(run: SequenceRun, stations: list[dict[str, Any]], out_dir: Path) -> None:
    """Each registered station's panorama from its centre, scored against its keyframes."""
    builder = run.slam.builder
    for entry in stations:
        indices = [i for i in entry["indices"] if i in builder.poses]
        if indices and entry["registered"]:
            entry.update(station_panorama(builder, entry["station"], indices, out_dir))


def _station_outputs(run: SequenceRun, stations: list[dict[str, Any]], out_dir: Path) -> None:
    builder = run.slam.builder
    for entry in stations:
        indices = [i for i in entry.pop("indices") if i in builder.poses]
        if not indices:
            continue
        write_trajectory(out_dir / f"trajectory_station_{entry['station']}.txt",
                         [builder.timestamps[i] for i in indices], [builder.poses[i] for i in indices])
        if all(i in run.truth for i in indices):
            middle = run.slam.keyframes.middle
            T_base_cam = builder.rig.camera(middle).T_base_cam
            errors = ate(np.stack([run.truth[i] @ T_base_cam for i in indices]),
                         np.stack([builder.poses[i] @ T_base_cam for i in indices]), align=False).summary()
            entry[f"{middle}_unaligned_rmse_cm"] = round(100 * errors["rmse_m"], 4)
    atomic_write_text(out_dir / "stations.json", json.dumps(to_json_value(stations), indent=1, allow_nan=False) + "\n")
