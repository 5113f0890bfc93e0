"""Benchmark the renderers: orthographic render with cast shadows at 1024^2, 2048^2 and 4096^2
(solar disk, the default, and a point sun), the cast-shadow scans alone, what each render option
costs at the largest size, the peak memory of one render, and a 640x480 perspective render.
Prints seconds (best of N) as wall / process CPU.

Run: python bench/bench_render.py [--sizes 1024 2048 4096] [--repeat 2] [--no-options]
     [--no-memory] [--no-perspective]
"""

from __future__ import annotations

import argparse
import os
import time
import tracemalloc

import numpy as np

from synth.render import Sun, cast_shadow_mask, render_ortho, sunlit_fraction

#: Metres per pixel of the benchmark terrain (a LOLA-like grid: long shadows at a low sun).
PIXEL_M = 10.0
#: The benchmark sun: low, and off the grid axes, as at the south pole.
SUN = Sun(33.0, 2.0)
#: Render options timed one at a time against the default render (name, keyword arguments).
OPTIONS = (("default (lunar_lambert, disk)", {}), ("sun_disk=False", dict(sun_disk=False)),
           ("shadows=False", dict(shadows=False)), ("bounce=0.05", dict(bounce=0.05)),
           ("photometry=lommel_seeliger", dict(photometry="lommel_seeliger")),
           ("photometry=lambert", dict(photometry="lambert")),
           ("noise_std=0.01 + shot noise", dict(noise_std=0.01, photons_full_scale=5000.0, seed=1)))


def terrain(n: int, seed: int = 0) -> np.ndarray:
    """Band-limited random relief (metres), about 300 m of relief: enough for long shadows."""
    rng = np.random.default_rng(seed)
    spec = np.fft.rfft2(rng.normal(size=(n, n)))
    fy = np.fft.fftfreq(n)[:, None]
    fx = np.fft.rfftfreq(n)[None, :]
    f = np.hypot(fx, fy)
    f[0, 0] = 1.0
    h = np.fft.irfft2(spec / f ** 1.6, s=(n, n))
    h = (h - h.mean()) / h.std() * 100.0
    return h.astype(np.float32)


def best(fn, repeat: int) -> tuple[float, float]:
    """Best wall-clock and process CPU seconds over ``repeat`` runs (CPU time is the fairer
    number on a shared machine)."""
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return min(wall), min(cpu)


def peak_mb(fn) -> float:
    """Peak memory (MB) that numpy and Python allocate while ``fn`` runs, over what was already
    allocated (tracemalloc; numpy reports its array buffers to it)."""
    tracemalloc.start()
    tracemalloc.reset_peak()
    base = tracemalloc.get_traced_memory()[0]
    fn()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return (peak - base) / 1e6


def _fmt(t: tuple[float, float]) -> str:
    return f"{t[0]:6.2f} / {t[1]:6.2f}"


def sizes_table(sizes: list[int], repeat: int) -> None:
    # shadow: share of pixels without direct sun (umbra or facing away); penumbra: lit by part
    # of the disk only.
    print("size      render (disk)      render (point)     scan (point)       scan (disk)       shadow  penumbra")
    for n in sizes:
        h = terrain(n)
        disk = best(lambda: render_ortho(h, PIXEL_M, SUN), repeat)
        point = best(lambda: render_ortho(h, PIXEL_M, SUN, sun_disk=False), repeat)
        scan_p = best(lambda: cast_shadow_mask(h, PIXEL_M, SUN), repeat)
        scan_d = best(lambda: sunlit_fraction(h, PIXEL_M, SUN), repeat)
        r = render_ortho(h, PIXEL_M, SUN)
        shadow, pen = float(np.mean(r.shadow)), float(np.mean((r.sunlit > 0) & (r.sunlit < 1) & ~r.shadow))
        print(f"{n:>4}^2   {_fmt(disk)}   {_fmt(point)}   {_fmt(scan_p)}   {_fmt(scan_d)}   "
              f"{shadow:6.2f}  {pen:6.3f}")


def options_table(n: int, repeat: int) -> None:
    print(f"\nrender options at {n}^2 (one at a time on the default render)")
    h = terrain(n)
    base = None
    for name, kw in OPTIONS:
        t = best(lambda: render_ortho(h, PIXEL_M, SUN, **kw), repeat)
        base = t if base is None else base
        print(f"  {name:<30} {_fmt(t)}   {t[1] - base[1]:+6.2f} s CPU")


def memory_table(sizes: list[int]) -> None:
    print("\npeak memory of one render (MB, numpy buffers; the heights themselves excluded)")
    for n in sizes:
        h = terrain(n)
        disk = peak_mb(lambda: render_ortho(h, PIXEL_M, SUN))
        point = peak_mb(lambda: render_ortho(h, PIXEL_M, SUN, sun_disk=False))
        print(f"  {n:>4}^2: disk {disk:7.0f}   point {point:7.0f}   (heights {h.nbytes / 1e6:.0f})")


def perspective_rows(repeat: int) -> None:
    from synth.camera import PinholeCamera
    from synth.perspective import render_perspective
    from synth.raycast import nadir_position, raycast
    h = terrain(1024, seed=1)
    for pitch in (0.0, 30.0):
        pos = nadir_position(h, PIXEL_M, 5120.0, -5120.0)
        cam = PinholeCamera.from_pose(pos, yaw_deg=20.0, pitch_deg=pitch, roll_deg=5.0)
        t = best(lambda: render_perspective(h, PIXEL_M, cam, Sun(0.0, 4.0)), repeat)
        tc = best(lambda: raycast(h, PIXEL_M, cam), repeat)
        print(f"perspective 640x480 over 1024^2 DEM, pitch {pitch:4.1f}: render "
              f"{t[0]:.2f} / {t[1]:.2f} s, of which ray cast {tc[0]:.2f} / {tc[1]:.2f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1024, 2048, 4096])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--no-options", action="store_true", help="skip the per-option costs")
    ap.add_argument("--no-memory", action="store_true", help="skip the peak-memory rows")
    ap.add_argument("--no-perspective", action="store_true")
    args = ap.parse_args()
    print(f"sun az {SUN.azimuth_deg:g} el {SUN.elevation_deg:g}, {PIXEL_M:g} m/px; seconds as wall / cpu; "
          f"load average {os.getloadavg()[0]:.2f}")
    sizes_table(args.sizes, args.repeat)
    if not args.no_options:
        options_table(max(args.sizes), args.repeat)
    if not args.no_memory:
        memory_table(args.sizes)
    if not args.no_perspective:
        perspective_rows(args.repeat)


if __name__ == "__main__":
    main()
