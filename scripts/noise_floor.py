"""What a perfect map scores against noisy observations: the noise-free images of a simulated
sequence against the same images with the simulator's `n1` colour and depth noise.

    python scripts/noise_floor.py [--sequence room3] [--frames 30] [--every 5] [--size 320x240]

Prints the median SSIM and PSNR of the colour and the median depth L1 (gs_core.metrics, as
`rigsplat eval` scores a map) over every camera of every `every`-th frame. rigsplat's view
metrics compare renders with the observed images, so on an n1 sequence no map can score
above these without fitting the noise.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "src")]

from bench.bench_slam import parse_sequence, source_for  # noqa: E402
from gs_core.metrics import depth_l1, psnr, ssim  # noqa: E402
from gs_core.sim.noise import colour_noise, kinect_depth  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequence", default="room3", help="a clean sequence name (bench_slam's)")
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--every", type=int, default=5)
    parser.add_argument("--size", default="320x240")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    width, height = (int(v) for v in args.size.split("x"))
    source = source_for(parse_sequence(args.sequence), args.frames, width, height)
    rng = np.random.default_rng(args.seed)
    scores = []
    for count, frame in enumerate(source.frames()):
        if count % args.every:
            continue
        for image in frame.images.values():
            clean = torch.from_numpy(image.rgb).float() / 255
            noisy = torch.from_numpy(colour_noise(image.rgb, rng)).float() / 255
            depth = torch.from_numpy(image.depth)
            noisy_depth = torch.from_numpy(kinect_depth(image.depth, rng))
            scores.append((float(ssim(clean, noisy)), float(psnr(clean, noisy)),
                           100 * float(depth_l1(depth, noisy_depth))))
    ssims, psnrs, depths = zip(*scores)
    print(f"{args.sequence} {args.size}, {len(scores)} images: the noise-free image against its n1 noise "
          f"scores SSIM {np.median(ssims):.4f}, PSNR {np.median(psnrs):.2f} dB, depth L1 "
          f"{np.median(depths):.3f} cm (medians)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
