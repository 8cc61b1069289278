"""gs_mapper's saved state and its services: ~/save and ~/load (gs_interfaces/MapFile),
~/reset and ~/refine (std_srvs/Trigger) and ~/render (gs_interfaces/RenderView). See gs_mapper.node."""
from __future__ import annotations

from collections import Counter
from pathlib import Path, PurePosixPath
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from gs_conversions import names, rosmsg
from gs_core.config import SlamConfig
from gs_core.map_sync import MapPublisher
from gs_core.outputs import write_map_outputs
from gs_core.pcd import write_pcd
from gs_core.pipeline import MapBuilder
from gs_core.refinement import RefineBudget
from gs_core.state import StateError, load_state
from gs_core.view_eval import render_views
from gs_node.rosutil import from_rclpy, message_type, to_rclpy

SAVE_FORMATS = ("", "state", "ply", "pcd")
PCD_MIN_OPACITY = 0.1


@runtime_checkable
class MapperServicesHost(Protocol):
    """What MapperServices takes from the node it is mixed into (GsMapper, a SlamNode)."""

    params: dict
    counts: Counter
    config: SlamConfig
    device: torch.device
    publisher: MapPublisher
    state_dir: str

    def create_service(self, srv_type, srv_name, callback, between_steps: bool = False, **kwargs): ...
    def serve_between_steps(self) -> None: ...
    def get_logger(self): ...
    def frame_id(self, name: str) -> str: ...
    def now_ns(self) -> int: ...
    def _save(self, folder: str) -> Path | None: ...
    def _publish_snapshot(self) -> None: ...
    def _acknowledge_saved(self) -> None: ...


