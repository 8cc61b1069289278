"""Where a SLAM run's time goes: seconds per frame by stage, render calls and sizes, memory.

    python -m bench.bench_profile [--sequence room3 | --sequence BAG_OR_DATASET] [--size 320x240]
                                  [--frames 40] [--threads 0] [--loop on|off]
                                  [--set KEY=VALUE ...] [--out DIR] [--output FILE]

Runs `run_sequence` (the default SlamConfig: loop closure on, the end-of-scan refinement)
on a simulated sequence (a name as bench_slam takes: room3, office3n1, ...) or on a bag or
dataset folder (gs_conversions.sources.from_path; --size does not apply), and times it from
outside: at run time it wraps the core's functions and methods with timers and counters
(REGIONS below; nothing under src/ is changed, and everything is put back afterwards).

Timed regions nest, and each is charged under its path in the stack of open regions
("mapping.optimise", "loop.closure.refine.optimise"): a region's time is inclusive of the
regions inside it, a region of a name already open is not timed again, and only the
outermost region of a stack is a top-level category. So the top-level categories of a frame
never overlap and sum to at most its wall time; "other" is the rest (Python between the
stages, the SLAM's own bookkeeping, the progress bar), and "<parent>.other" is what a
category spent outside its timed children.

A frame's wall time runs from the start of the source's next() that produced it (data
loading: the simulator's rendering, or a bag's reading and decoding) to the start of the next
one, or of SequenceRun.finish for the last. The end of the run (the last loop flush, the
end-of-scan refinement, the view evaluation, the outputs) is one segment of its own: its
seconds are reported as totals and divided by the frame count.

Render calls (gs_core.raster.render, patched in every module that imported it by name) are
counted by caller path with the Gaussians they render (the mask's count where a mask is
given), their pixels (all cameras of the call) and their time; with the compiled CPU kernel
its forward and backward calls are timed apart (the extension module's functions), with
gsplat only the forward call is (backward runs inside autograd). On CUDA every timed region
and kernel call synchronises the device first, so times are where the work is, not where it
is queued.

Results: bench/results/profile.json (or --output); see docs/results.md.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import functools
import importlib
import inspect
import json
import resource
import shlex
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, Callable

import numpy as np
import yaml

from bench.common import add_check_option, finish, machine_facts

PROJECT_PACKAGES = ("gs_core", "gs_conversions", "gs_node", "gs_tracker", "gs_mapper", "gs_loop", "rig_driver",
                    "rigsplat")

# (region name, "module:Qualified.name"): methods are patched on their class; module functions in
# every project module that holds them (a name imported with `from .x import f` is a copy).
REGIONS: tuple[tuple[str, str], ...] = (
    # a frame's stages (top level)
    ("validation", "gs_core.pipeline:FrameTracker.validate"),
    ("tracking", "gs_core.pipeline:FrameTracker.track"),
    ("mapping", "gs_core.pipeline:MapBuilder.add"),
    ("loop", "gs_core.pipeline:LoopServer.observe"),
    ("loop", "gs_core.slam:RigSlam._close"),
    # the end of the run (top level in its segment)
    ("loop", "gs_core.slam:RigSlam.finish"),
    ("refine_end", "gs_core.slam:RigSlam.refine_end"),
    ("view_eval", "gs_core.runner:evaluation_views"),
    ("view_eval", "gs_core.runner:_view_images"),
    ("trajectory_metrics", "gs_core.runner:trajectory_metrics"),
    ("outputs", "gs_core.runner:write_map_outputs"),
    ("outputs", "gs_core.runner:write_metrics_json"),
    ("outputs", "gs_core.runner:plot_*"),
    # inside the stages
    ("views", "gs_core.views:frame_views"),
    ("depth_frame", "gs_core.geometric_tracking:RigDepthFrame.__init__"),
    ("geometric", "gs_core.geometric_tracking:GeometricTracker.track"),
    ("photometric", "gs_core.tracking:RigTracker.track"),
    ("densify", "gs_core.mapping:Mapper.densify"),
    ("optimise", "gs_core.mapping:Mapper.optimise"),
    ("prune", "gs_core.mapping:Mapper.prune"),
    ("keyframes", "gs_core.keyframes:KeyframeDatabase.add"),
    ("revisit_targets", "gs_core.keyframes:KeyframeDatabase.sample_points"),
    ("revisit_targets", "gs_core.keyframes:KeyframeDatabase.choose"),
    ("revisit_targets", "gs_core.refinement:Revisits.forgetting_targets"),
    ("revisit_targets", "gs_core.refinement:Revisits.stored_target"),
    ("revisit_targets", "gs_core.refinement:Revisits.middle_target"),
    ("refine", "gs_core.refinement:Revisits.refine"),
    ("detection", "gs_core.loop.detection:LoopDetector.evaluate"),
    ("propose", "gs_core.loop.closure:LoopProposer.propose"),
    ("loop_edge", "gs_core.loop.closure:LoopProposer.loop_edge"),
    ("closure", "gs_core.pipeline:MapBuilder.apply_loop"),
    ("gaussian_update", "gs_core.loop.closure:LoopApplier.update_gaussians"),
    ("bundle_adjustment", "gs_core.loop.closure:LoopApplier.bundle_adjust"),
    ("pose_graph", "gs_core.loop.pose_graph:PoseGraph.optimise"),
    # inside data loading (a bag's; the simulator's rendering has no parts here)
    ("decode", "gs_conversions.bagio:RigBag.decode"),
    ("image_conversion", "gs_conversions.bagio:image_to_numpy"),
)
# The top-level categories in the order they are reported: the setup, a frame's stages, the
# end of the run's, and the rest.
ORDER = ("setup", "data_loading", "validation", "tracking", "mapping", "loop", "refine_end", "view_eval",
         "trajectory_metrics", "outputs", "other")


class Segment:
    """A stretch of the run (setup, one frame, the end) and what was measured in it."""

    def __init__(self, name: str, start: float, index: int | None = None):
        self.name, self.start, self.index = name, start, index
        self.wall = 0.0
        self.seconds: dict[str, float] = defaultdict(float)
        self.renders: list[tuple[str, int, int, int, float]] = []   # (path, gaussians, pixels, cameras, s)
        self.kernel: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
        self.extra: dict[str, Any] = {}

    def absorb(self, other: "Segment") -> None:
        for key, value in other.seconds.items():
            self.seconds[key] += value
        self.renders += other.renders
        for path, entry in other.kernel.items():
            for key, value in entry.items():
                self.kernel[path][key] += value


class Profiler:
    def __init__(self, sync: Callable[[], None] | None = None):
        self.clock = time.perf_counter
        self.synchronising = sync is not None
        self.sync = sync or (lambda: None)
        self.stack: list[str] = []
        self.entries = 0
        self.render_overhead_s = 0.0     # the render wrapper's own time (argument binding, mask count)
        self.started = self.clock()
        self.setup = Segment("setup", self.started)
        self.segment = self.setup
        self.frames: list[Segment] = []
        self.end: Segment | None = None
        self.missing: list[str] = []
        self.patched: dict[str, list[str]] = defaultdict(list)
        self._restore: list[tuple[object, str, object]] = []

    # --- regions ---------------------------------------------------------------------------
    def timed(self, name: str, fn: Callable) -> Callable:
        profiler = self

        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            stack = profiler.stack
            if name in stack:
                return fn(*args, **kwargs)
            stack.append(name)
            profiler.entries += 1
            start = profiler.clock()
            try:
                return fn(*args, **kwargs)
            finally:
                profiler.sync()
                elapsed = profiler.clock() - start
                profiler.segment.seconds[".".join(stack)] += elapsed
                stack.pop()

        wrapper.__profiled__ = fn
        return wrapper

    def path(self) -> str:
        return ".".join(self.stack) or "-"

    # --- segments ----------------------------------------------------------------------------
    def frames_of(self, make_iterator: Callable, limit: int | None) -> Callable:
        """The source's frames() with each next() timed as data loading and opening a frame."""
        calls = [0]

        def frames():
            calls[0] += 1
            iterator = iter(make_iterator())
            if calls[0] > 1:       # only the run's own pass is a sequence of frames
                yield from (iterator if not limit else _first(iterator, limit))
                return
            produced = 0
            while not limit or produced < limit:
                frame = self._load(iterator)
                if frame is None:
                    return
                produced += 1
                yield frame

        return frames

    def _load(self, iterator):
        current, pending = self.segment, Segment("loading", 0.0)
        self.segment = pending
        self.stack.append("data_loading")
        self.entries += 1
        start = self.clock()
        try:
            frame = next(iterator, None)
        finally:
            pending.seconds["data_loading"] += self.clock() - start
            self.stack.pop()
            self.segment = current
        if frame is None:
            current.absorb(pending)
            return None
        self._close(start)
        self.segment = Segment("frame", start, frame.index)
        self.segment.absorb(pending)
        self.frames.append(self.segment)
        return frame

    def _close(self, at: float) -> None:
        self.segment.wall = at - self.segment.start

    def begin_end(self) -> None:
        now = self.clock()
        self._close(now)
        self.end = self.segment = Segment("end", now)

    def finish_end(self) -> None:
        self._close(self.clock())
        self.segment = Segment("after", self.clock())

    # --- patching ----------------------------------------------------------------------------
    def patch(self, owner: object, attr: str, replacement: object) -> None:
        own = attr in vars(owner)       # else inherited: taken off again on restore
        self._restore.append((owner, attr, inspect.getattr_static(owner, attr) if own else _INHERITED))
        setattr(owner, attr, replacement)

    def patch_method(self, cls: type, attr: str, name: str, where: str) -> None:
        raw = inspect.getattr_static(cls, attr)
        if isinstance(raw, staticmethod):
            self.patch(cls, attr, staticmethod(self.timed(name, raw.__func__)))
        elif isinstance(raw, classmethod):
            self.patch(cls, attr, classmethod(self.timed(name, raw.__func__)))
        else:
            self.patch(cls, attr, self.timed(name, raw))
        self.patched[name].append(where)

    def patch_function(self, original: Callable, replacement: Callable, name: str, where: str) -> int:
        """Replace `original` in every loaded project module that holds it under any name."""
        count = 0
        for module_name, module in list(sys.modules.items()):
            if module is None or module_name.split(".")[0] not in PROJECT_PACKAGES:
                continue
            for attr, value in list(vars(module).items()):
                if value is original:
                    self.patch(module, attr, replacement)
                    count += 1
        if count:
            self.patched[name].append(where)
        return count

    def install(self, regions=REGIONS) -> None:
        for name, target in regions:
            module_name, _, qualified = target.partition(":")
            try:
                module = importlib.import_module(module_name)
            except ImportError:
                self.missing.append(target)
                continue
            if qualified.endswith("*"):
                prefix = qualified[:-1]
                functions = [(attr, value) for attr, value in vars(module).items()
                             if attr.startswith(prefix) and callable(value) and not hasattr(value, "__profiled__")]
                for attr, value in functions:
                    self.patch_function(value, self.timed(name, value), name, f"{module_name}:{attr}")
                if not functions:
                    self.missing.append(target)
                continue
            owner, *rest = qualified.split(".")
            obj = getattr(module, owner, None)
            if obj is None:
                self.missing.append(target)
            elif rest:
                if not isinstance(obj, type) or len(rest) != 1 or not hasattr(obj, rest[0]):
                    self.missing.append(target)
                    continue
                self.patch_method(obj, rest[0], name, target)
            elif not self.patch_function(obj, self.timed(name, obj), name, target):
                self.missing.append(target)

    def install_render(self) -> None:
        """Count and time gs_core.raster.render, and the rasterizer's forward / backward calls."""
        from gs_core.raster import cpu_backend, cuda_backend
        render_module = sys.modules["gs_core.raster.render"]     # the package's `render` is the function

        original = render_module.render
        signature = inspect.signature(original)
        profiler = self

        @functools.wraps(original)
        def render(*args, **kwargs):
            entered = profiler.clock()
            bound = signature.bind(*args, **kwargs)
            gaussians, cameras = bound.arguments["gaussians"], list(bound.arguments["cameras"])
            mask = bound.arguments.get("mask")
            if mask is not None:
                count = int(mask.sum())
            else:
                count = int(gaussians.means.shape[0]) if hasattr(gaussians, "means") else int(gaussians[0].shape[0])
            pixels = sum(int(c.width) * int(c.height) for c in cameras)
            start = profiler.clock()
            try:
                return original(*args, **kwargs)
            finally:
                profiler.sync()
                done = profiler.clock()
                profiler.segment.renders.append((profiler.path(), count, pixels, len(cameras), done - start))
                profiler.render_overhead_s += start - entered + profiler.clock() - done

        render.__profiled__ = original
        if not self.patch_function(original, render, "render", "gs_core.raster.render:render"):
            self.missing.append("gs_core.raster.render:render")

        def kernel(fn: Callable, key: str) -> Callable:
            @functools.wraps(fn)
            def timed(*args, **kwargs):
                start = profiler.clock()
                try:
                    return fn(*args, **kwargs)
                finally:
                    profiler.sync()
                    entry = profiler.segment.kernel[profiler.path()]
                    entry[f"{key}_s"] += profiler.clock() - start
                    entry[f"{key}_calls"] += 1
            return timed

        try:
            extension = cpu_backend.load_extension()
        except Exception:       # not built: the run uses another backend or fails on its own
            extension = None
        if extension is not None:
            for key in ("forward", "backward"):
                self.patch(extension, key, kernel(getattr(extension, key), key))
        self.patch(cuda_backend, "rasterize_gsplat", kernel(cuda_backend.rasterize_gsplat, "forward"))
        self.patch(render_module, "rasterize_reference", kernel(render_module.rasterize_reference, "forward"))

    def restore(self) -> None:
        while self._restore:
            owner, attr, raw = self._restore.pop()
            if raw is _INHERITED:
                delattr(owner, attr)
            else:
                setattr(owner, attr, raw)

    def region_cost_s(self, calls: int = 20000) -> float:
        """What one timed region costs (two clock reads, a join, the bookkeeping), measured."""
        saved, self.segment = self.segment, Segment("calibration", 0.0)
        noop = self.timed("calibration", lambda: None)
        start = self.clock()
        for _ in range(calls):
            noop()
        cost = (self.clock() - start) / calls
        self.segment, self.entries = saved, self.entries - calls
        return cost


