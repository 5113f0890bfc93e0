"""Where a dataset's or figure's DEM comes from: a file, a procedural :class:`DemSpec` to
generate, or a :class:`synth.dem.Dem` already in memory, resolved by :func:`resolve_dem` into the
Dem and a description of its source for meta.json.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from nacbase.errors import ParameterError
from synth.dem import generate_dem
from synth.dem_io import read_dem


@dataclass(frozen=True)
class DemSpec:
    """A procedural DEM to generate: ``shape`` (rows, cols), ``pixel_size`` m/px, ``preset``
    (a :data:`synth.dem_config.PRESETS` name) and ``seed``."""

    shape: tuple[int, int]
    pixel_size: float = 10.0
    preset: str = "highlands"
    seed: int = 0


def resolve_dem(dem) -> tuple[object, dict]:
    """Turn a DEM file path, a :class:`DemSpec` or a :class:`synth.dem.Dem` into
    ``(Dem, source)``; ``source`` describes where it came from (for meta.json). Files are read
    with :func:`synth.dem_io.read_dem` (nodata filled with the nearest valid height)."""
    if isinstance(dem, DemSpec):
        d = generate_dem(tuple(dem.shape), pixel_size=dem.pixel_size, seed=dem.seed, config=dem.preset)
        return d, {"generator": "synth.dem.generate_dem", "shape": list(dem.shape),
                   "pixel_size": float(dem.pixel_size), "preset": dem.preset, "seed": int(dem.seed)}
    if isinstance(dem, (str, os.PathLike)):
        d = read_dem(dem)
        source = {"file": Path(dem).name}
    elif hasattr(dem, "heights"):
        d, source = dem, {}
    else:
        raise ParameterError("dem", f"must be a DEM file, a DemSpec or a Dem (got {type(dem).__name__})")
    return d, source
