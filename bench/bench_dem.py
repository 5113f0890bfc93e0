"""Benchmark: procedural DEM generation time (synth.dem.generate_dem) for square maps.

Run: python bench/bench_dem.py [--preset highlands] [--pixel-size 10] [--sizes 1024 2048 4096]
       [--split]
Prints one line per size: wall time and CPU time of the process (the two differ when other
jobs share the cores), the crater count and the height range; ``--split`` also times the stages
(fractal relief, crater stamping) separately.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="highlands")
    parser.add_argument("--pixel-size", type=float, default=10.0)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1024, 2048, 4096])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--split", action="store_true", help="also time the stages separately")
    args = parser.parse_args()

    from synth.craters import sample_craters, stamp_craters
    from synth.dem import generate_dem
    from synth.dem_config import get_config
    from synth.relief import fractal_relief

    cfg = get_config(args.preset)
    print(f"preset={args.preset} pixel_size={args.pixel_size} m cpus={os.cpu_count()}")
    for n in args.sizes:
        shape = (n, n)
        w0, c0 = time.perf_counter(), time.process_time()
        dem = generate_dem(shape, args.pixel_size, seed=args.seed, config=cfg)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        cat = sample_craters(shape, args.pixel_size, np.random.default_rng(args.seed), cfg)
        print(f"{n}x{n}: generate_dem wall {wall:.2f} s, cpu {cpu:.2f} s | ~{len(cat)} craters | "
              f"height range {float(np.ptp(dem.heights)):.0f} m", flush=True)
        if args.split:
            rng = np.random.default_rng(args.seed)
            w0 = time.perf_counter()
            fractal_relief(shape, args.pixel_size, rng, cfg)
            t_relief = time.perf_counter() - w0
            h = np.zeros(shape, np.float32)
            w0 = time.perf_counter()
            stamp_craters(h, cat, args.pixel_size, cfg)
            t_craters = time.perf_counter() - w0
            print(f"    relief {t_relief:.2f} s, crater stamping {t_craters:.2f} s (wall)", flush=True)


if __name__ == "__main__":
    main()
