"""``<out>.qgs``: a QGIS project (3.22 and later) beside the mosaic, and the call that writes it
with ``<out>.footprints.gpkg`` at the end of a build.

The project loads the mosaic and the footprint layers by paths relative to itself (so the
folder can move), names the mosaic CRS by its ``IAU_2015`` code where it is one (a GeoTIFF
cannot carry the code, so QGIS would say "Unknown CRS"), trusts the layer extents it stores (so
QGIS does not try to reach WGS 84 from the Moon on load), measures planimetrically (the
project ellipsoid NONE: QGIS's parameter-built Moon ellipsoid gives wrong lengths), shows
coordinates in map metres, and stretches the mosaic from a cumulative cut of its statistics so
that dark polar ground shows. Map extents are (xmin, ymin, xmax, ymax) metres.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from rasterio.enums import Resampling

from nacbase.atomic import atomic_output
from nacbase.rasters import open_raster
from nacmosaic.footprints import FRAMES_LAYER, PAIRS_LAYER, footprints_path, write_footprints
from nacmosaic.iau_crs import crs_wkt_for_output
from nacmosaic.qgis_xml import (extent, gray_renderer, line_props, outline_props, properties_entry,
                                simple_labels, single_symbol_renderer, spatialrefsys, sub)

if TYPE_CHECKING:
    from nacmosaic.report import BuildRecord

#: the cumulative cut (fractions of valid pixels) mapped to black and white: 2-98 % keeps the
#: few saturated crater rims from compressing the dark ground into the first grey levels
STRETCH_CUT = (0.02, 0.98)
#: longest side (pixels) read for the statistics: rasterio then reads the nearest overview
STATS_MAX_SIDE = 1024
#: the version written into the project: the oldest QGIS the file is meant for
QGIS_VERSION = "3.22.0-Białowieża"
#: footprint outlines and pair lines: orange and cyan read over a grey mosaic
FRAME_COLOUR = "255,150,0,255"
PAIR_COLOUR = "0,210,255,255"
FRAME_WIDTH_MM = 0.5
PAIR_WIDTH_MM = 0.4
LABEL_SIZE_PT = 9
#: layer ids in the project (fixed, so two builds write the same project)
MOSAIC_ID, FRAMES_ID, PAIRS_ID = "nacmosaic_mosaic", "nacmosaic_frames", "nacmosaic_pairs"


def project_path(output: Path) -> Path:
    """``mosaic.tif`` -> ``mosaic.qgs``."""
    return output.with_name(output.stem + ".qgs")


def qgis_output_paths(output: Path) -> tuple[Path, Path]:
    """The two GIS side outputs of a build writing ``output``: footprints and project."""
    return footprints_path(output), project_path(output)


def write_qgis_outputs(record: "BuildRecord", report: dict) -> tuple[Path, Path]:
    """Write ``<out>.footprints.gpkg`` and ``<out>.qgs`` for a finished build (``report``: its
    :func:`nacmosaic.report.build_report` content). Returns their paths."""
    gpkg, qgs = qgis_output_paths(record.output)
    write_footprints(record, report, gpkg)
    write_qgis_project(qgs, record.output, gpkg)
    return gpkg, qgs


def mosaic_stretch(mosaic: Path, cut: tuple[float, float] = STRETCH_CUT,
                   max_side: int = STATS_MAX_SIDE) -> tuple[float, float]:
    """The ``cut`` percentiles (fractions) of the mosaic's valid pixels, read from its overviews
    at most ``max_side`` pixels a side, in the mosaic's own units. An empty mosaic gives (0, 1)."""
    with open_raster(mosaic) as ds:
        scale = max(max(ds.width, ds.height) / max_side, 1.0)
        shape = (max(int(ds.height / scale), 1), max(int(ds.width / scale), 1))
        data = ds.read(1, out_shape=shape, resampling=Resampling.nearest).astype(np.float64)
        valid = (ds.read_masks(1, out_shape=shape, resampling=Resampling.nearest) > 0) & np.isfinite(data)
    if not valid.any():
        return 0.0, 1.0
    lo, hi = np.percentile(data[valid], [100 * cut[0], 100 * cut[1]])
    if hi <= lo:  # a flat mosaic: any one-unit window shows it
        hi = lo + 1.0
    return float(lo), float(hi)


