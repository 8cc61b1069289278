"""Builds the compiled CPU kernels: `python -m gs_core.raster.build` (run by `make setup`).

The kernels are the rasterizer, the fused SSIM of the mapping loss and the geometric
tracker's normal equations.

The extension lands in <repo>/build/raster_ext/<name>/<name>.so (or under
$RIGSPLAT_BUILD_DIR/raster_ext), where <name> hashes the sources, the compiler flags, torch,
Python and the CPU's instruction set (the code is compiled for this machine with
-march=native): a stale or foreign build is never loaded, and rebuilding an unchanged tree
costs nothing.
"""
from __future__ import annotations

import argparse
import hashlib
import os
import platform
import shutil
import sys
from pathlib import Path

import torch

SOURCES = tuple(Path(__file__).with_name(name) for name in ("cpu_kernel.cpp", "ssim_kernel.cpp", "icp_kernel.cpp"))
HEADERS = tuple(Path(__file__).with_name(name) for name in ("ssim_kernel.h", "icp_kernel.h"))
# -ffp-contract=off: the backward recomputes the forward's coverage tests and must get
# bit-identical answers, which fused multiply-adds chosen per call site would not guarantee.
CFLAGS = ("-O3", "-march=native", "-ffp-contract=off", "-fopenmp")
LDFLAGS = ("-fopenmp",)


def _repo_root() -> Path:
    return Path(__file__).resolve().parents[3]


def build_root() -> Path:
    base = os.environ.get("RIGSPLAT_BUILD_DIR")
    return (Path(base) if base else _repo_root() / "build") / "raster_ext"


def _cpu_features() -> str:
    try:
        cpuinfo = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.machine()
    return next((line for line in cpuinfo.splitlines() if line.startswith("flags")), platform.machine())


def module_name() -> str:
    digest = hashlib.sha256()
    for source in SOURCES + HEADERS:
        digest.update(source.read_bytes())
    digest.update(" ".join(CFLAGS + LDFLAGS).encode())
    digest.update(f"{torch.__version__} {sys.version_info[:2]} {_cpu_features()}".encode())
    return f"gs_raster_{digest.hexdigest()[:12]}"


def module_path() -> Path:
    name = module_name()
    return build_root() / name / f"{name}.so"


def build(verbose: bool = False) -> Path:
    """Compile the extension unless this exact version is already built; returns the .so."""
    path = module_path()
    if path.exists():
        return path
    from torch.utils.cpp_extension import load

    name = module_name()
    path.parent.mkdir(parents=True, exist_ok=True)
    load(name=name, sources=[str(source) for source in SOURCES], extra_cflags=list(CFLAGS), extra_ldflags=list(LDFLAGS),
         build_directory=str(path.parent), verbose=verbose)
    for stale in build_root().iterdir():
        if stale.is_dir() and stale.name != name:
            shutil.rmtree(stale, ignore_errors=True)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--verbose", action="store_true", help="show the compiler commands")
    args = parser.parse_args(argv)
    path = build(verbose=args.verbose)
    print(f"CPU rasterizer: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
