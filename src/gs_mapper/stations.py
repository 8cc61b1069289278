"""gs_mapper's ~/register_station (gs_interfaces/RegisterStation) and the station outputs.

gs_tracker calls it when the rig stands at a survey's next station (RigFrame.station
changed), once the mapper holds every frame of the stations before: the mapper holds the
map and the keyframes the registration needs (gs_core.station_start.place_station). The
station's frames from the first sent on are then the new station's in the map (their
encoder poses turn about its axis), and the answer is the first frame's pose, from which
the tracker tracks the turn. A station that is not registered is answered with why, and
nothing in the map changes. On shutdown, with out_dir and stations: stations.json (each
registration: how it was found, its overlap and residual, its frames, its panorama's PSNR
against its keyframes), trajectory_station_<k>.txt and panorama_station_<k>.png /
_range.png (gs_core.panorama, from the station's centre; stations.panorama_height 0: none).
"""
from __future__ import annotations

import json
from pathlib import Path


from gs_conversions import names, rosmsg
from gs_core.dataset import write_trajectory
from gs_core.durable import atomic_write_text
from gs_core.panorama import station_panorama
from gs_core.report import to_json_value
from gs_core.station_start import place_station
from gs_core.stations import StationRegistrar
from gs_node.rosutil import from_rclpy, message_type, to_rclpy


class MapperStations:
    """Mixed into GsMapper (which has builder, config, counts, params, create_service)."""

    _registrar: StationRegistrar | None = None

    def create_station_service(self) -> None:
        self.create_service(message_type(names.REGISTER_STATION_TYPE), "~/register_station",
                            self._register_station_service)

    def _register_station_service(self, request, response):
        response.registered = False
        if self.builder is None or not self.builder.poses:
            response.message = "refused: the map is empty (the first station is mapped, not registered)"
            self.counts["service_refused"] += 1
            return response
        frames = [rosmsg.rig_frame_from_msg(from_rclpy(msg), self.builder.rig)[0] for msg in request.frames]
        steps = [rosmsg.pose_from_msg(from_rclpy(pose)) for pose in request.rig_steps]
        if not frames or len(steps) != len(frames):
            response.message = f"refused: {len(frames)} frames and {len(steps)} rig steps"
            self.counts["service_refused"] += 1
            return response
        known = set(self.builder.poses) | set(self._waiting)
        if any(frame.index in known for frame in frames):
            response.message = "refused: frame(s) already in the map: " + \
                ", ".join(str(f.index) for f in frames if f.index in known)
            self.counts["service_refused"] += 1
            return response
        if self._registrar is None:
            c = self.config
            self._registrar = StationRegistrar(self.builder.rig, c.stations, c.tracking, c.backend,
                                               c.densify.max_depth)
        prior = rosmsg.pose_from_msg(from_rclpy(request.prior)) if request.has_prior else None
        registration = place_station(self.builder, self._registrar, int(request.station),
                                     list(zip(frames, steps)), prior)
        self.counts["stations_registered" if registration.registered else "stations_not_registered"] += 1
        response.registered = registration.registered
        response.method = registration.method
        response.overlap = float(registration.overlap)
        response.runner_up_overlap = float(registration.runner_up)
        response.residual_m = float(registration.residual_m)
        response.message = registration.reason
        if registration.registered:
            response.pose = to_rclpy(rosmsg.pose_msg(registration.T_world_rig))
            self.get_logger().info(
                f"station {request.station} registered by {registration.method} at frame {registration.index} in "
                f"{registration.seconds:.1f} s: overlap {100 * registration.overlap:.0f} % (next best "
                f"{100 * registration.runner_up:.0f} %), median residual {1000 * registration.residual_m:.1f} mm")
        else:
            self.get_logger().warning(f"station {request.station} not registered: {registration.reason}")
        return response

    def write_station_outputs(self, out: str | Path) -> None:
        """stations.json, a trajectory and a panorama per station, where the run had later stations."""
        builder = self.builder
        if not builder.stations:
            return
        out = Path(out)
        starts = [min(builder.poses)] + [entry["first_index"] for entry in builder.stations if entry["registered"]]
        bounds = sorted(starts) + [max(builder.poses) + 1]
        report = [{"station": 0, "registered": True, "method": "first station", "first_index": starts[0]},
                  *(dict(entry) for entry in builder.stations)]          # the state keeps the registrations alone
        for first, end in zip(bounds, bounds[1:]):
            indices = [i for i in sorted(builder.poses) if first <= i < end]
            entry = next(e for e in report if e["first_index"] == first)
            entry["frames"] = len(indices)
            if builder.config.stations.panorama_height:
                entry.update(station_panorama(builder, entry["station"], indices, out))
            write_trajectory(out / f"trajectory_station_{entry['station']}.txt",
                             [builder.timestamps[i] for i in indices], [builder.poses[i] for i in indices])
        atomic_write_text(out / "stations.json",
                          json.dumps(to_json_value(report), indent=1, allow_nan=False) + "\n")
