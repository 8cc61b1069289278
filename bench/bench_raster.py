"""Rasterizer forward+backward timings: `python -m bench.bench_raster` -> bench/results/raster.json.

--short: the compiled kernel at 160x120 with 10k Gaussians only, no reference; --results NAME:
write bench/results/NAME.json instead (another CPU's figures beside the claimed ones);
--check: see bench/common.py.

The scene is a textured box room with a crate in it, back-projected from one view into N
Gaussians of one-pixel footprint at a resolution where N pixels cover the image, then
rendered from a slightly moved pose with an L1 loss on colour, depth and silhouette, so the
timings see a surface-like map that really covers the image. Each figure is the median of
`--repeats` runs after a warm-up, one camera per render (fwd_ms: the no-grad render alone),
the configurations taking turns. peak_mb is the process's peak resident memory during that
configuration's warm-up, baseline_mb its resident memory just before (all maps built).
"""
from __future__ import annotations

import argparse
import math
import re
import statistics
import time

import numpy as np
import torch

from bench.common import add_check_option, finish, write_results
from gs_core.gaussian_map import GaussianMap
from gs_core.geometry import look_at_rotation, make_transform
from gs_core.raster import render, se3_exp
from gs_core.rig import CameraModel, default_rig

ROOM_LO = np.array([-3.0, -2.5, 0.0])
ROOM_HI = np.array([3.0, 2.5, 2.8])
CRATE_LO = np.array([0.6, -0.9, 0.0])
CRATE_HI = np.array([1.6, 0.1, 0.9])
SIZES = ((160, 120), (320, 240), (640, 480))
COUNTS = (10_000, 50_000, 200_000)
REFERENCE_CASE = (320, 240, 50_000)


def _slab_hits(origin, dirs, lo, hi):
    """Entry and exit ray parameters of the box [lo, hi] for rays origin + t dirs."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (lo - origin) / dirs, (hi - origin) / dirs
    return np.minimum(t0, t1).max(axis=1), np.maximum(t0, t1).min(axis=1)


def room_view(camera: CameraModel, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth (metres, z in the camera) and RGB (uint8) of the room seen by `camera`."""
    v, u = np.mgrid[0:camera.height, 0:camera.width].astype(np.float64)
    rays = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], -1)
    rays = rays.reshape(-1, 3)
    dirs = rays @ T_world_cam[:3, :3].T
    origin = T_world_cam[:3, 3]
    _, t_wall = _slab_hits(origin, dirs, ROOM_LO, ROOM_HI)
    t_in, t_out = _slab_hits(origin, dirs, CRATE_LO, CRATE_HI)
    t = np.where((t_in > 0) & (t_in <= t_out) & (t_in < t_wall), t_in, t_wall)
    points = origin + t[:, None] * dirs
    stripes = 0.5 + 0.5 * np.sin(points @ np.array([5.0, 7.0, 3.0]))
    checker = (np.floor(points[:, 0] * 2) + np.floor(points[:, 1] * 2) + np.floor(points[:, 2] * 2)) % 2
    rgb = np.stack([0.2 + 0.6 * stripes, 0.3 + 0.4 * checker, 0.8 - 0.5 * stripes * checker], -1)
    depth = t.reshape(camera.height, camera.width)  # rays have unit z, so t is camera depth
    return depth.astype(np.float32), (255 * rgb.reshape(camera.height, camera.width, 3)).astype(np.uint8)


def room_map(camera: CameraModel, T_world_cam: np.ndarray, count: int, seed: int = 0) -> GaussianMap:
    """`count` Gaussians back-projected from a view at the resolution where they cover it."""
    aspect = camera.width / camera.height
    width = math.ceil(math.sqrt(count * aspect))
    height = math.ceil(count / width)
    source = camera.scaled(width, height)
    depth, rgb = room_view(source, T_world_cam)
    chosen = np.zeros(width * height, dtype=bool)
    chosen[np.random.default_rng(seed).choice(width * height, count, replace=False)] = True
    gmap = GaussianMap()
    gmap.add_from_depth(depth, rgb, source, T_world_cam, frame_index=0, timestamp=0.0,
                        mask=chosen.reshape(height, width),
                        radius_factor=math.sqrt(width * height / count))
    return gmap


def _rss_mb(field: str) -> float:
    """VmHWM (peak) or VmRSS (current) of this process, MB."""
    with open("/proc/self/status") as status:
        return int(re.search(field + r":\s+(\d+)", status.read()).group(1)) / 1024


def _reset_peak_rss() -> None:
    with open("/proc/self/clear_refs", "w") as handle:
        handle.write("5")


