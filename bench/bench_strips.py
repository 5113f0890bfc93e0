"""``nacmosaic build`` on NAC-like pushbroom strips with pointing drift and jitter (issue 20).

Strips come from the strip simulator (:mod:`synth.strip`, one edgeless DEM): LE/RE pairs side by
side with a small overlap, orbits overlapping their neighbours, two orbits at sun azimuth 0 and
the others at 90-180 deg. The first strip (orbit A, LE) has no pointing error: it is the build's
anchor, so accuracy against the truth is absolute. Every other strip drifts (``--drift-px``
peak) and jitters (``--jitter-px`` RMS, periods 300-3000 lines).

The build runs in a child process (default settings, learned matcher, ``--anchor`` the error-free
strip); it prints wall time per stage (frame statistics = reading every frame once; register
pairs, of which the matcher's own calls; adjust; compose tiles; COG encode), per frame, the peak
RSS of the child, and per strip the placement error along its lines against the truth (RMS, 90th
percentile and maximum over every 4th line at 10 / 50 / 90 % across, grid pixels), with and
without the along-track model (``--compare-off`` runs a second build with ``--along-track off``).

    python bench/bench_strips.py                               # 8 full-size strips (5064 x 52224)
    python bench/bench_strips.py --orbits 2 --width 1266 --lines 6000 --workdir bench_out/strips_small --compare-off
    python bench/bench_strips.py ... --adjust-only    # the same again, adjustment alone from the pair cache
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

#: orbits: (x offset in LE/RE pair widths, y offset in strip lengths, sun azimuth deg)
ORBITS = [(0.0, 0.0, 0.0), (0.6, 0.05, 0.0), (0.3, 0.1, 120.0), (0.9, 0.08, 160.0)]
#: LE/RE overlap, share of the strip width (NAC: about 2-3 %), and never under this many pixels
LE_RE_OVERLAP = 0.025
MIN_OVERLAP_PX = 64
#: sun elevation (deg) of every strip; low, as at the pole
ELEVATION_DEG = 5.0


def _strip_configs(out: Path, orbits: int, width: int, lines: int, pixel: float, drift: float, jitter: float,
                   shadow_reach: int, block_lines: int) -> list[tuple[Path, object]]:
    """(path, StripConfig) of every strip, the anchor first."""
    from synth.pointing import PointingErrorConfig
    from synth.strip import StripConfig

    ov = max(int(round(LE_RE_OVERLAP * width)), MIN_OVERLAP_PX)
    pair_w = 2 * width - ov
    todo = []
    for o, (fx, fy, az) in enumerate(ORBITS[:orbits]):
        for side in range(2):
            k = 2 * o + side
            err = PointingErrorConfig(drift_px=0.0 if k == 0 else drift, jitter_px=0.0 if k == 0 else jitter, seed=k)
            x0 = (fx * pair_w + side * (width - ov)) * pixel
            cfg = StripConfig(width=width, lines=lines, pixel_size=pixel, offset_x_m=x0, offset_y_m=fy * lines * pixel,
                              sun_azimuth_deg=az, sun_elevation_deg=ELEVATION_DEG, error=err, dem_seed=7,
                              shadow_reach_px=shadow_reach, block_lines=block_lines)
            todo.append((out / f"orbit{'ABCD'[o]}_{'LR'[side]}E.tif", cfg))
    return todo


def _render_one(job: tuple[Path, object]) -> tuple[str, float]:
    from synth.strip import write_strip

    path, cfg = job
    t = time.perf_counter()
    write_strip(path, cfg, overwrite=True)
    return path.name, time.perf_counter() - t


def make_strips(out: Path, orbits: int, width: int, lines: int, pixel: float, drift: float, jitter: float,
                shadow_reach: int, block_lines: int = 4096, jobs: int = 1) -> list[Path]:
    """Render the strips (skipping those already there; ``jobs`` at once, each in its own process,
    as rendering is single-threaded); returns their paths, the anchor first."""
    from concurrent.futures import ProcessPoolExecutor

    out.mkdir(parents=True, exist_ok=True)
    todo = _strip_configs(out, orbits, width, lines, pixel, drift, jitter, shadow_reach, block_lines)
    missing = [job for job in todo if not job[0].exists()]
    if missing:
        with ProcessPoolExecutor(max_workers=max(1, min(jobs, len(missing)))) as pool:
            for name, seconds in pool.map(_render_one, missing):
                print(f"made {name} in {seconds:.0f} s", flush=True)
    return [path for path, _ in todo]


def strip_errors(report: dict) -> dict:
    """Per frame: placement error (grid pixels) along its lines against the strip truth."""
    from affine import Affine
    from rasterio.crs import CRS

    from nacmosaic.alongtrack import Displacement
    from nacmosaic.frames import open_frame
    from nacmosaic.grid import MosaicGrid

    g = report["grid"]
    off = g["offset_in_working_grid"]
    working = Affine(*g["transform"]) @ Affine.translation(-off[0], -off[1])
    grid = MosaicGrid(CRS.from_wkt(report["crs"]) if report["crs"] else None, working, 1, 1)
    out = {}
    for row in report["frames"]:
        if row.get("correction_grid_px") is None:
            continue
        a = row.get("along_track")
        d = None if a is None else Displacement(a["frame_lines"], a["knot_spacing_lines"],
                                                 np.array(a["coefficients_px"]))
        out[row["name"]] = frame_errors(open_frame(row["file"]), grid, np.array(row["correction_grid_px"]), d,
                                        report["along_track"]["knot_spacing_lines"])
    return out


def frame_errors(frame, grid, correction: np.ndarray, displacement, spacing: float) -> dict:
    """One frame's placement error (grid px) along its lines against its truth: RMS, p90 and
    max over every 4th line at 10 / 50 / 90 % across, and the RMS over its first and last tenth
    of lines and the rest (``ends``: first, middle, last)."""
    from nacmosaic.grid import frame_to_grid
    from nacmosaic.transforms import apply
    from synth.strip_truth import load_truth

    truth = load_truth(frame.path)
    ys = np.arange(0, frame.height, 4.0)
    errs = []
    for share in (0.1, 0.5, 0.9):
        pts = np.column_stack([np.full_like(ys, share * (frame.width - 1)), ys])
        est = apply(correction, frame_to_grid(frame, grid, pts))
        if displacement is not None:
            est = est + displacement.at(ys)
        m = truth.true_map(pts)
        gx, gy = grid.map_to_pixel(m[:, 0], m[:, 1])
        errs.append(np.linalg.norm(est - np.column_stack([gx, gy]), axis=1))
    e = np.concatenate(errs)
    per_line = np.sqrt(np.mean(np.square(errs), axis=0))
    q = max(1, len(ys) // 10)
    ends = [float(np.sqrt(np.mean(per_line[sl] ** 2))) for sl in (slice(0, q), slice(q, -q), slice(-q, None))]
    return dict(rms=float(np.sqrt(np.mean(e ** 2))), p90=float(np.percentile(e, 90)), max=float(e.max()),
                ends=ends, jitter_rms=float(truth.meta["error"]["jitter_rms_px"]),
                drift_peak=float(truth.meta["error"]["drift_peak_px"]), floor=spline_floor(truth.error, spacing))


class _AdjustedOnly(Exception):
    """Stops an ``--adjust-only`` build once the adjustment is done."""


def _adjust_only(build, times: dict) -> dict:
    """Wrap ``build.adjust_frames`` so the build stops after it; returns the dict it fills with
    the per-strip errors of its solution."""
    solve, found = build.adjust_frames, {}

    def adjust_then_stop(frames, results, model, anchor, reference, excluded, require_connected, grid,
                         along_track="auto", knot_spacing=256.0, **kw):
        t = time.perf_counter()
        sol = solve(frames, results, model, anchor, reference, excluded, require_connected, grid, along_track,
                    knot_spacing, **kw)
        times["adjust"] = time.perf_counter() - t
        for k, f in enumerate(frames):
            if sol.transforms[k] is not None and k not in excluded:
                d = sol.displacements[k] if sol.displacements else None
                found[f.path.name] = frame_errors(f, grid, np.asarray(sol.transforms[k]), d, knot_spacing)
        found["_pairs"] = [sum(r.accepted for r in results), len(results)]
        raise _AdjustedOnly()

    build.adjust_frames = adjust_then_stop
    return found


def spline_floor(error: np.ndarray, spacing: float) -> float:
    """RMS (pixels) of what a spline with knots ``spacing`` lines apart cannot follow of a strip's
    true per-line error (lines, 2): the residual of its least-squares fit, i.e. the jitter above
    the spline's bandwidth, which stays in the mosaic even with perfect matches."""
    from nacmosaic.alongtrack import basis

    if not error.any():
        return 0.0
    lines = len(error)
    b = basis(np.arange(lines, dtype=np.float64), lines, spacing).toarray()
    coef, *_ = np.linalg.lstsq(b, error, rcond=None)
    r = error - b @ coef
    return float(np.sqrt(np.mean(np.sum(r ** 2, axis=1))))