def write_qgis_project(path: Path, mosaic: Path, footprints: Path | None) -> None:
    """Write the project ``path`` loading ``mosaic`` and, when given, the two layers of
    ``footprints`` (drawn above it), all by paths relative to ``path``'s folder."""
    with open_raster(mosaic) as ds:
        b = ds.bounds
        box = (b.left, b.bottom, b.right, b.top)
        crs_wkt = None if ds.crs is None else ds.crs.to_wkt()
    corners = [(box[0], box[1]), (box[2], box[3]), (box[0], box[3]), (box[2], box[1])]
    wkt, code = crs_wkt_for_output(crs_wkt, corners)
    crs = None if wkt is None else (wkt, code, _crs_name(wkt))
    lo, hi = mosaic_stretch(mosaic)

    root = ET.Element("qgis", projectname=mosaic.stem, version=QGIS_VERSION)
    sub(root, "homePath", path="")
    sub(root, "title", mosaic.stem)
    trust_stored_extents(root)
    if crs is not None:
        spatialrefsys(sub(root, "projectCrs"), *crs)
    layers = [(MOSAIC_ID, mosaic.stem, _relative(mosaic, path), "gdal")]
    if footprints is not None:
        gpkg = _relative(footprints, path)
        layers[:0] = [(FRAMES_ID, FRAMES_LAYER, f"{gpkg}|layername={FRAMES_LAYER}", "ogr"),
                      (PAIRS_ID, PAIRS_LAYER, f"{gpkg}|layername={PAIRS_LAYER}", "ogr")]
    _layer_tree(root, layers)
    _map_canvas(root, box, crs)
    project_layers = sub(root, "projectlayers")
    if footprints is not None:
        _vector_layer(project_layers, layers[0], "Polygon", crs, box,
                      lambda ml: single_symbol_renderer(ml, "fill", "SimpleFill", outline_props(FRAME_COLOUR, FRAME_WIDTH_MM)))
        _vector_layer(project_layers, layers[1], "LineString", crs, box,
                      lambda ml: single_symbol_renderer(ml, "line", "SimpleLine", line_props(PAIR_COLOUR, PAIR_WIDTH_MM)))
    _raster_layer(project_layers, layers[-1], crs, box, (lo, hi))
    order = sub(root, "layerorder")
    for layer_id, *_ in layers:
        sub(order, "layer", id=layer_id)
    _properties(root)
    ET.indent(root)
    text = "<!DOCTYPE qgis PUBLIC 'http://mrcc.com/qgis.dtd' 'SYSTEM'>\n" + ET.tostring(root, encoding="unicode") + "\n"
    with atomic_output(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def trust_stored_extents(root: ET.Element) -> None:
    """Have QGIS take each layer's extent from the project instead of asking its data source:
    otherwise QGIS derives every layer's WGS 84 extent on load, which cannot be done from a lunar
    CRS and shows "No transform available between IAU_2015:... and EPSG:4326". The extents
    written here are the mosaic's own, written with it. QGIS 3.22 reads ``<trust>``, QGIS 3.26
    and later ``<projectFlags>``."""
    sub(root, "trust", active="1")
    sub(root, "projectFlags", set="TrustStoredLayerStatistics")


def _relative(target: Path, project: Path) -> str:
    """``target`` as QGIS writes a relative source: ``./name`` beside the project."""
    rel = os.path.relpath(Path(target).resolve(), Path(project).resolve().parent).replace(os.sep, "/")
    return rel if rel.startswith("../") else "./" + rel


def _crs_name(wkt: str) -> str:
    from pyproj import CRS

    return CRS.from_wkt(wkt).name


def _layer_tree(root: ET.Element, layers) -> None:
    """The Layers panel: footprints above the mosaic, all shown."""
    tree = sub(root, "layer-tree-group")
    sub(tree, "customproperties")
    for layer_id, name, source, provider in layers:
        node = sub(tree, "layer-tree-layer", id=layer_id, name=name, source=source, providerKey=provider,
                   checked="Qt::Checked", expanded="0")
        sub(node, "customproperties")


def _map_canvas(root: ET.Element, box, crs) -> None:
    """The view the project opens on: the whole mosaic, in the project CRS."""
    canvas = sub(root, "mapcanvas", name="theMapCanvas", annotationsVisible="1")
    sub(canvas, "units", "meters")
    extent(canvas, "extent", box)
    sub(canvas, "rotation", "0")
    if crs is not None:
        spatialrefsys(sub(canvas, "destinationsrs"), *crs)
    sub(canvas, "rendermaptile", "0")
    view = sub(root, "ProjectViewSettings", UseProjectScales="0", rotation="0")
    default = sub(view, "DefaultViewExtent", xmin=repr(box[0]), ymin=repr(box[1]), xmax=repr(box[2]), ymax=repr(box[3]))
    if crs is not None:
        spatialrefsys(default, *crs)


def _map_layer(parent: ET.Element, layer, kind: str, crs, box, **attrs) -> ET.Element:
    """The ``<maplayer>`` head every layer shares: id, source, name, CRS and provider."""
    layer_id, name, source, provider = layer
    ml = sub(parent, "maplayer", type=kind, hasScaleBasedVisibilityFlag="0", minScale="1e+08", maxScale="0",
             styleCategories="AllStyleCategories", autoRefreshEnabled="0", autoRefreshTime="0",
             refreshOnNotifyEnabled="0", refreshOnNotifyMessage="", **attrs)
    extent(ml, "extent", box)
    sub(ml, "id", layer_id)
    sub(ml, "datasource", source)
    sub(ml, "layername", name)
    if crs is not None:  # the layer's CRS by its code, not the unnamed one read from the file
        spatialrefsys(sub(ml, "srs"), *crs)
    if provider == "ogr":
        sub(ml, "provider", provider, encoding="UTF-8")
    else:
        sub(ml, "provider", provider)
    return ml


def _vector_layer(parent: ET.Element, layer, wkb_type: str, crs, box, renderer) -> None:
    """A footprint layer: frames labelled by file name, pairs as plain lines."""
    geometry = "Polygon" if wkb_type == "Polygon" else "Line"
    labelled = layer[1] == FRAMES_LAYER
    ml = _map_layer(parent, layer, "vector", crs, box, geometry=geometry, wkbType=wkb_type,
                    labelsEnabled="1" if labelled else "0", readOnly="0")
    renderer(ml)
    if labelled:
        simple_labels(ml, "name", "255,230,180,255", LABEL_SIZE_PT)
    sub(ml, "blendMode", "0")
    sub(ml, "featureBlendMode", "0")
    sub(ml, "layerOpacity", "1")


def _raster_layer(parent: ET.Element, layer, crs, box, stretch: tuple[float, float]) -> None:
    """The mosaic: grey, stretched to ``stretch`` (mosaic units), nodata transparent, bilinear
    when zoomed in and averaged from the overviews when zoomed out."""
    ml = _map_layer(parent, layer, "raster", crs, box)
    nodata = sub(ml, "noData")
    sub(nodata, "noDataList", bandNo="1", useSrcNoData="1")
    pipe = sub(ml, "pipe")
    sub(sub(pipe, "provider"), "resampling", enabled="true", zoomedInResamplingMethod="bilinear",
        zoomedOutResamplingMethod="average", maxOversampling="2")
    gray_renderer(pipe, stretch[0], stretch[1], STRETCH_CUT)
    sub(pipe, "brightnesscontrast", brightness="0", contrast="0", gamma="1")
    sub(pipe, "huesaturation", saturation="0", grayscaleMode="0", invertColors="0", colorizeOn="0",
        colorizeRed="255", colorizeGreen="128", colorizeBlue="128", colorizeStrength="100")
    sub(pipe, "rasterresampler", maxOversampling="2")
    sub(pipe, "resamplingStage", "provider")
    sub(ml, "blendMode", "0")


def _properties(root: ET.Element) -> None:
    """Project properties: relative paths, planimetric measurement in metres, coordinates shown
    in map units (degrees would go through WGS 84, which QGIS 3.22 cannot reach from the Moon)."""
    props = sub(root, "properties")
    properties_entry(props, "Paths/Absolute", "false", "bool")
    properties_entry(props, "Measure/Ellipsoid", "NONE")
    properties_entry(props, "Measurement/DistanceUnits", "meters")
    properties_entry(props, "Measurement/AreaUnits", "m2")
    properties_entry(props, "PositionPrecision/Automatic", "true", "bool")
    properties_entry(props, "PositionPrecision/DecimalPlaces", "2", "int")
    properties_entry(props, "PositionPrecision/DegreeFormat", "MU")
    properties_entry(props, "SpatialRefSys/ProjectionsEnabled", "1", "int")