_INHERITED = object()


def _first(iterator, limit):
    for count, item in enumerate(iterator):
        if count >= limit:
            return
        yield item


# --- the run -----------------------------------------------------------------------------------
def open_source(sequence: str, size: str, frames: int | None):
    """(source, facts): a simulated sequence by name, or a bag / dataset folder by path."""
    width, height = (int(v) for v in size.split("x"))
    if Path(sequence).exists():
        from gs_conversions.sources import from_path
        source = from_path(sequence)
        kind = "bag" if not (Path(sequence) / "rig.yaml").exists() else "dataset"
        return source, {"sequence": sequence, "kind": kind}
    from bench.bench_slam import parse_sequence, source_for
    source = source_for(parse_sequence(sequence), frames, width, height)
    return source, {"sequence": sequence, "kind": "sim"}


def config_for(loop: str, threads: int, overrides: list[str], config_file: str | None):
    from gs_core.config import SlamConfig
    base = SlamConfig.load(config_file) if config_file else SlamConfig()
    data = base.to_dict()
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set takes KEY=VALUE, got {item!r}")
        node = data
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = yaml.safe_load(value)
    config = SlamConfig.from_dict(data, "--set") if overrides else base
    config.threads = threads
    config.loop.enabled = loop == "on"
    return config


def profile_run(sequence: str = "room3", size: str = "320x240", frames: int | None = 40, threads: int = 0,
                loop: str = "on", overrides: list[str] | None = None, config_file: str | None = None,
                out_dir: str | Path | None = None) -> dict[str, Any]:
    import torch

    from gs_core import runner
    from gs_core.pipeline import pick_device
    from gs_core.raster import select_backend
    from gs_core.vignetting import calibrated_source

    config = config_for(loop, threads, overrides or [], config_file)
    device = pick_device(config.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else None
    opened = time.perf_counter()
    source, facts = open_source(sequence, size, frames)
    source_open_s = time.perf_counter() - opened
    # Everything the run will call is imported before the patching, so that every module that
    # holds a patched function by name is found.
    importlib.import_module("gs_conversions.bagio")
    # The lens falloff is estimated from a pass over the first frames before the run (outside
    # the profile: a one-off second or so), so the profiled pass is the run's frame by frame.
    source = calibrated_source(source, config.exposure, reread=True)
    profiler = Profiler(sync)
    limit = frames if facts["kind"] != "sim" else None
    source = dataclasses.replace(source, frames=profiler.frames_of(source.frames, limit))

    original_step, original_finish = runner.SequenceRun.step, runner.SequenceRun.finish

    def step(run, frame):
        result = original_step(run, frame)
        segment = profiler.segment
        segment.extra.update(kind=None if result is None else result.kind, skipped=result is None,
                             gaussians=len(run.slam.map), rss_mb=_peak_rss_mb(),
                             loop_closed=bool(result is not None and result.loop is not None
                                              and result.loop.accepted))
        return result

    def finish(run, *args, **kwargs):
        profiler.begin_end()
        try:
            return original_finish(run, *args, **kwargs)
        finally:
            profiler.finish_end()

    region_cost = profiler.region_cost_s()
    try:
        profiler.install()
        profiler.install_render()
        profiler.patch(runner.SequenceRun, "step", step)
        profiler.patch(runner.SequenceRun, "finish", finish)
        with tempfile.TemporaryDirectory(prefix="bench_profile_") as scratch:
            profiler.started = profiler.setup.start = time.perf_counter()
            metrics = runner.run_sequence(source, Path(out_dir) if out_dir else Path(scratch) / "run", config,
                                          progress=False, calibrate=False)
            wall = time.perf_counter() - profiler.started
    finally:
        profiler.restore()
    if profiler.end is None:
        raise RuntimeError("SequenceRun.finish was not reached: the run's structure changed")
    first = profiler.frames[0].start if profiler.frames else profiler.end.start
    profiler.setup.wall = first - profiler.setup.start
    cameras = source.rig.cameras
    facts |= {"description": source.description, "size": [int(cameras[0].width), int(cameras[0].height)],
              "cameras": len(cameras), "frames": len(profiler.frames)}
    return summarise(profiler, metrics, wall, source_open_s, region_cost, facts, config,
                     select_backend(config.backend, device), torch.get_num_threads())


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0    # kB on Linux


# --- the summary -------------------------------------------------------------------------------
def with_others(seconds: dict[str, float], wall: float | None) -> dict[str, float]:
    """`seconds` (inclusive, by path) plus "other" (wall minus the top level) and
    "<path>.other" for each path with timed children."""
    out = dict(seconds)
    if wall is not None:
        out["other"] = wall - sum(v for k, v in seconds.items() if "." not in k)
    for parent in seconds:
        children = [v for k, v in seconds.items() if k.startswith(parent + ".") and "." not in k[len(parent) + 1:]]
        if children:
            out[f"{parent}.other"] = seconds[parent] - sum(children)
    return out


def _stats(values, digits: int = 4) -> dict[str, float]:
    values = np.asarray(values, dtype=float)
    if not values.size:
        return {"median": 0.0, "mean": 0.0, "max": 0.0}
    return {"median": round(float(np.median(values)), digits), "mean": round(float(values.mean()), digits),
            "max": round(float(values.max()), digits)}


def _ordered(keys) -> list[str]:
    """Paths, top level in pipeline order, then children under their parents."""
    rank = {name: k for k, name in enumerate(ORDER)}
    return sorted(keys, key=lambda k: [(rank.get(p, 50), p) for p in k.split(".")])


def render_summary(renders: list, kernel: dict, frames: int) -> dict[str, Any]:
    """Render statistics over `renders` (path, gaussians, pixels, cameras, seconds)."""
    gaussians = np.array([r[1] for r in renders], dtype=float)
    pixels = np.array([r[2] for r in renders], dtype=float)
    cams = np.array([r[3] for r in renders], dtype=float)
    entry = {
        "calls": len(renders),
        "calls_per_frame": round(len(renders) / frames, 3) if frames else None,
        "camera_renders": int(cams.sum()),
        "gaussians_per_render": {"median": float(np.median(gaussians)) if renders else 0.0,
                                 "max": int(gaussians.max()) if renders else 0},
        "pixels_per_render": {"median": float(np.median(pixels)) if renders else 0.0,
                              "max": int(pixels.max()) if renders else 0},
        "pixels_per_camera_median": float(np.median(pixels / cams)) if renders else 0.0,
        "render_s": round(sum(r[4] for r in renders), 4),
    }
    for key in ("forward", "backward"):
        entry[f"{key}_kernel_s"] = round(sum(e.get(f"{key}_s", 0.0) for e in kernel.values()), 4)
        entry[f"{key}_kernel_calls"] = int(sum(e.get(f"{key}_calls", 0) for e in kernel.values()))
    return entry


def _by(renders: list, kernel: dict, frames: int, key: Callable[[str], str]) -> dict[str, Any]:
    groups: dict[str, list] = defaultdict(list)
    kernels: dict[str, dict] = defaultdict(dict)
    for r in renders:
        groups[key(r[0])].append(r)
    for path, entry in kernel.items():
        kernels[key(path)][path] = entry
    return {name: render_summary(groups.get(name, []), kernels.get(name, {}), frames)
            for name in _ordered(set(groups) | set(kernels))}


def accuracy(metrics: dict) -> dict:
    """The same run's pose and map figures, beside its speed (None where the source has no truth)."""
    trajectory = metrics.get("trajectory") or {}
    views = (metrics.get("views") or {}).get("summary") or {}

    def cm(entry):
        return None if not entry else round(100 * entry["rmse_m"], 4)
    return {"ate_cm_mid_first_pose_known": cm(trajectory.get("mid_unaligned")),
            "rot_err_deg": (trajectory.get("rotation") or {}).get("rmse_deg"),
            "psnr_db_keyframes": (views.get("keyframe") or {}).get("psnr_db"),
            "psnr_db_other": (views.get("non_keyframe") or {}).get("psnr_db"),
            "ssim_keyframes": (views.get("keyframe") or {}).get("ssim"),
            "depth_l1_cm_keyframes": (views.get("keyframe") or {}).get("depth_l1_cm")}


def summarise(profiler: Profiler, metrics: dict, wall: float, source_open_s: float, region_cost: float,
              facts: dict, config, backend: str, threads: int) -> dict[str, Any]:
    frames = profiler.frames
    n = len(frames)
    per_frame_seconds = [with_others(f.seconds, f.wall) for f in frames]
    frame_keys = _ordered({k for s in per_frame_seconds for k in s})
    end = profiler.end
    end_seconds = with_others(end.seconds, end.wall)
    # The whole run: setup (constructing the SLAM, torch's first imports) + frames + end, every
    # top-level category summed, "other" the rest.
    totals: dict[str, float] = defaultdict(float, setup=profiler.setup.wall)
    for segment in [*frames, end]:
        for key, value in segment.seconds.items():
            totals[key] += value
    totals = with_others(dict(totals), wall)
    all_renders = [r for s in [profiler.setup, *frames, end] for r in s.renders]
    all_kernel: dict[str, dict] = defaultdict(lambda: defaultdict(float))
    for segment in [profiler.setup, *frames, end]:
        for path, entry in segment.kernel.items():
            for key, value in entry.items():
                all_kernel[path][key] += value

    def frame_column(fn) -> list:
        return [fn(f) for f in frames]

    def render_column(fn) -> list:
        return [round(float(fn([r[1] for r in f.renders])), 1) if f.renders else 0 for f in frames]

    frame_walls = [f.wall for f in frames]
    slam_timing = metrics.get("timing") or {}
    loops = metrics.get("loops") or []
    refinement = metrics.get("refinement") or {}
    return {
        "source": facts,
        "config": {"loop": bool(config.loop.enabled), "threads": threads, "backend": backend,
                   "device": config.device, "tracking_method": config.tracking.method,
                   "refine_end_seconds": config.mapping.refine_end_seconds,
                   "refine_end_iterations": config.mapping.refine_end_iterations},
        "wall_s": round(wall, 3),
        "source_open_s": round(source_open_s, 3),
        "setup_s": round(profiler.setup.wall, 3),
        "frames_wall_s": round(sum(frame_walls), 3),
        "end_wall_s": round(end.wall, 3),
        "median_s_per_frame": round(float(np.median(frame_walls)), 4) if frames else None,
        # What bench-slam reports: RigSlam.process alone (no data loading, no bookkeeping around it).
        "median_s_per_frame_slam": slam_timing.get("median_s_per_frame"),
        "split_s_per_frame": {k: _stats([s.get(k, 0.0) for s in per_frame_seconds]) for k in frame_keys},
        "end_of_run_s": {k: round(v, 4) for k, v in ((k, end_seconds[k]) for k in _ordered(end_seconds))},
        "end_of_run_s_per_frame": {k: round(end_seconds[k] / n, 4) for k in _ordered(end_seconds)} if n else {},
        "totals_s": {k: round(totals[k], 4) for k in _ordered(totals)},
        "renders": {
            "per_frame": {"calls": _stats([len(f.renders) for f in frames], 2),
                          "gaussians_rendered": _stats([sum(r[1] for r in f.renders) for f in frames], 0),
                          "render_s": _stats([sum(r[4] for r in f.renders) for f in frames])},
            "all": render_summary(all_renders, all_kernel, n),
            "by_caller": _by(all_renders, all_kernel, n, lambda path: path.split(".")[0]),
            "by_path": _by(all_renders, all_kernel, n, lambda path: path),
        },
        "peak_rss_mb": round(_peak_rss_mb(), 1),
        "gaussians_end": metrics.get("gaussians"),
        "accuracy": accuracy(metrics),
        "run": {"frames_processed": metrics.get("frames_processed"),
                "frames_skipped": metrics.get("frames_skipped"),
                "keyframes": sum(1 for f in frames if f.extra.get("kind") == "keyframe"),
                "loops_proposed": len(loops), "loops_closed": sum(1 for loop in loops if loop.get("accepted")),
                "refine_end_steps": refinement.get("steps")},
        "per_frame": {
            "index": frame_column(lambda f: f.index),
            "kind": frame_column(lambda f: f.extra.get("kind")),
            "loop_closed": frame_column(lambda f: f.extra.get("loop_closed", False)),
            "wall_s": [round(w, 4) for w in frame_walls],
            "seconds": {k: [round(s.get(k, 0.0), 4) for s in per_frame_seconds] for k in frame_keys},
            "render_calls": frame_column(lambda f: len(f.renders)),
            "gaussians_per_render_median": render_column(np.median),
            "gaussians_per_render_max": render_column(np.max),
            "pixels_per_render_median": frame_column(
                lambda f: float(np.median([r[2] for r in f.renders])) if f.renders else 0),
            "forward_kernel_s": frame_column(lambda f: round(sum(e.get("forward_s", 0.0)
                                                                 for e in f.kernel.values()), 4)),
            "backward_kernel_s": frame_column(lambda f: round(sum(e.get("backward_s", 0.0)
                                                                  for e in f.kernel.values()), 4)),
            "gaussians_map": frame_column(lambda f: f.extra.get("gaussians")),
            "peak_rss_mb": frame_column(lambda f: round(f.extra.get("rss_mb", 0.0), 1)),
        },
        "instrumentation": {
            "regions": {name: sorted(set(targets)) for name, targets in sorted(profiler.patched.items())},
            "missing": profiler.missing,
            "region_entries": profiler.entries,
            "region_cost_us": round(region_cost * 1e6, 3),
            # Inside the measured times: the timed regions' bookkeeping (cost x entries) and
            # the render wrapper's (measured).
            "render_wrapper_s": round(profiler.render_overhead_s, 4),
            "overhead_estimate_s": round(region_cost * profiler.entries + profiler.render_overhead_s, 4),
            "cuda_synchronised": profiler.synchronising,
        },
    }


def write(figures: dict, output: Path | None, check: bool = False) -> Path:
    """bench/results/profile.json (bench.common.write_results' layout; under --check
    bench/results/checks/), or `output`."""
    if output is None:
        from bench.common import write_results
        return write_results("profile", figures, check=check)
    payload = {"benchmark": "profile",
               "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
               "machine": machine_facts(), **figures}
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(payload, indent=2) + "\n")
    return output


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sequence", default="room3",
                        help="a simulated sequence (room3, office3n1, ...: bench_slam's names) or the path of a "
                             "bag or dataset folder (e.g. bags/sample_room3_160x120)")
    parser.add_argument("--size", default="320x240", help="simulated sequences only")
    parser.add_argument("--frames", type=int, default=40, help="the first N frames (0: all)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--loop", choices=("on", "off"), default="on", help="loop closure (default on)")
    parser.add_argument("--config", help="a SlamConfig YAML file instead of the defaults")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="a SlamConfig key (mapping.refine_end_iterations=20), repeatable")
    parser.add_argument("--out", help="keep the run's outputs here (default: a temporary folder)")
    parser.add_argument("--output", type=Path, help="the results file (default bench/results/profile.json)")
    add_check_option(parser)
    args = parser.parse_args(argv)
    figures = {"command": shlex.join(["python", "-m", "bench.bench_profile", *argv]),
               **profile_run(args.sequence, args.size, args.frames or None, args.threads, args.loop,
                             args.overrides, args.config, args.out)}
    path = write(figures, args.output, args.check)
    split = figures["split_s_per_frame"]
    print(f"{figures['source']['frames']} frames, {figures['wall_s']:.1f} s; median s per frame "
          f"{figures['median_s_per_frame']}: " + ", ".join(f"{k} {v['median']:.3f}" for k, v in split.items()
                                                            if "." not in k))
    print("end of run (s): " + ", ".join(f"{k} {v:.2f}" for k, v in figures["end_of_run_s"].items() if "." not in k))
    print(f"renders per frame {figures['renders']['per_frame']['calls']['median']}, peak RSS "
          f"{figures['peak_rss_mb']} MB, {figures['gaussians_end']} Gaussians; wrote {path}")
    if figures["instrumentation"]["missing"]:
        print("not instrumented (not found): " + ", ".join(figures["instrumentation"]["missing"]), file=sys.stderr)
    return finish(figures, args.check, "profile")


if __name__ == "__main__":
    raise SystemExit(main())
