"""Small raster files the build tests derive from their inputs."""

from __future__ import annotations

from pathlib import Path

import rasterio


def copy_without_georeferencing(src: Path, dst: Path) -> Path:
    """``src``'s band 1 and tags (its sun) written to ``dst`` as an 8-bit GeoTIFF with no CRS and
    no transform: a frame that registration alone must place."""
    with rasterio.open(src) as ds:
        data, tags = ds.read(1), ds.tags()
    with rasterio.open(dst, "w", driver="GTiff", width=data.shape[1], height=data.shape[0], count=1,
                       dtype="uint8") as ds:
        ds.write(data, 1)
        ds.update_tags(**tags)
    return dst
