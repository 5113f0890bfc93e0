"""Match two raster files: read (decimated to the working size), match, write a CSV of
full-resolution correspondences and optionally a match picture.

CSV columns ``x0,y0,x1,y1,confidence``: (x, y) pixels of the full-resolution files, (0, 0) the
centre of the top-left pixel, x = column.

Band choice: a single-band file uses band 1; a multi-band file needs ``band`` (1-based), except an
RGB / RGBA image (e.g. a colour PNG), which is converted to luminance (0.299 R + 0.587 G + 0.114 B).
Each file may have its own band (``band=(1, 2)``).
Nodata (the file's nodata value or mask) and non-finite values (NaN, inf) are passed to the matcher
as invalid pixels; a file with no valid pixel, or whose valid pixels all hold one value (all
black), is an error: there is nothing to match.
"""

from __future__ import annotations

import logging
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from nacbase.atomic import atomic_output, check_output_path
from nacbase.errors import InputError, ParameterError, RasterReadError, UnsupportedFormatError, first_line
from nacbase.rasters import open_raster
from nacmosaic.match.base import Matcher, Matches, get_matcher
from nacmosaic.match.coherence import CoherentMatcher
from nacmosaic.match.options import DEFAULT_MAX_SIZE, LoftrOptions

log = logging.getLogger(__name__)

#: Rec. 601 luma weights of R, G, B: how an RGB picture becomes one band
_LUMA = (0.299, 0.587, 0.114)
#: the smallest longest side a file is read at: one coarse cell of LoFTR's stride
MIN_READ_SIZE = 8


@dataclass(frozen=True)
class RasterImage:
    """One band read from a raster, possibly decimated. ``scale = (sx, sy)`` = full size / read
    size, so full-resolution points are ``(p + 0.5) * scale - 0.5``. ``mask``: True = valid.
    ``bands``: the 1-based bands read (three: ``data`` is their luminance)."""

    path: Path
    data: np.ndarray
    mask: np.ndarray
    full_shape: tuple[int, int]
    scale: tuple[float, float]
    bands: tuple[int, ...] = (1,)


def _band_choice(ds, path: Path, band: int | None) -> list[int]:
    if band is not None:
        if not 1 <= band <= ds.count:
            raise InputError(f"{path}: --band {band} does not exist (the file has {ds.count} band(s))")
        return [band]
    if ds.count == 1:
        return [1]
    interp = [ci.name.lower() for ci in ds.colorinterp]
    if ds.count in (3, 4) and interp[:3] == ["red", "green", "blue"]:
        return [1, 2, 3]
    raise InputError(f"{path}: has {ds.count} bands; choose one with --band N "
                     f"(1-{ds.count}; --band N,M picks one for each file)")


def read_raster(path: str | os.PathLike, band: int | None = None, max_size: int | None = None) -> RasterImage:
    """Read one band of any raster rasterio opens (GeoTIFF, PNG, ISIS3, PDS...), as float64 when the
    luminance of RGB is taken, otherwise in the file's dtype.

    ``max_size``: when the longest side exceeds it, read decimated (GDAL average resampling) so the
    longest side is about ``max_size``; a full NAC frame is never read whole.
    """
    from rasterio.enums import Resampling
    from rasterio.errors import RasterioIOError

    p = Path(path)
    if not p.exists():
        raise RasterReadError(f"{p}: file not found")
    try:
        with open_raster(p) as ds:
            bands = _band_choice(ds, p, band)
            h, w = ds.height, ds.width
            out_h, out_w = h, w
            if max_size is not None and max(h, w) > max_size:
                f = max_size / max(h, w)
                out_h, out_w = max(1, round(h * f)), max(1, round(w * f))
            kwargs = {}
            if (out_h, out_w) != (h, w):
                kwargs = {"out_shape": (len(bands), out_h, out_w), "resampling": Resampling.average}
            data = ds.read(bands, masked=True, **kwargs)
    except RasterioIOError as err:
        if "not recognized as" in str(err) or "not a supported file format" in str(err):
            raise UnsupportedFormatError(f"{p}: not a raster format rasterio/GDAL reads") from None
        raise RasterReadError(f"{p}: cannot read raster ({first_line(err)})") from None
    valid = ~np.ma.getmaskarray(data).any(axis=0)
    values = np.ma.getdata(data)
    if len(bands) == 3:
        image = np.tensordot(np.asarray(_LUMA), values.astype(np.float64), axes=1)
    else:
        image = values[0]
    if image.dtype.kind == "f":  # GDAL's mask counts a NaN valid unless the file's nodata is NaN
        valid &= np.isfinite(image)
    if not valid.any():
        raise RasterReadError(f"{p}: {_what(bands)} holds only nodata or NaN: nothing to match")
    return RasterImage(p, image, valid, (h, w), (w / out_w, h / out_h), tuple(bands))


def _what(bands: Sequence[int]) -> str:
    return f"band {bands[0]}" if len(bands) == 1 else "the luminance of bands 1-3"


def check_not_uniform(image: RasterImage) -> None:
    """Raise :class:`RasterReadError` when every valid pixel of ``image`` holds one value (an all
    black file): there is nothing to match."""
    values = image.data[image.mask]
    lo, hi = values.min(), values.max()
    if lo == hi:
        raise RasterReadError(f"{image.path}: {_what(image.bands)} holds one value ({lo:g}) in every valid "
                              "pixel: nothing to match")


