"""Memory and time of ``nacmosaic build`` on large synthetic frames.

Frames are NAC-sized strips (default 4 frames of 5064 x 20,000 px, uint8, 1.5 m/px) side by side
with 40 % overlap, each showing one rendered DEM patch tiled over the ground under its own sun
(10 deg azimuth steps), with 5-20 px georeferencing errors. They are written in strips, so making
them needs little memory. The build runs in a child process; its peak RSS
(``resource.getrusage(RUSAGE_CHILDREN)``) and wall time are printed.

    python bench/bench_build.py                      # full size
    python bench/bench_build.py --width 1266 --height 5000 --workdir bench_out/small
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def make_frames(out: Path, n: int, width: int, height: int, patch: int = 1024, seed: int = 0) -> list[Path]:
    import rasterio
    from affine import Affine
    from rasterio.windows import Window

    from synth.dem import generate_dem
    from synth.render import Sun, render_ortho

    out.mkdir(parents=True, exist_ok=True)
    dem = generate_dem((patch, patch), 1.5, seed=seed, config="nac")
    rng = np.random.default_rng(seed)
    step = int(width * 0.6)
    paths = []
    for k in range(n):
        path = out / f"big_{k}.tif"
        paths.append(path)
        if path.exists():
            continue
        img = render_ortho(dem.heights, 1.5, Sun(10.0 * k, 5.0), noise_std=0.01, seed=k).image
        col0 = k * step
        err = rng.uniform(5, 20) * np.array([np.cos(k), np.sin(k)])
        transform = Affine(1.5, 0, col0 * 1.5, 0, -1.5, 0.0) @ Affine.translation(*err)
        profile = dict(driver="GTiff", width=width, height=height, count=1, dtype="uint8", crs=dem.crs,
                       transform=transform, tiled=True, blockxsize=512, blockysize=512, compress="deflate",
                       bigtiff="IF_SAFER")
        cols = (np.arange(width) + col0) % patch
        with rasterio.open(path, "w", **profile) as ds:
            for r0 in range(0, height, 512):
                rows = np.arange(r0, min(r0 + 512, height)) % patch
                ds.write(img[rows][:, cols], 1, window=Window(0, r0, width, len(rows)))
    return paths


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--width", type=int, default=5064)
    ap.add_argument("--height", type=int, default=20000)
    ap.add_argument("--workdir", type=Path, default=Path("bench_build_data"))
    ap.add_argument("--matcher", default="sift")
    args = ap.parse_args()

    t0 = time.perf_counter()
    paths = make_frames(args.workdir / "frames", args.frames, args.width, args.height)
    t_make = time.perf_counter() - t0
    out = args.workdir / "mosaic.tif"
    code = (
        "import sys, json, time; from nacmosaic.build import build_mosaic, BuildConfig; "
        "t = time.perf_counter(); "
        f"r = build_mosaic({[str(p) for p in paths]!r}, {str(out)!r}, BuildConfig(matcher={args.matcher!r}, overwrite=True)); "
        "print(json.dumps(dict(seconds=time.perf_counter() - t, width=r['grid']['width'], height=r['grid']['height'], "
        "registered=sum(f['status'] == 'registered' for f in r['frames']), "
        "accepted=sum(p['accepted'] for p in r['pairs']))))"
    )
    t1 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    wall = time.perf_counter() - t1
    if proc.returncode != 0:
        print(proc.stderr[-2000:], file=sys.stderr)
        sys.exit(proc.returncode)
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # Linux: kilobytes
    mpx = args.frames * args.width * args.height / 1e6
    print(f"frames: {args.frames} x {args.width} x {args.height} px ({mpx:.0f} Mpx in), made in {t_make:.1f} s")
    print(f"mosaic: {result['width']} x {result['height']} px ({result['width'] * result['height'] / 1e6:.0f} Mpx), "
          f"{result['registered']}/{args.frames} frames registered, {result['accepted']} pairs accepted")
    print(f"build wall time: {wall:.1f} s   peak RSS: {peak_mb:.0f} MB")


if __name__ == "__main__":
    main()
