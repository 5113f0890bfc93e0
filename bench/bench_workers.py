"""``nacmosaic build`` on 1 and 2 workers in one run, and a projection to a 1000-frame south-pole
mosaic on 10 and 100 workers from the measured per-pair and per-tile costs.

Measurement: the same frames (default the bundled samples, learned matcher) are built once per
worker count into fresh folders (no pair cache), 1 = the serial engine in this process, N > 1 = a
local Dask cluster of N one-thread worker processes (its start-up timed apart). Each build's wall
time is split into its two task stages (``register pairs``, ``compose tiles``, from the engine's
stage timings) and the serial rest; the outputs are compared byte for byte.

Projection: ``--pole-frames`` NAC strips (``--frame-km`` wide x long) laid out around the south
pole in polar stereographic, each along its orbit's ground track (a line through the pole at a
random longitude, so strips cross at every angle), centres uniform over a disk of
``--region-km`` radius. The pair count is what build's overlap graph
(:func:`nacmosaic.overlap.overlap_pairs`, axis-aligned footprints grown by the search margin)
gives for them, beside the count of strips that truly intersect. Time on W workers:

    T(W) = start-up + rest + ceil(pairs / W) * c_pair + ceil(tiles / W) * c_tile

with c_pair and c_tile the serial per-pair and per-tile costs measured here, ``rest`` the serial
stages (frame statistics, solve, COG write) scaled to the 1000 frames and their mosaic.

    python bench/bench_workers.py                       # measure 1 and 2 workers, then project
    python bench/bench_workers.py --workers 1 2 4 --matcher sift
    python bench/bench_workers.py --project-only --c-pair 3.29 --c-tile 1.17 --tile-depth 1.41
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

#: the mosaic tile side (px) build composes with by default
TILE_PX = 1024


def measure(frames: list[Path], workers: list[int], matcher: str | None, workdir: Path) -> list[dict]:
    """Build ``frames`` once per worker count; rows of wall and stage seconds."""
    from nacmosaic.build import BuildConfig, build_mosaic
    from nacmosaic.engine import DaskEngine, SerialEngine

    rows, first = [], None
    for n in workers:
        out = workdir / f"w{n}" / "mosaic.tif"
        shutil.rmtree(out.parent, ignore_errors=True)  # no pair cache from an earlier run
        t0 = time.perf_counter()
        engine = SerialEngine() if n == 1 else DaskEngine.local(n)
        startup = time.perf_counter() - t0
        with engine:
            report = build_mosaic(frames, out, BuildConfig(matcher=matcher, overwrite=True), engine)
        wall = time.perf_counter() - t0
        stages = {t.description: (t.tasks, t.seconds) for t in engine.timings}
        pairs, tiles = stages.get("register pairs", (0, 0.0)), stages.get("compose tiles", (0, 0.0))
        same = None if first is None else out.read_bytes() == first.read_bytes()
        first = first or out
        rows.append(dict(workers=n, wall=wall, startup=startup, pairs=pairs[0], pair_s=pairs[1], tiles=tiles[0],
                         tile_s=tiles[1], rest=wall - startup - pairs[1] - tiles[1], same=same,
                         pixels=report["grid"]["width"] * report["grid"]["height"], frames=len(frames)))
    return rows


def print_measured(rows: list[dict]) -> None:
    base = rows[0]["wall"]
    print(f"load average {os.getloadavg()[0]:.2f} (1 min), {os.cpu_count()} cores")
    print("| workers | wall s | cluster start s | register pairs s | compose tiles s | rest s | speed-up | same bytes |")
    print("|---:|---:|---:|---:|---:|---:|---:|---|")
    for r in rows:
        same = "reference" if r["same"] is None else ("yes" if r["same"] else "NO")
        print(f"| {r['workers']} | {r['wall']:.1f} | {r['startup']:.1f} | {r['pair_s']:.1f} ({r['pairs']} pairs) "
              f"| {r['tile_s']:.1f} ({r['tiles']} tiles) | {r['rest']:.1f} | {base / r['wall']:.2f} | {same} |")


def cog_seconds_per_mpx(mosaic: Path) -> float:
    """Seconds per megapixel of the single-process COG write (a COG copy of ``mosaic``)."""
    from nacmosaic.compose import write_cog

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        write_cog(mosaic, Path(tmp) / "copy.tif")
        seconds = time.perf_counter() - t0
    import rasterio

    with rasterio.open(mosaic) as ds:
        return seconds / (ds.width * ds.height / 1e6)


# ---------------------------------------------------------------------------------------------
# The south-pole layout and its overlap graph


def pole_strips(n: int, region_km: float, frame_km: tuple[float, float], seed: int = 0) -> np.ndarray:
    """(n, 4, 2) strip corners in km (polar stereographic x, y; the pole at 0, 0): centres
    uniform over the disk of radius ``region_km``, long axes at uniformly random angles (near
    the pole the ground tracks of all orbits cross, so a strip may lie at any angle)."""
    rng = np.random.default_rng(seed)
    r = region_km * np.sqrt(rng.uniform(0, 1, n))
    theta = rng.uniform(0, 2 * np.pi, n)
    centres = np.stack([r * np.cos(theta), r * np.sin(theta)], 1)
    angle = rng.uniform(0, np.pi, n)
    along = np.stack([np.cos(angle), np.sin(angle)], 1)
    across = np.stack([-along[:, 1], along[:, 0]], 1)
    w, h = frame_km[0] / 2, frame_km[1] / 2
    signs = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)
    return (centres[:, None, :] + signs[None, :, 0:1] * w * across[:, None]
            + signs[None, :, 1:2] * h * along[:, None])


def _separated(a: np.ndarray, b: np.ndarray) -> bool:
    """True when two convex quads (4, 2) have a separating axis (they do not intersect)."""
    for quad in (a, b):
        for k in range(4):
            edge = quad[(k + 1) % 4] - quad[k]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return True
    return False


def pole_graph(strips: np.ndarray, res_m: float, margin_m: float) -> dict:
    """Build's overlap graph of the strips on a ``res_m`` grid (candidate pairs), the pairs whose
    strips truly intersect, the mosaic's tiles reached by any footprint, and the coverage depth."""
    from nacmosaic.overlap import Footprint, overlap_pairs

    px = strips * 1000.0 / res_m
    lo = px.reshape(-1, 2).min(0)
    boxes = [Footprint(*(q.min(0) - lo), *(q.max(0) - lo)) for q in px]
    pairs = overlap_pairs(boxes, margin_m / res_m)
    true = sum(not _separated(px[p.i], px[p.j]) for p in pairs)
    span = px.reshape(-1, 2).max(0) - lo
    cols, rows = math.ceil(span[0] / TILE_PX), math.ceil(span[1] / TILE_PX)
    reached = np.zeros((rows, cols), bool)
    for b in boxes:
        reached[int(b.y0 // TILE_PX):int(b.y1 // TILE_PX) + 1, int(b.x0 // TILE_PX):int(b.x1 // TILE_PX) + 1] = True
    strip_area = np.prod(np.linalg.norm(px[0, [1, 3]] - px[0, 0], axis=1))
    return dict(candidate_pairs=len(pairs), true_pairs=true, tiles=int(reached.sum()), tile_grid=(cols, rows),
                mosaic_px=(int(span[0]), int(span[1])), depth=len(px) * strip_area / (reached.sum() * TILE_PX ** 2))


def project(c_pair: float, c_tile: float, pairs: int, tiles: int, rest_s: float, startup_s: float,
            workers: list[int]) -> list[tuple[int, float]]:
    """Projected hours on each worker count (see the module docstring for the formula)."""
    out = []
    for w in workers:
        seconds = (startup_s if w > 1 else 0.0) + rest_s + math.ceil(pairs / w) * c_pair + math.ceil(tiles / w) * c_tile
        out.append((w, seconds / 3600))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("frames", nargs="*", type=Path, help="frames to build (default samples/frames/*.tif)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--matcher", default=None, help="default: build's (the learned matcher)")
    ap.add_argument("--workdir", type=Path, default=None, help="build folder (default: a temporary one)")
    ap.add_argument("--project-only", action="store_true", help="skip the builds; use --c-pair / --c-tile")
    ap.add_argument("--c-pair", type=float, help="seconds per pair (default: measured)")
    ap.add_argument("--c-tile", type=float, help="seconds per 1024 px tile at the measured depth (default: measured)")
    ap.add_argument("--tile-depth", type=float, default=1.41,
                    help="coverage depth --c-tile was measured at (the samples: 1.41)")
    ap.add_argument("--pole-frames", type=int, default=1000)
    ap.add_argument("--region-km", type=float, default=120.0, help="radius of the mosaic disk around the pole")
    ap.add_argument("--frame-km", type=float, nargs=2, default=(5.064, 26.0), help="strip width and length")
    ap.add_argument("--res-m", type=float, default=1.0)
    ap.add_argument("--margin-m", type=float, default=100.0, help="build's --search-margin")
    ap.add_argument("--project-workers", type=int, nargs="+", default=[1, 10, 100])
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)  # the builds' per-pair log lines would bury the table
    os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "error")  # read when distributed is imported

    rest_per_frame, startup, cog_rate, depth = 0.0, 0.0, 0.0, args.tile_depth
    c_pair, c_tile = args.c_pair, args.c_tile
    if not args.project_only:
        frames = args.frames or sorted(Path("samples/frames").glob("*.tif"))
        workdir = args.workdir or Path(tempfile.mkdtemp(prefix="bench_workers_"))
        rows = measure(frames, args.workers, args.matcher, workdir)
        print_measured(rows)
        serial = rows[0]
        c_pair = c_pair or serial["pair_s"] / max(serial["pairs"], 1)
        c_tile = c_tile or serial["tile_s"] / max(serial["tiles"], 1)
        cog_rate = cog_seconds_per_mpx(workdir / f"w{serial['workers']}" / "mosaic.tif")
        frame_px = sum(_pixels(f) for f in frames)
        depth = frame_px / serial["pixels"]
        rest_per_frame = (serial["rest"] - cog_rate * serial["pixels"] / 1e6) / len(frames)
        startup = max((r["startup"] for r in rows), default=0.0)
        print(f"measured: c_pair {c_pair:.2f} s/pair, c_tile {c_tile:.2f} s/tile at coverage depth {depth:.2f}, "
              f"COG write {cog_rate:.3f} s/Mpx, other serial stages {rest_per_frame:.2f} s/frame, "
              f"cluster start {startup:.1f} s")
        if args.workdir is None:
            shutil.rmtree(workdir, ignore_errors=True)
    print_projection(args, c_pair, c_tile, depth, cog_rate, rest_per_frame, startup)


