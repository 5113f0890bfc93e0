"""The full-resolution refinement stage: its cost, and where its corrections help.

    python bench/bench_refine.py --model MODEL.json [--dem-seed 1000] [--size 640x480] [--matches 1000]

1. Cost: multiply-adds per match (both patch orders) and seconds per ``--matches`` matches on ONNX
   Runtime (best of 5): patch sampling and the graph separately, one pass.
2. Where to take a correction: LoFTR's own matches (the model's coarse and fine graphs, refinement
   off) on renders of one procedural DEM (by default seed 1000, the validation DEM of training,
   neither a training nor an evaluation DEM) under pairs of suns 0-180 deg of azimuth apart
   (elevation 3 and 2 deg), image1 shifted by a known sub-pixel offset. Each match's error
   before and after the network's correction is tabulated by the network's Laplace scale (px),
   and RA-1 per azimuth difference is given for several acceptance limits (``max_scale_px`` of the
   manifest): the limit to choose is the largest that leaves no azimuth difference worse off.

Errors are distances (px) from the true position of image0's point in image1.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

#: scale bins (px) of the calibration table
SCALE_EDGES = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.7, 1.0, 1.5, np.inf)
#: acceptance limits (px) compared; 0 = the stage off
LIMITS = (0.0, 0.2, 0.3, 0.4, 0.5, 0.7, 1.0, 1.5, np.inf)
#: sun azimuth differences (deg) of the calibration pairs
AZIMUTHS = (0, 30, 60, 90, 120, 150, 180)
#: the known offset of image1 against image0 (px): sub-pixel in both axes
OFFSET = (1.3, -0.6)


def cost(model_path: str, matches: int) -> None:
    from nacmosaic.match.loftr_onnx import LoftrOnnxMatcher
    from nacmosaic.match.patches import extract_patches

    refiner = LoftrOnnxMatcher(model_path).refiner
    if refiner is None:
        raise SystemExit(f"{model_path}: the model has no refinement stage")
    try:
        from training.refine_model import RefineNet, multiply_adds

        print(f"multiply-adds per match (both patch orders): {multiply_adds(RefineNet(refiner.patch)):,}")
    except ImportError:
        pass
    rng = np.random.default_rng(0)
    image = rng.random((480, 640)).astype(np.float32)
    pts = rng.uniform(16, 460, (matches, 2))
    best_sample = best_graph = np.inf
    for _ in range(5):
        t0 = time.perf_counter()
        patches = np.stack([extract_patches(image, pts, refiner.patch), extract_patches(image, pts + 0.3, refiner.patch)], 1)
        t1 = time.perf_counter()
        refiner.run_graph(patches)
        t2 = time.perf_counter()
        best_sample, best_graph = min(best_sample, t1 - t0), min(best_graph, t2 - t1)
    print(f"{matches} matches, one pass: patch sampling {best_sample * 1000:.1f} ms, graph {best_graph * 1000:.1f} ms")


def calibration(model_path: str, dem_seed: int, width: int, height: int) -> None:
    from bench_subpixel import shifted

    from nacmosaic.match.loftr_onnx import LoftrOnnxMatcher
    from nacmosaic.match.loftr_prepare import prepare_pair
    from synth.dem import generate_dem
    from synth.render import Sun, render_ortho

    with_stage = LoftrOnnxMatcher(model_path)
    refiner = with_stage.refiner
    matcher = with_stage.with_options(replace(with_stage.options, refine=False))  # same sessions, stage off
    dem = generate_dem((height + 64, width + 64), pixel_size=10.0, seed=dem_seed, config="highlands")
    rows = []
    for az in AZIMUTHS:
        r0 = render_ortho(dem.heights, 10.0, Sun(0.0, 3.0)).image.astype(np.float32)
        r1 = render_ortho(dem.heights, 10.0, Sun(float(az), 2.0)).image.astype(np.float32)
        im0 = np.clip(shifted(r0, 32 - OFFSET[0] / 2, 32 - OFFSET[1] / 2, max(width, height))[:height, :width], 0, 255)
        im1 = np.clip(shifted(r1, 32 + OFFSET[0] / 2, 32 + OFFSET[1] / 2, max(width, height))[:height, :width], 0, 255)
        m = matcher.match(im0, im1)
        truth = m.points0 - np.asarray(OFFSET)
        pair = prepare_pair(im0, im1, None, None, matcher.options.max_size, matcher.coarse_stride)
        out = refiner.predict(pair.tensor0[0, 0], pair.tensor1[0, 0], m.points0, m.points1).astype(np.float64)
        before = np.linalg.norm(m.points1 - truth, axis=1)
        after = np.linalg.norm(m.points1 + out[:, :2] - truth, axis=1)
        rows.append((np.full(len(m), az), np.exp(out[:, 2]), before, after))
    az, scale, before, after = (np.concatenate([r[k] for r in rows]) for k in range(4))
    print(f"\nDEM seed {dem_seed}, {width} x {height}, offset {OFFSET} px; LoFTR matches within 5 px of the truth")
    print("| scale px | matches | share % | median before px | median after px | RA-1 before % | RA-1 after % |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    near = before < 5
    for lo, hi in zip(SCALE_EDGES[:-1], SCALE_EDGES[1:]):
        sel = near & (scale >= lo) & (scale < hi)
        if not sel.any():
            continue
        print(f"| {lo:g}-{hi:g} | {sel.sum()} | {100 * sel.sum() / near.sum():.1f} | {np.median(before[sel]):.3f} | "
              f"{np.median(after[sel]):.3f} | {100 * np.mean(before[sel] < 1):.1f} | {100 * np.mean(after[sel] < 1):.1f} |")
    print("\nRA-1 % (all matches) by azimuth difference when corrections are taken up to each scale limit:")
    print("| scale limit px | " + " | ".join(f"{a} deg" for a in AZIMUTHS) + " | median px, all |")
    print("|---|" + "---:|" * (len(AZIMUTHS) + 1))
    for limit in LIMITS:
        taken = np.where(scale <= limit, after, before)
        cells = [f"{100 * np.mean(taken[az == a] < 1):.1f}" for a in AZIMUTHS]
        print(f"| {limit:g} | " + " | ".join(cells) + f" | {np.median(taken):.3f} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="manifest of a model with a refinement stage")
    ap.add_argument("--dem-seed", type=int, default=1000)
    ap.add_argument("--size", default="640x480", help="WxH of the calibration pairs")
    ap.add_argument("--matches", type=int, default=1000, help="matches in the cost measurement")
    ap.add_argument("--no-calibration", action="store_true")
    args = ap.parse_args(argv)
    cost(args.model, args.matches)
    if not args.no_calibration:
        w, h = (int(v) for v in args.size.lower().split("x"))
        calibration(args.model, args.dem_seed, w, h)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