class Case:
    """One configuration: its map, target images and timed closures."""

    def __init__(self, backend: str, width: int, height: int, count: int, repeats: int):
        self.backend, self.width, self.height, self.repeats = backend, width, height, repeats
        camera = default_rig(width, height).camera("mid")
        T_world_cam = make_transform(look_at_rotation(np.array([1.0, 0.25, -0.05]), np.array([0, 0, 1.0])),
                                     np.array([-1.8, 0.4, 1.3]))
        T_world_rig = T_world_cam @ np.linalg.inv(camera.T_base_cam)
        self.gmap = room_map(camera, T_world_cam, count)
        self.camera = camera
        with torch.no_grad():
            self.target = render(self.gmap, [camera], T_world_rig, backend=backend)[0]
        self.moved = T_world_rig @ se3_exp(torch.tensor([0.02, -0.01, 0.01, 0.01, 0.02, -0.01],
                                                        dtype=torch.float64)).numpy()
        self.pose_delta = torch.zeros(6, dtype=torch.float64, requires_grad=True)
        self.fwd_bwd: list[float] = []
        self.fwd: list[float] = []

    def step(self) -> None:
        out = render(self.gmap, [self.camera], self.moved, self.pose_delta, backend=self.backend)[0]
        target = self.target
        loss = ((out.color - target.color).abs().mean() + (out.depth - target.depth).abs().mean()
                + (out.silhouette - target.silhouette).abs().mean())
        loss.backward()
        for p in [*self.gmap.parameters().values(), self.pose_delta]:
            p.grad = None

    def forward_only(self) -> None:
        with torch.no_grad():
            render(self.gmap, [self.camera], self.moved, backend=self.backend)

    def warm_up(self) -> None:
        """First runs, which also give the memory figures (the peak is reset just before)."""
        _reset_peak_rss()
        self.baseline_mb = _rss_mb("VmRSS")
        self.step()
        self.forward_only()
        self.peak_mb = _rss_mb("VmHWM")

    def time_once(self) -> None:
        start = time.perf_counter()
        self.step()
        self.fwd_bwd.append(1e3 * (time.perf_counter() - start))
        start = time.perf_counter()
        self.forward_only()
        self.fwd.append(1e3 * (time.perf_counter() - start))

    def entry(self) -> dict:
        entry = {"backend": self.backend, "width": self.width, "height": self.height,
                 "gaussians": len(self.gmap), "cameras": 1,
                 "fwd_bwd_ms": round(statistics.median(self.fwd_bwd), 2),
                 "fwd_ms": round(statistics.median(self.fwd), 2), "peak_mb": round(self.peak_mb, 1),
                 "baseline_mb": round(self.baseline_mb, 1), "runs": len(self.fwd_bwd),
                 "silhouette_mean": round(float(self.target.silhouette.mean()), 3)}
        print(f"{self.backend:9s} {self.width}x{self.height} {entry['gaussians']:7d}: "
              f"fwd+bwd {entry['fwd_bwd_ms']:8.1f} ms  fwd {entry['fwd_ms']:7.1f} ms  "
              f"peak {entry['peak_mb']:7.0f} MB", flush=True)
        return entry


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=9, help="timed runs per configuration (>= 5)")
    parser.add_argument("--reference-repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads(),
                        help="torch / kernel threads (default: torch's, one per core)")
    parser.add_argument("--short", action="store_true",
                        help="only the kernel at 160x120 with 10k Gaussians (no reference, no speed-up)")
    parser.add_argument("--results", default="raster",
                        help="results name: bench/results/<name>.json (another CPU's figures beside the claimed ones)")
    add_check_option(parser)
    args = parser.parse_args(argv)
    if args.repeats < 5 or args.reference_repeats < 5:
        parser.error("the figures are medians of at least 5 runs")
    torch.set_num_threads(args.threads)
    configurations = [(*SIZES[0], COUNTS[0])] if args.short else [(w, h, n) for w, h in SIZES for n in COUNTS]
    cases = [Case("cpu", w, h, n, args.repeats) for w, h, n in configurations]
    if not args.short:
        cases.append(Case("reference", *REFERENCE_CASE, args.reference_repeats))
    for case in cases:  # the reference last: the memory it leaves cached would blur the others
        case.warm_up()
    # Round robin: a burst of other work on this shared machine then costs one run of several
    # configurations rather than every run of one, and the medians stay clean.
    for round_index in range(max(c.repeats for c in cases)):
        for case in cases:
            if round_index < case.repeats:
                case.time_once()
    entries = [case.entry() for case in cases]
    figures = {"description": __doc__.strip(), "torch_threads": torch.get_num_threads(), "entries": entries}
    if not args.short:
        reference = entries[-1]
        fast = next(e for e in entries if e["backend"] == "cpu"
                    and (e["width"], e["height"], e["gaussians"]) == REFERENCE_CASE)
        w, h, n = REFERENCE_CASE
        figures["speedup_vs_reference"] = round(reference["fwd_bwd_ms"] / fast["fwd_bwd_ms"], 1)
        figures["speedup_case"] = {"width": w, "height": h, "gaussians": n}
        print(f"speedup vs reference at {w}x{h}, {n}: {figures['speedup_vs_reference']}x")
    print(f"wrote {write_results(args.results, figures, args.check)}")
    return finish(figures, args.check, "raster", *(() if args.short else ("raster_speedup",)))


if __name__ == "__main__":
    raise SystemExit(main())
