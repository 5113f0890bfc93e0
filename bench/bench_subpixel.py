"""Sub-pixel accuracy of matchers under controlled conditions on one unseen rendered map.

    python bench/bench_subpixel.py [--matcher loftr] [--matcher ckpt:runs/x/last.pt] [--matcher sift]
        [--dem-seed 2000] [--size 384] [--noise 2.0]

RA-1 pools errors over the whole window, so it cannot tell a sharp but biased matcher from an
unbiased but noisy one; for registration the bias is what matters, since it does not average out
over many matches. Each case renders the same DEM (highlands preset, 10 m/px) under two suns,
shifts the two crops apart by a known sub-pixel offset (both crops resampled bicubically, half the
offset each, so neither is sharper than the other), optionally adds noise to one of them, and
reports per matcher: matches, RA-1 and RA-5 (% within 1 / 5 px), and the bias, the median of the
error vectors (x, y) of the matches within 3 px, in pixels. Cases:

- ``same sun, shift S``: identical illumination, offsets 0, 0.5 and 3 px (a flat fine heat map
  shrinks large offsets toward the coarse cell and shows up here);
- ``noise on image1``: identical illumination, Gaussian noise of ``--noise`` DN (of 255) on image1
  only, as when one frame is noisier;
- ``el 3 vs 1``: same azimuth, lower sun in image1 (longer shadows);
- ``az 90`` / ``az 180``: azimuth differences at elevation 3, offset (1.3, -0.6) px;
- with ``--real IMAGE`` (a real NAC crop, e.g. the ISIS test cube
  ``tests/fixtures/real-lroc/M143947267L.cal.echo.crop.cub``): the crop against itself, offsets 0
  and 0.5 px (resampled as the renders), with its own radiometry and noise.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def render(heights: np.ndarray, azimuth: float, elevation: float) -> np.ndarray:
    from synth.render import Sun, render_ortho

    return render_ortho(heights, 10.0, Sun(azimuth, elevation)).image.astype(np.float32)


def shifted(image: np.ndarray, x0: float, y0: float, size: int) -> np.ndarray:
    """``size`` x ``size`` crop whose pixel (0, 0) sits at image pixel (x0, y0) (bicubic)."""
    import cv2

    mx, my = np.meshgrid(np.arange(size, dtype=np.float32) + np.float32(x0),
                         np.arange(size, dtype=np.float32) + np.float32(y0))
    return cv2.remap(image, mx, my, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


def case_pair(heights, sun0, sun1, shift, size, noise1=0.0, seed=0):
    """(image0, image1, true displacement image1 - image0 of every point, px)."""
    sx, sy = shift
    c = (heights.shape[1] - size) / 2.0, (heights.shape[0] - size) / 2.0
    im0 = shifted(render(heights, *sun0), c[0] - sx / 2, c[1] - sy / 2, size)
    im1 = shifted(render(heights, *sun1), c[0] + sx / 2, c[1] + sy / 2, size)
    if noise1 > 0:
        im1 = im1 + np.random.default_rng(seed).normal(0.0, noise1, im1.shape).astype(np.float32)
    # Both crops are clipped to the 8-bit range, as a resampled 8-bit product would be: bicubic
    # ringing at hard shadow edges otherwise dips far below 0 in one crop only and changes its
    # percentile stretch. A ground point at image0 pixel p is at image1 pixel p - shift.
    return np.clip(im0, 0, 255), np.clip(im1, 0, 255), (-sx, -sy)


def real_pairs(path: str) -> list[tuple]:
    """The cases of a real image against itself: offsets 0 and 0.5 px, both crops resampled by half
    the offset each (bicubic), values stretched to 0-255 by the 0.1-99.9 percentiles."""
    from nacmosaic.match.files import read_raster

    data = read_raster(path).data.astype(np.float32)
    lo, hi = np.nanpercentile(data, [0.1, 99.9])
    image = np.clip((np.nan_to_num(data, nan=lo) - lo) / max(hi - lo, 1e-6) * 255.0, 0, 255).astype(np.float32)
    size = min(image.shape) - 8
    out = []
    for s in (0.0, 0.5):
        im0 = shifted(image, 4 - s / 2, 4 - s / 2, size)
        im1 = shifted(image, 4 + s / 2, 4 + s / 2, size)
        out.append((f"real {Path(path).name} vs itself, shift {s:g}", np.clip(im0, 0, 255), np.clip(im1, 0, 255), (-s, -s)))
    return out


def measure(matcher, im0, im1, truth) -> dict:
    m = matcher.match(im0, im1)
    if len(m) == 0:
        return {"matches": 0, "ra1": 0.0, "ra5": 0.0, "median": float("nan"), "bias": (float("nan"), float("nan"))}
    err = m.points1 - m.points0 - np.asarray(truth)
    dist = np.linalg.norm(err, axis=1)
    near = dist < 3.0
    bias = np.median(err[near], axis=0) if near.any() else np.array([np.nan, np.nan])
    return {"matches": len(m), "ra1": 100 * float(np.mean(dist < 1)), "ra5": 100 * float(np.mean(dist < 5)),
            "median": float(np.median(dist)), "bias": (float(bias[0]), float(bias[1]))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--matcher", action="append", help="loftr, sift, onnx:PATH or ckpt:PATH (repeatable)")
    ap.add_argument("--dem-seed", type=int, default=2000, help="procedural DEM seed (2000 = the unseen eval map)")
    ap.add_argument("--size", type=int, default=384, help="crop side in pixels")
    ap.add_argument("--noise", type=float, default=2.0, help="noise std on image1 in the noise case (DN of 255)")
    ap.add_argument("--real", help="a real single-band image (NAC crop) to match against itself")
    args = ap.parse_args(argv)
    from synth.dem import generate_dem
    from training.evaluation.specs import make_matcher

    dem = generate_dem((args.size + 64, args.size + 64), pixel_size=10.0, seed=args.dem_seed, config="highlands")
    heights = dem.heights
    cases = [
        ("same sun, shift 0", (0, 3), (0, 3), (0.0, 0.0), 0.0),
        ("same sun, shift 0.5", (0, 3), (0, 3), (0.5, 0.5), 0.0),
        ("same sun, shift 3", (0, 3), (0, 3), (3.0, 0.0), 0.0),
        ("noise on image1", (0, 3), (0, 3), (0.0, 0.0), args.noise),
        ("el 3 vs 1", (0, 3), (0, 1), (0.0, 0.0), 0.0),
        ("az 90", (0, 3), (90, 3), (1.3, -0.6), 0.0),
        ("az 180", (0, 3), (180, 3), (1.3, -0.6), 0.0),
    ]
    pairs = [(name, *case_pair(heights, s0, s1, shift, args.size, noise)) for name, s0, s1, shift, noise in cases]
    if args.real:
        pairs += real_pairs(args.real)
    print(f"DEM seed {args.dem_seed}, {args.size} px crops; bias = median error (x, y) px of matches within 3 px")
    print("| matcher | case | matches | RA-1 % | RA-5 % | median error px | bias x | bias y |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for spec in args.matcher or ["loftr"]:
        matcher, note = make_matcher(spec)
        if matcher is None:
            print(f"skipped {spec}: {note}")
            continue
        for name, im0, im1, truth in pairs:
            r = measure(matcher, im0, im1, truth)
            print(f"| {spec} | {name} | {r['matches']} | {r['ra1']:.1f} | {r['ra5']:.1f} | {r['median']:.3f} | "
                  f"{r['bias'][0]:+.2f} | {r['bias'][1]:+.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