class MapperServices:
    """The services of GsMapper (a MapperServicesHost) and the loading of a saved state."""

    def create_services(self) -> None:
        # A save and a render answer during ~/refine, between two of its steps.
        self.create_service(message_type(names.MAP_FILE_TYPE), "~/save", self._save_service, between_steps=True)
        self.create_service(message_type(names.MAP_FILE_TYPE), "~/load", self._load_service)
        self.create_service(message_type(names.TRIGGER_TYPE), "~/reset", self._reset_service)
        self.create_service(message_type(names.RENDER_VIEW_TYPE), "~/render", self._render_service,
                            between_steps=True)
        self.create_service(message_type(names.TRIGGER_TYPE), "~/refine", self._refine_service)

    def _refuse(self, response, message: str):
        """A request refused (counted as service_refused), saying why."""
        self.counts["service_refused"] += 1
        response.success, response.message = False, message
        return response

    def _service_folder(self, name: str) -> str:
        """Where ~/save or ~/load may act: state_dir for an empty name, else a relative name
        inside state_root (default state_dir). Raises ValueError for anything else."""
        root = self.params["state_root"] or self.state_dir
        if not name:
            if not self.state_dir:
                raise ValueError("no path given and no state_dir")
            return self.state_dir
        if not root:
            raise ValueError("no state_dir or state_root to keep states in")
        relative = PurePosixPath(name)
        if relative.is_absolute() or ".." in relative.parts or "\\" in name or "\0" in name:
            raise ValueError(f"{name!r}: a relative name inside the state root is needed (no '..', not absolute)")
        folder = (Path(root) / relative).resolve()
        if not folder.is_relative_to(Path(root).resolve()):
            raise ValueError(f"{name!r} leads outside the state root {root}")
        return str(folder)

    def _load(self, folder: str) -> None:
        """Take over a saved state and send every replica a snapshot of it."""
        builder, publisher = load_state(folder, self.device)
        if self.rig is not None and builder.rig.to_yaml() != self.rig.to_yaml():
            raise StateError(f"{folder}: the saved state is of another rig than the calibration in use")
        before = self.builder, self.publisher, self.rig
        self.builder, self.publisher, self.rig = builder, publisher, builder.rig
        try:
            self._publish_snapshot()
        except Exception as exc:            # a state no snapshot can carry: keep the map as it was
            self.builder, self.publisher, self.rig = before
            raise StateError(f"{folder}: the saved state cannot be sent to the replicas ({exc!r}); "
                             "the map is as it was") from exc
        self.counts["states_loaded"] += 1
        self._reacks_left = 10
        last = max(self.builder.poses) if self.builder.poses else None
        self.get_logger().info(f"state loaded from {folder}: {len(self.builder.poses)} frames (last {last}), "
                               f"{len(self.builder.map)} Gaussians, map version {self.publisher.version}")

    def _save_service(self, request, response):
        if not self.params["allow_save"]:
            return self._refuse(response, "save is switched off (parameter allow_save)")
        try:
            folder = self._service_folder(request.path)
        except ValueError as exc:
            return self._refuse(response, f"save refused: {exc}")
        if self.builder is None:
            response.success, response.message = False, "nothing to save yet"
            return response
        if request.format not in SAVE_FORMATS:
            return self._refuse(response, f"save refused: format {request.format!r}; one of {SAVE_FORMATS}")
        if request.format in ("ply", "pcd"):
            return self._export_map(folder, request.format, response)
        path = self._save(folder)
        self._acknowledge_saved()
        response.success = path is not None
        response.path = str(path or "")
        response.message = (f"{len(self.builder.poses)} frames saved" if path is not None
                            else f"cannot save to {folder}: see the mapper's log")
        return response

    def _export_map(self, folder: str, kind: str, response):
        """The map as other tools read it, into folder: ply (3DGS layout, with the trajectory
        files, as at shutdown) or pcd (the Gaussian centres)."""
        try:
            if kind == "ply":
                write_map_outputs(self.builder, folder)
                path = Path(folder) / "map.ply"
            else:
                Path(folder).mkdir(parents=True, exist_ok=True)
                path = Path(folder) / "map.pcd"
                m = self.builder.map
                with torch.no_grad():
                    points = write_pcd(path, m.means.cpu().numpy(), m.colors.cpu().numpy(),
                                       torch.sigmoid(m.opacity_logits).cpu().numpy(), PCD_MIN_OPACITY)
        except OSError as exc:
            self.counts["exports_failed"] += 1
            self.get_logger().error(f"exporting the map as {kind} to {folder} failed: {exc!r}")
            response.success, response.message = False, f"cannot write {kind} to {folder}: {exc}"
            return response
        self.counts["maps_exported"] += 1
        response.success, response.path = True, str(path)
        response.message = (f"{len(self.builder.map)} Gaussians and {len(self.builder.poses)} poses written"
                            if kind == "ply" else f"{points} points written (opacity >= {PCD_MIN_OPACITY})")
        return response

    def _load_service(self, request, response):
        if not self.params["allow_load"]:
            return self._refuse(response, "load is switched off (parameter allow_load)")
        if request.format not in ("", "state"):
            return self._refuse(response, f"load refused: only a state loads, not {request.format!r}")
        try:
            folder = self._service_folder(request.path)
            self._load(folder)
            response.success, response.path = True, folder
            response.message = f"{len(self.builder.poses)} frames, {len(self.builder.map)} Gaussians"
        except (StateError, ValueError) as exc:
            return self._refuse(response, str(exc))
        return response

    def _reset_service(self, _request, response):
        if not self.params["allow_reset"]:
            return self._refuse(response, "reset is switched off (parameter allow_reset)")
        if self.rig is None:
            response.success, response.message = False, "no rig calibration yet"
            return response
        self.builder = MapBuilder(self.rig, self.config, self.device)
        self._publish_snapshot()
        self.counts["resets"] += 1
        response.success, response.message = True, "map, keyframes and poses cleared"
        self.get_logger().info("reset: the map is empty")
        return response

    def _refine_service(self, _request, response):
        """The end-of-scan map refinement (mapping.refine_end_seconds / _iterations), progress
        logged. It changes the optimised map only (the replicas copy the tracking map), which
        is then saved, so that a restart keeps it."""
        if not self.params["allow_refine"]:
            return self._refuse(response, "refine is switched off (parameter allow_refine)")
        if self.builder is None or not self.builder.poses:
            response.success, response.message = False, "no map yet"
            return response
        c = self.config.mapping
        budget = RefineBudget.end_of_scan(c)
        if budget.empty:
            response.success, response.message = True, "refinement is switched off (mapping.refine_end_seconds 0)"
            return response
        logger = self.get_logger()
        logger.info(f"map refinement: up to {c.refine_end_seconds:g} s"
                    + (f", {c.refine_end_iterations} steps" if c.refine_end_iterations else ""))
        report = self.builder.refine(budget, progress=lambda r: logger.info(
            f"map refinement: {r.steps} steps over {r.frames} stored frames, {r.seconds:.0f} s, "
            f"loss {r.last_loss:.4f}"), between_steps=self.serve_between_steps)
        self.counts["refinement_steps"] += report.steps
        if self.state_dir:
            self._save(self.state_dir)
            self._acknowledge_saved()
        response.success = True
        response.message = (f"{report.steps} steps over {report.frames} stored frames in {report.seconds:.1f} s, "
                            f"loss {report.first_loss or 0:.4f} -> {report.last_loss or 0:.4f}")
        logger.info(f"map refinement done: {response.message}")
        return response

    def render_images(self, T: np.ndarray, name: str, stamp: int) -> tuple:
        """(rgb8 colour, 32FC1 depth in metres; 0 where the map is empty) Images of the map seen
        by camera `name` at rig pose T."""
        out = render_views(self.builder.map, self.builder.rig, T, [name], self.config.backend)[name]
        silhouette = out.silhouette.cpu().numpy()
        depth = np.where(silhouette >= 0.5, out.depth.cpu().numpy() / np.maximum(silhouette, 1e-6), 0.0)
        rgb = (out.color.clamp(0, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8)
        frame_id = self.frame_id(names.camera_frame(name))
        return (rosmsg.color_image(rgb, stamp, frame_id),
                rosmsg.depth_image(depth.astype(np.float32), stamp, frame_id, "32FC1"))

    def _render_service(self, request, response):
        if self.builder is None:
            response.success, response.message = False, "no map yet"
            return response
        name = request.camera or self.builder.keyframes.middle
        if name not in self.rig.camera_names:
            response.success, response.message = False, f"no camera {name!r}; the rig has {self.rig.camera_names}"
            return response
        try:
            T = rosmsg.pose_from_msg(from_rclpy(request.pose))
        except rosmsg.MessageError as exc:
            response.success, response.message = False, f"pose: {exc}"
            return response
        color, depth = self.render_images(T, name, self.now_ns())
        response.color, response.depth = to_rclpy(color), to_rclpy(depth)
        response.success, response.message = True, f"{name}, {len(self.builder.map)} Gaussians"
        return response
