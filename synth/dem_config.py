"""Parameters of a procedural lunar DEM (:class:`DemConfig`) and its named presets.

Lengths are metres unless a name ends in ``_px`` (pixels); fractions and ratios are unitless.
"""

from __future__ import annotations

from dataclasses import dataclass

from nacbase.errors import InputError


@dataclass(frozen=True)
class DemConfig:
    """Parameters of a procedural lunar DEM. Lengths in metres unless the name ends in ``_px``.

    Base relief: isotropic fractal (power spectral density ~ k^-(2H+2), H = ``hurst``) whose RMS
    height difference between points ``relief_scale_m`` apart is ``relief_rms_m`` (for an unbounded
    surface; a finite map lacks the longest wavelengths, so it shows somewhat less); the spectrum
    is flat beyond ``max_wavelength_m`` and tapered below ``min_wavelength_px`` (band-limited).
    Wavelengths under ``texture_wavelength_px`` are added after the craters (regolith roughness).

    Craters: cumulative density N(>D) = ``crater_density`` * (D / 1 km)^-``sfd_slope`` per km^2,
    for ``min_crater_px`` * pixel size <= D <= ``max_crater_diameter_m`` (and at most
    ``max_crater_fraction`` of the map extent). Simple craters have rim-to-floor depth
    ``simple_depth_ratio`` * D and rim height ``rim_height_ratio`` * D; craters wider than
    ``complex_transition_m`` get flat floors, terraces and central peaks (Pike 1977 scalings).
    Each crater gets a degradation in ``degradation_range`` (0 fresh, 1 nearly erased); among
    large craters the older (stamped earlier) are the more degraded. ``ejecta_extent`` is the
    reach of the ejecta blanket in rim radii.

    Basins and massifs: ``basin_count`` degraded basins of diameter ``basin_fraction`` of the map
    extent and degradation ``basin_degradation``; ``massif_count`` lobed mountains of diameter
    ``massif_fraction`` of the map extent, mean flank slope ``massif_slope`` (height / diameter),
    at most ``max_massif_height_m`` high.
    """

    relief_rms_m: float = 60.0
    relief_scale_m: float = 1000.0
    hurst: float = 0.9
    max_wavelength_m: float = 20000.0
    min_wavelength_px: float = 2.5
    texture_wavelength_px: float = 12.0
    crater_density: float = 0.1
    sfd_slope: float = 2.0
    min_crater_px: float = 3.0
    max_crater_diameter_m: float = 20000.0
    max_crater_fraction: float = 0.5
    simple_depth_ratio: float = 0.2
    rim_height_ratio: float = 0.04
    ejecta_extent: float = 2.5
    complex_transition_m: float = 15000.0
    degradation_range: tuple[float, float] = (0.0, 0.9)
    basin_count: int = 2
    basin_fraction: tuple[float, float] = (0.25, 0.6)
    basin_degradation: tuple[float, float] = (0.4, 0.8)
    massif_count: int = 2
    massif_fraction: tuple[float, float] = (0.15, 0.4)
    massif_slope: float = 0.12
    max_massif_height_m: float = 3000.0

    def __post_init__(self) -> None:
        if not 0.0 < self.hurst < 1.0:
            raise InputError(f"DemConfig.hurst: must be in (0, 1), got {self.hurst!r}")
        positive = ("relief_scale_m", "texture_wavelength_px", "max_wavelength_m", "min_wavelength_px",
                    "sfd_slope", "min_crater_px", "max_crater_diameter_m", "max_crater_fraction",
                    "simple_depth_ratio", "complex_transition_m", "massif_slope")
        for name in positive:
            if not getattr(self, name) > 0:
                raise InputError(f"DemConfig.{name}: must be > 0, got {getattr(self, name)!r}")
        for name in ("relief_rms_m", "crater_density", "rim_height_ratio",
                     "max_massif_height_m", "basin_count", "massif_count"):
            if getattr(self, name) < 0:
                raise InputError(f"DemConfig.{name}: must be >= 0, got {getattr(self, name)!r}")
        if self.ejecta_extent <= 1.0:
            raise InputError(f"DemConfig.ejecta_extent: must be > 1 crater radius, got {self.ejecta_extent}")
        for name in ("degradation_range", "basin_degradation"):
            lo, hi = getattr(self, name)
            if not 0.0 <= lo <= hi <= 1.0:
                raise InputError(f"DemConfig.{name}: need 0 <= low <= high <= 1, got {(lo, hi)}")
        for name in ("basin_fraction", "massif_fraction"):
            lo, hi = getattr(self, name)
            if not 0.0 < lo <= hi:
                raise InputError(f"DemConfig.{name}: need 0 < low <= high, got {(lo, hi)}")


PRESETS: dict[str, DemConfig] = {
    # South-polar highlands: rough, saturated with craters, large massifs and degraded basins.
    "highlands": DemConfig(),
    # Mare: low relief, fewer craters, no massifs, one ghost basin.
    "mare": DemConfig(relief_rms_m=15.0, hurst=0.75, crater_density=0.03,
                      degradation_range=(0.2, 1.0), basin_count=1,
                      basin_degradation=(0.75, 0.95), massif_count=0, max_crater_diameter_m=10000.0),
    # NAC scale (1-2 m/px): metre-to-decametre craters in equilibrium, one massif flank and basin.
    "nac": DemConfig(relief_rms_m=40.0, crater_density=0.1, sfd_slope=2.0, min_crater_px=3.0,
                     max_crater_diameter_m=3000.0, degradation_range=(0.0, 0.95),
                     basin_count=1, massif_count=1, massif_fraction=(0.3, 0.6), massif_slope=0.1),
}


def get_config(config: DemConfig | str) -> DemConfig:
    """Resolve a preset name or pass a :class:`DemConfig` through."""
    if isinstance(config, DemConfig):
        return config
    if isinstance(config, str) and config in PRESETS:
        return PRESETS[config]
    raise InputError(f"DEM preset {config!r}: unknown (choose from {', '.join(sorted(PRESETS))})")