def _pixels(path: Path) -> int:
    import rasterio

    with rasterio.open(path) as ds:
        return ds.width * ds.height


def print_projection(args, c_pair: float, c_tile: float, depth: float, cog_rate: float, rest_per_frame: float,
                     startup: float) -> None:
    strips = pole_strips(args.pole_frames, args.region_km, tuple(args.frame_km))
    g = pole_graph(strips, args.res_m, args.margin_m)
    c_tile_pole = c_tile * g["depth"] / depth  # a tile warps and blends each frame reaching it
    mosaic_mpx = g["mosaic_px"][0] * g["mosaic_px"][1] / 1e6
    rest = rest_per_frame * args.pole_frames + cog_rate * mosaic_mpx
    print(f"\n{args.pole_frames} strips of {args.frame_km[0]:g} x {args.frame_km[1]:g} km within {args.region_km:g} km "
          f"of the pole at {args.res_m:g} m/px: mosaic {g['mosaic_px'][0]} x {g['mosaic_px'][1]} px, "
          f"coverage depth {g['depth']:.2f}")
    print(f"overlap graph: {g['candidate_pairs']} pairs (footprint boxes grown by {args.margin_m:g} m), "
          f"{g['true_pairs']} of them truly intersecting; {g['tiles']} tiles of {TILE_PX} px reached by a footprint")
    print(f"c_tile at depth {g['depth']:.2f}: {c_tile:.2f} x {g['depth']:.2f} / {depth:.2f} = {c_tile_pole:.2f} s; "
          f"serial rest: {rest_per_frame:.2f} s x {args.pole_frames} + {cog_rate:.3f} s/Mpx x {mosaic_mpx:.0f} Mpx "
          f"= {rest / 3600:.2f} h")
    print("| workers | pairs h | tiles h | total h |")
    print("|---:|---:|---:|---:|")
    for w in args.project_workers:
        pairs_h = math.ceil(g["candidate_pairs"] / w) * c_pair / 3600
        tiles_h = math.ceil(g["tiles"] / w) * c_tile_pole / 3600
        total = project(c_pair, c_tile_pole, g["candidate_pairs"], g["tiles"], rest, startup, [w])[0][1]
        print(f"| {w} | {pairs_h:.2f} | {tiles_h:.2f} | {total:.2f} |")


if __name__ == "__main__":
    main()
