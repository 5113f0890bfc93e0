"""Ground control (``build --dem``): how far frames land from the truth before and after, what it
costs, and the domain gap between frames and renders of a coarser DEM.

``--build``: on the tie scene (synth.tie_scene: frames rendered from a 1.5 m DEM with
Lommel-Seeliger photometry, noise and bounce, suns 90 deg apart, errors 20-60 px; the build gets
the DEM averaged to 5 m) and optionally on the bundled samples (``--samples``: their own DEM
regenerated from samples/truth.json and averaged to 5 m), build without and with ``--dem`` and
print per frame the absolute error (frame px and m), per neighbouring pair the relative error
(RMS difference of the two frames' errors, px), and the seconds ``--dem`` adds per frame.

``--gap``: one frame from a fine DEM (one photometric model + noise, area-averaged onto the
coarse grid as the build samples it) against renders of that DEM averaged 3x, 5x and 10x with
lunar-Lambert, under the same sun: matches, inlier share and the error of the fitted transform
(truth: identity), per matcher.

Run: python bench/bench_dem_tie.py [--build] [--samples] [--gap] [--matcher loftr] [--workdir DIR]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

#: coarsening factors of the domain-gap measurement (LOLA is 3-10x coarser than a NAC)
GAP_FACTORS = (1, 3, 5, 10)
#: (azimuth, elevation) of the domain-gap suns
GAP_SUNS = ((30.0, 8.0), (135.0, 4.0), (250.0, 2.0))
#: fine DEM side (pixels at 1.5 m) of the domain-gap measurement: 10x coarser still has 192 px
GAP_SIDE = 1920


def _build(frames, out: Path, extra=()) -> tuple[dict, float]:
    t0 = time.perf_counter()
    cmd = ["nacmosaic", "build", *map(str, frames), "-o", str(out), "--overwrite", *map(str, extra)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode not in (0, 3):
        sys.exit(f"build failed: {proc.stderr.strip().splitlines()[-1]}")
    return json.loads(out.with_name(out.stem + ".report.json").read_text()), time.perf_counter() - t0


def compare(frames, dem: Path, truth: dict, workdir: Path, matcher: str | None, label: str) -> None:
    """Build without and with ``--dem`` and print the errors against ``truth``."""
    from synth.tie_scene import placement_errors

    extra = ["--matcher", matcher] if matcher else []
    shutil.rmtree(workdir / f"{label}_plain.tif.work", ignore_errors=True)
    shutil.rmtree(workdir / f"{label}_dem.tif.work", ignore_errors=True)
    plain, t_plain = _build(frames, workdir / f"{label}_plain.tif", extra)
    tied, t_tied = _build(frames, workdir / f"{label}_dem.tif", [*extra, "--dem", dem])
    px = truth["config"].get("fine_pixel_m") or truth["config"]["pixel_size"]
    e0, e1 = placement_errors(plain, truth), placement_errors(tied, truth)
    print(f"\n## {label}: {len(frames)} frames, frame pixel {px} m, DEM pixel {tied['dem']['pixel_m']:.2f} m")
    print("| frame | absolute before px (m) | absolute after px (m) | tie status | tie residual m |")
    print("|---|---:|---:|---|---:|")
    ties = {r["name"]: r for r in tied["dem"]["frames"]}
    for name in e0["absolute_px"]:
        a, b, t = e0["absolute_px"][name], e1["absolute_px"][name], ties[name]
        res = t.get("residual_after_adjustment_m")
        print(f"| {name} | {a:.2f} ({a * px:.2f}) | {b:.2f} ({b * px:.2f}) | {t['status']} | "
              f"{'-' if res is None else f'{res:.2f}'} |")
    print("| pair | relative before px | relative after px |\n|---|---:|---:|")
    for pair in e0["relative_px"]:
        print(f"| {pair} | {e0['relative_px'][pair]:.2f} | {e1['relative_px'][pair]:.2f} |")
    n = len(frames)
    print(f"ground RMS {tied['dem']['ground_rms_m']:.2f} m; build {t_plain:.1f} s without, {t_tied:.1f} s with "
          f"--dem: {(t_tied - t_plain) / n:.2f} s per frame added (tie stage {tied['dem']['seconds'] / n:.2f} s "
          f"per frame)")


def tie_scene(workdir: Path, matcher: str | None) -> None:
    from synth.tie_scene import TieSceneConfig, render_tie_scene

    root = workdir / "tie_scene"
    truth = render_tie_scene(root, TieSceneConfig())
    compare(sorted((root / "frames").glob("*.tif")), root / "dem_coarse.tif", truth, workdir, matcher, "tie_scene")


def samples(workdir: Path, matcher: str | None) -> None:
    """The bundled samples against their own DEM averaged to 5 m (10/3 of their 1.5 m pixel)."""
    from affine import Affine

    from synth.dem import Dem
    from synth.dem_io import write_dem
    from synth.nac_samples import dem_from_truth
    from synth.tie_scene import coarse_dem

    repo = Path(__file__).resolve().parents[1]
    truth = json.loads((repo / "samples" / "truth.json").read_text())
    dem = dem_from_truth(truth)
    factor = 5.0 / dem.pixel_size
    rows, cols = (s // 10 * 10 for s in dem.shape)  # whole 5 m pixels (10 fine = 3 coarse)
    coarse = Dem(coarse_dem(dem.heights[:rows, :cols], factor), 5.0, dem.transform @ Affine.scale(factor), dem.crs)
    path = workdir / "samples_dem_5m.tif"
    write_dem(coarse, path)
    truth["config"]["fine_pixel_m"] = dem.pixel_size  # what placement_errors measures frame pixels in
    compare(sorted((repo / "samples" / "frames").glob("*.tif")), path, truth, workdir, matcher, "samples")


def gap(matcher_names) -> None:
    """Frame (fine DEM, Lommel-Seeliger + noise + bounce, area-averaged) vs lunar-Lambert renders
    of the DEM averaged by each factor, same sun; truth = identity."""
    import cv2

    from nacmosaic.match.base import get_matcher
    from nacmosaic.transforms import apply, estimate
    from synth.dem import generate_dem
    from synth.render import Sun, render_ortho
    from synth.tie_scene import coarse_dem

    dem = generate_dem((GAP_SIDE, GAP_SIDE), 1.5, seed=23, config="nac")
    print("\n## domain gap: frame from a 1.5 m DEM (Lommel-Seeliger, noise 0.02, bounce 0.05) vs lunar-Lambert "
          "renders of the DEM averaged k x; same sun, compared on the coarse grid; truth identity")
    print("| matcher | k | DEM m | sun | matches | inlier share | error RMS (coarse px) | error m |")
    print("|---|---:|---:|---|---:|---:|---:|---:|")
    frames = {sun: render_ortho(dem.heights, 1.5, Sun(*sun), photometry="lommel_seeliger", noise_std=0.02,
                                bounce=0.05, seed=1).image.astype(np.float32) for sun in GAP_SUNS}
    for name in matcher_names:
        matcher = get_matcher(name)
        for k in GAP_FACTORS:
            coarse = coarse_dem(dem.heights, k) if k > 1 else dem.heights
            for az, el in GAP_SUNS:
                frame = frames[(az, el)]
                side = coarse.shape[0]
                frame = cv2.resize(frame, (side, side), interpolation=cv2.INTER_AREA) if k > 1 else frame
                ren = render_ortho(coarse, 1.5 * k, Sun(az, el), photometry="lunar_lambert").radiance
                m = matcher.match(frame, ren)
                row = f"| {name} | {k} | {1.5 * k:g} | {az:g}/{el:g} | {len(m.points0)} |"
                h, inl = estimate(m.points0, m.points1, "homography", threshold=1.0) if len(m.points0) >= 4 \
                    else (None, None)
                if h is None:
                    print(row + " - | no fit | - |")
                    continue
                probe = np.stack(np.meshgrid(np.linspace(0, side - 1, 9), np.linspace(0, side - 1, 9)), -1)
                probe = probe.reshape(-1, 2)
                err = float(np.sqrt(np.mean(np.sum((apply(h, probe) - probe) ** 2, axis=1))))
                print(f"{row} {inl.mean():.2f} | {err:.2f} | {err * 1.5 * k:.2f} |")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--build", action="store_true", help="errors before/after --dem on the tie scene")
    p.add_argument("--samples", action="store_true", help="the same on the bundled samples (slow)")
    p.add_argument("--gap", action="store_true", help="the domain-gap measurement")
    p.add_argument("--matcher", action="append", help="matcher(s) (default: the build's, loftr)")
    p.add_argument("--workdir", type=Path, default=Path("bench_out/dem_tie"))
    args = p.parse_args(argv)
    args.workdir.mkdir(parents=True, exist_ok=True)
    matcher = args.matcher[0] if args.matcher else None
    if args.build:
        tie_scene(args.workdir, matcher)
    if args.samples:
        samples(args.workdir, matcher)
    if args.gap:
        gap(args.matcher or ["loftr"])


if __name__ == "__main__":
    main()
