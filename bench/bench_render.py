"""Benchmark the renderers: orthographic render with cast shadows at 1024^2, 2048^2 and 4096^2,
the cast-shadow scan alone, and a 640x480 perspective render. Prints seconds (best of N).

Run: python bench/bench_render.py [--sizes 1024 2048 4096] [--repeat 2]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from synth.render import Sun, cast_shadow_mask, render_ortho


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1024, 2048, 4096])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--no-perspective", action="store_true")
    args = ap.parse_args()
    sun = Sun(33.0, 2.0)
    print("sun az 33 el 2; seconds as wall / cpu")
    print("size      ortho+shadows     shadow_scan   shadow_frac")
    for n in args.sizes:
        h = terrain(n)
        tr = best(lambda: render_ortho(h, 10.0, sun), args.repeat)
        ts = best(lambda: cast_shadow_mask(h, 10.0, sun), args.repeat)
        frac = render_ortho(h, 10.0, sun).shadow.mean()
        print(f"{n:>4}^2    {tr[0]:6.2f} / {tr[1]:5.2f}   {ts[0]:5.2f} / {ts[1]:5.2f}   {frac:6.2f}")
    if not args.no_perspective:
        from synth.camera import PinholeCamera
        from synth.perspective import render_perspective
        from synth.raycast import nadir_position, raycast
        h = terrain(1024, seed=1)
        for pitch in (0.0, 30.0):
            pos = nadir_position(h, 10.0, 5120.0, -5120.0)
            cam = PinholeCamera.from_pose(pos, yaw_deg=20.0, pitch_deg=pitch, roll_deg=5.0)
            t = best(lambda: render_perspective(h, 10.0, cam, Sun(0.0, 4.0)), args.repeat)
            tc = best(lambda: raycast(h, 10.0, cam), args.repeat)
            print(f"perspective 640x480 over 1024^2 DEM, pitch {pitch:4.1f}: render "
                  f"{t[0]:.2f} / {t[1]:.2f} s, of which ray cast {tc[0]:.2f} / {tc[1]:.2f} s")


if __name__ == "__main__":
    main()