def child(spec: dict) -> None:
    """Run one build with stage timers (in this process) and print one JSON line."""
    import nacmosaic.build as build
    import nacmosaic.compose as compose
    import nacmosaic.warp as warp
    from nacmosaic.register import RegistrationConfig

    times: dict[str, float] = {}
    times_lock = threading.Lock()  # compose reads windows on several threads

    def timed(name, fn):
        def wrapper(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                with times_lock:
                    times[name] = times.get(name, 0.0) + time.perf_counter() - t
        return wrapper

    build.load_frames = timed("frame statistics (read)", build.load_frames)
    build.register_pairs = timed("register pairs", build.register_pairs)
    build.adjust_frames = timed("adjust", build.adjust_frames)
    build.write_mosaic = timed("compose + COG", build.write_mosaic)
    compose.write_cog = timed("COG encode", compose.write_cog)
    warp.read_window = timed("window reads (inside match and compose)", warp.read_window)
    choose = build.choose_matcher

    def choose_timed(name):
        matcher, mname, fallback = choose(name)
        cls = type(matcher)
        cls.match = timed("matcher calls", cls.match)
        return matcher, mname, fallback

    build.choose_matcher = choose_timed
    extra = {} if spec["knot_spacing"] is None else dict(knot_spacing_lines=spec["knot_spacing"])
    config = build.BuildConfig(matcher=spec["matcher"], anchor=spec["anchor"], overwrite=True, **extra,
                               registration=RegistrationConfig(along_track=spec["along_track"]))
    t = time.perf_counter()
    if spec.get("adjust_only"):  # errors of the adjustment alone, matches from the pair cache
        found = _adjust_only(build, times)
        try:
            build.build_mosaic(spec["paths"], spec["out"], config)
        except _AdjustedOnly:
            pass
        accepted, pairs = found.pop("_pairs")
        print(json.dumps(dict(seconds=time.perf_counter() - t, stages=times, errors=found, registered=len(found),
                              accepted=accepted, pairs=pairs, mosaic=[0, 0],
                              peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)))
        return
    report = build.build_mosaic(spec["paths"], spec["out"], config)
    total = time.perf_counter() - t
    times["compose tiles"] = times.pop("compose + COG") - times.get("COG encode", 0.0)
    print(json.dumps(dict(seconds=total, stages=times, errors=strip_errors(report),
                          registered=sum(f["status"] == "registered" for f in report["frames"]),
                          accepted=sum(p["accepted"] for p in report["pairs"]), pairs=len(report["pairs"]),
                          mosaic=[report["grid"]["width"], report["grid"]["height"]],
                          peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)))  # Linux: kB


def run_build(paths, out: Path, matcher, along_track: str, knot_spacing=None, adjust_only=False) -> dict:
    """One build in a child process (its own peak RSS in the result)."""
    spec = dict(paths=[str(p) for p in paths], out=str(out), matcher=matcher, anchor=paths[0].name,
                along_track=along_track, knot_spacing=knot_spacing, adjust_only=adjust_only)
    proc = subprocess.run([sys.executable, __file__, "--child", json.dumps(spec)], capture_output=True, text=True)
    if proc.returncode != 0:
        print(proc.stderr[-3000:], file=sys.stderr)
        sys.exit(proc.returncode)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def print_result(label: str, r: dict, n_frames: int, mpx: float) -> None:
    peak_mb = r["peak_rss_mb"]
    print(f"\n[{label}] build {r['seconds']:.1f} s ({r['seconds'] / n_frames:.1f} s per frame, "
          f"{r['seconds'] / mpx:.2f} s/Mpx), peak RSS {peak_mb:.0f} MB, {r['registered']}/{n_frames} registered, "
          f"{r['accepted']}/{r['pairs']} pairs accepted, mosaic {r['mosaic'][0]} x {r['mosaic'][1]} px")
    for name, s in sorted(r["stages"].items(), key=lambda kv: -kv[1]):
        print(f"  {name:42s} {s:8.1f} s  {s / r['seconds'] * 100:5.1f} %  {s / n_frames:6.1f} s/frame")
    print(f"  {'strip':18s} {'drift':>6s} {'jitter':>6s} {'RMS':>6s} {'p90':>6s} {'max':>6s} {'floor':>6s}"
          f"  {'RMS first / middle / last tenth':>31s}"
          "  (grid px; floor: RMS of the true error a spline at the knot spacing cannot follow)")
    for name, e in r["errors"].items():
        print(f"  {name:18s} {e['drift_peak']:6.1f} {e['jitter_rms']:6.2f} {e['rms']:6.2f} {e['p90']:6.2f}"
              f" {e['max']:6.2f} {e['floor']:6.2f}  {' / '.join(f'{v:.2f}' for v in e['ends']):>31s}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--orbits", type=int, default=4, choices=range(1, len(ORBITS) + 1), help="orbits of 2 strips")
    ap.add_argument("--width", type=int, default=None, help="samples per line (default 5064; --summed 2532)")
    ap.add_argument("--lines", type=int, default=None, help="lines per strip (default 52224; --summed 26112)")
    ap.add_argument("--summed", action="store_true", help="summed mode: 2532 x 26112 at 1 m/px")
    ap.add_argument("--drift-px", type=float, default=30.0)
    ap.add_argument("--jitter-px", type=float, default=1.0)
    ap.add_argument("--shadow-reach", type=int, default=1024, help="px of terrain casting shadows into a block")
    ap.add_argument("--block-lines", type=int, default=4096,
                    help="lines rendered per block (4096: about 1.6 GB per rendering process, 1.8 times faster "
                         "than 1024, which renders each block's shadow reach and DEM margin again)")
    ap.add_argument("--render-jobs", type=int, default=2, help="strips rendered at once (one process each)")
    ap.add_argument("--matcher", default=None, help="default: the learned matcher")
    ap.add_argument("--workdir", type=Path, default=Path("bench_strips_data"))
    ap.add_argument("--compare-off", action="store_true", help="also build with --along-track off")
    ap.add_argument("--only-off", action="store_true", help="build with --along-track off alone")
    ap.add_argument("--knot-spacing", type=float, default=None, help="build --knot-spacing (default: its own)")
    ap.add_argument("--adjust-only", action="store_true",
                    help="stop each build after the adjustment and report its errors alone (matches from the "
                         "pair cache of an earlier run with the same --workdir and mode; no mosaic is written)")
    ap.add_argument("--render-only", action="store_true", help="render the strips, build nothing")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(json.loads(args.child))
        return
    width = args.width or (2532 if args.summed else 5064)
    lines = args.lines or (26112 if args.summed else 52224)
    pixel = 1.0 if args.summed else 0.5
    t0 = time.perf_counter()
    paths = make_strips(args.workdir / "strips", args.orbits, width, lines, pixel, args.drift_px, args.jitter_px,
                        args.shadow_reach, args.block_lines, args.render_jobs)
    n, mpx = len(paths), len(paths) * width * lines / 1e6
    print(f"{n} strips of {width} x {lines} px ({mpx:.0f} Mpx in), ready in {time.perf_counter() - t0:.0f} s; "
          f"load average {' '.join(f'{v:.1f}' for v in __import__('os').getloadavg())}")
    if args.render_only:
        return
    modes = ["off"] if args.only_off else ["auto", "off"] if args.compare_off else ["auto"]
    for mode in modes:
        tag = mode if mode == "off" else f"{mode}_k{format(args.knot_spacing, 'g') if args.knot_spacing else 'default'}"
        r = run_build(paths, args.workdir / f"mosaic_{tag}.tif", args.matcher, mode, args.knot_spacing,
                      args.adjust_only)
        print_result(f"along-track {tag}", r, n, mpx)


if __name__ == "__main__":
    main()