def write_matches_csv(path: str | os.PathLike, matches: Matches) -> None:
    """Write ``x0,y0,x1,y1,confidence`` rows atomically (3 decimals for pixels, 4 for confidence)."""
    rows = np.column_stack([matches.points0, matches.points1, matches.confidence])
    with atomic_output(path, suffix=".csv") as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write("x0,y0,x1,y1,confidence\n")
            for r in rows:
                fh.write(f"{r[0]:.3f},{r[1]:.3f},{r[2]:.3f},{r[3]:.3f},{r[4]:.4f}\n")


def read_matches_csv(path: str | os.PathLike) -> Matches:
    """Read a CSV written by :func:`write_matches_csv`."""
    p = Path(path)
    try:
        rows = np.loadtxt(p, delimiter=",", skiprows=1, ndmin=2)
    except (OSError, ValueError) as err:
        raise InputError(f"{p}: not a matches CSV ({err})") from None
    if rows.size == 0:
        return Matches.empty()
    if rows.shape[1] != 5:
        raise InputError(f"{p}: expected 5 columns x0,y0,x1,y1,confidence, got {rows.shape[1]}")
    return Matches(rows[:, :2], rows[:, 2:4], rows[:, 4])


def _is_loftr(matcher: str) -> bool:
    return matcher == "loftr" or matcher.startswith("onnx:")


def _file_matcher(matcher: str, model: str | os.PathLike | None, options: LoftrOptions,
                  coherent: bool) -> Matcher:
    """The matcher ``match_files`` runs: ``options`` and ``model`` go to a LoFTR matcher only (any
    setting away from its default names itself in a ParameterError for another matcher)."""
    if _is_loftr(matcher):
        m = get_matcher(matcher, model_path=None if model is None else str(model), **asdict(options))
    else:
        given = {"model": model, **{k: v for k, v in asdict(options).items() if k != "max_size"}}
        defaults = {"model": None, **asdict(LoftrOptions())}
        for name, value in given.items():
            if value != defaults[name]:
                raise ParameterError(name, f"applies to LoFTR matchers (loftr, onnx:PATH), not {matcher!r}")
        m = get_matcher(matcher)
    # the coherence filter's neighbour counts follow the matcher's grid shifts
    return CoherentMatcher(m) if coherent else m


def match_files(path0: str | os.PathLike, path1: str | os.PathLike, out_csv: str | os.PathLike,
                matcher: str = "loftr", model: str | os.PathLike | None = None, max_size: int = DEFAULT_MAX_SIZE,
                band: int | tuple[int | None, int | None] | None = None, plot: str | os.PathLike | None = None,
                overwrite: bool = False, threshold: float | None = None, two_way_fine: bool = False,
                max_fine_std: float | None = None, coherent: bool = True, grid_shifts: int = 1,
                refine: bool = True) -> Matches:
    """Match two raster files and write the CSV (and ``plot`` picture); returns the full-resolution
    :class:`Matches`. ``matcher``: ``loftr``, ``sift``, ``onnx:PATH`` or any registered name;
    ``model`` overrides the LoFTR model path; ``threshold``, ``two_way_fine``, ``max_fine_std``,
    ``grid_shifts`` and ``refine`` set the LoFTR matcher's :class:`~nacmosaic.match.options.LoftrOptions`
    (an error for another matcher); ``band``: the 1-based band of both files, or one per file
    (``(band0, band1)``, None = the default choice); ``coherent`` drops the matches their neighbours do not
    support (:mod:`nacmosaic.match.coherence`, tolerances in working-image pixels). Images larger
    than ``max_size`` are read decimated."""
    inputs = [path0, path1]
    out = check_output_path(out_csv, inputs, overwrite)
    plot_out = check_output_path(plot, inputs + [out_csv], overwrite) if plot is not None else None
    if max_size < MIN_READ_SIZE:
        raise ParameterError("max_size", f"must be at least {MIN_READ_SIZE} pixels (got {max_size})")
    options = LoftrOptions(max_size=max_size, threshold=threshold, two_way_fine=two_way_fine,
                           max_fine_std=max_fine_std, grid_shifts=grid_shifts, refine=refine)
    m = _file_matcher(matcher, model, options, coherent)  # model errors before any reading
    band0, band1 = band if isinstance(band, tuple) else (band, band)
    a = read_raster(path0, band0, max_size)
    b = read_raster(path1, band1, max_size)
    check_not_uniform(a)
    check_not_uniform(b)
    try:
        result = m.match(a.data, b.data, a.mask, b.mask)
    except InputError as err:
        # the matcher knows its inputs as image0 / image1; the user knows them by file name
        text = str(err)
        for label, path in (("image0: ", path0), ("image1: ", path1)):
            if text.startswith(label):
                raise InputError(f"{path}: {text[len(label):]}") from None
        raise
    if max_fine_std is not None:
        log.info("fine std above %g: %d matches dropped", max_fine_std, result.info.get("fine_std_dropped", 0))
    if coherent:
        log.info("coherence filter: %d of %d matches dropped", result.info["coherence_dropped"],
                 len(result) + result.info["coherence_dropped"])
    full = result.scaled(a.scale, b.scale)
    write_matches_csv(out, full)
    log.info("%d matches -> %s", len(full), out)
    if plot_out is not None:
        from nacmosaic.match.plot import write_match_plot

        write_match_plot(plot_out, a.data, b.data, result,
                         title=f"{Path(path0).name} - {Path(path1).name}: {len(full)} matches ({matcher})")
    return full
