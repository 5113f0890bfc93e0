"""Benchmark pair-dataset generation on a procedural DEM: rendering the 68 ortho maps (8 anchor +
60 observation suns), writing N ortho pairs, and one cam0 group of 24 perspective frames.
Prints seconds and dataset sizes (files, MB).

Run: python bench/bench_pairs.py [--size 2048] [--pairs 200] [--set A] [--keep DIR]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from synth.dem import generate_dem
from synth.pairs import ANCHOR_SUNS, OBSERVATION_SUNS, OrthoPairConfig, render_map, write_ortho_pairs
from synth.persp_pairs import PerspPairConfig, write_persp_pairs


def size_of(root: Path) -> tuple[int, float]:
    files = [p for p in root.rglob("*") if p.is_file()]
    return len(files), sum(p.stat().st_size for p in files) / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=2048, help="DEM side, pixels (10 m/px)")
    ap.add_argument("--pairs", type=int, default=200, help="ortho pairs to write")
    ap.add_argument("--set", default="A", help="perspective set, A or B")
    ap.add_argument("--keep", type=Path, default=None, help="write datasets here instead of a temp dir")
    args = ap.parse_args()

    t0 = time.perf_counter()
    dem = generate_dem((args.size, args.size), pixel_size=10.0, seed=0)
    print(f"dem {args.size}x{args.size}: {time.perf_counter() - t0:.2f} s")

    suns = ANCHOR_SUNS + OBSERVATION_SUNS
    t0 = time.perf_counter()
    for sun in suns:
        render_map(dem, sun)  # not kept: 68 maps at 2048^2 would hold ~0.6 GB
    dt = time.perf_counter() - t0
    print(f"render {len(suns)} ortho maps {args.size}^2: {dt:.2f} s ({dt / len(suns):.3f} s/map)")

    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep if args.keep is not None else Path(tmp)
        ortho = root / "ortho"
        t0 = time.perf_counter()
        write_ortho_pairs(ortho, dem, args.pairs, OrthoPairConfig(), seed=0)
        dt = time.perf_counter() - t0
        n, mb = size_of(ortho)
        print(f"write {args.pairs} ortho pairs 640x480 (incl. rendering the maps they use): {dt:.2f} s, "
              f"{n} files, {mb:.1f} MB")

        persp = root / f"persp_{args.set}"
        t0 = time.perf_counter()
        write_persp_pairs(persp, dem, 1, PerspPairConfig.for_set(args.set), seed=0)
        dt = time.perf_counter() - t0
        n, mb = size_of(persp)
        pairs = sum(1 for _ in open(persp / "manifest.jsonl"))
        print(f"write 1 cam0 group, set {args.set} (24 frames 640x480, {pairs} kept): {dt:.2f} s, "
              f"{n} files, {mb:.1f} MB")


if __name__ == "__main__":
    main()
