"""Pieces of a QGIS project file (``.qgs``, XML) that :mod:`nacmosaic.qgis_project` assembles:
a CRS, an extent, layer styles. Only what QGIS 3.22 and later read; QGIS fills in every
setting left out with its default.

Colours are ``"r,g,b,a"`` strings (0-255); symbol sizes are millimetres on screen.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from typing import Mapping

#: QGIS's data-defined-properties block, empty (no property overrides)
_NO_OVERRIDES = (("name", ""), ("type", "collection"))


def sub(parent: ET.Element, tag: str, text: str | float | int | None = None, **attrs) -> ET.Element:
    """Append ``<tag attrs>text</tag>`` to ``parent`` and return it (attribute values as given)."""
    el = ET.SubElement(parent, tag, {k: str(v) for k, v in attrs.items()})
    if text is not None:
        el.text = str(text)
    return el


def number(v: float) -> str:
    """A float written exactly enough to read back (QGIS parses C-locale decimals)."""
    return repr(float(v))


def spatialrefsys(parent: ET.Element, wkt: str, code: str | None, description: str, proj4: str = "") -> ET.Element:
    """``<spatialrefsys>``: the CRS by its WKT, and by ``code`` (e.g. ``IAU_2015:30135``) when it
    has one, which QGIS then shows instead of "Unknown CRS". No ``srsid`` (an internal QGIS id),
    so QGIS reads the definition itself."""
    srs = sub(parent, "spatialrefsys", nativeFormat="Wkt")
    sub(srs, "wkt", wkt)
    sub(srs, "proj4", proj4)
    sub(srs, "authid", code or "")
    sub(srs, "description", description)
    sub(srs, "geographicflag", "false")
    return srs


def extent(parent: ET.Element, tag: str, box: tuple[float, float, float, float]) -> ET.Element:
    """``<tag><xmin/><ymin/><xmax/><ymax/></tag>`` for ``box`` = (xmin, ymin, xmax, ymax), metres."""
    el = sub(parent, tag)
    for name, v in zip(("xmin", "ymin", "xmax", "ymax"), box):
        sub(el, name, number(v))
    return el


def _option_map(parent: ET.Element, props: Mapping[str, str]) -> None:
    """A symbol layer's properties, as QGIS 3.22 writes them: an ``Option`` map (read by newer
    versions) and the same as ``prop`` elements (read by older ones)."""
    options = sub(parent, "Option", type="Map")
    for k, v in props.items():
        sub(options, "Option", name=k, value=v, type="QString")
    for k, v in props.items():
        sub(parent, "prop", k=k, v=v)


def _no_overrides(parent: ET.Element) -> None:
    ddp = sub(sub(parent, "data_defined_properties"), "Option", type="Map")
    for k, v in _NO_OVERRIDES:
        sub(ddp, "Option", name=k, value=v, type="QString")
    sub(ddp, "Option", name="properties")


def single_symbol_renderer(parent: ET.Element, kind: str, layer_class: str, props: Mapping[str, str]) -> ET.Element:
    """``<renderer-v2 type="singleSymbol">`` drawing every feature with one symbol: ``kind``
    ``fill`` or ``line``, one symbol layer of ``layer_class`` (``SimpleFill``, ``SimpleLine``)."""
    renderer = sub(parent, "renderer-v2", type="singleSymbol", symbollevels="0", forceraster="0", enableorderby="0")
    symbol = sub(sub(renderer, "symbols"), "symbol", type=kind, name="0", alpha="1", clip_to_extent="1", force_rhr="0")
    _no_overrides(symbol)
    layer = sub(symbol, "layer", **{"class": layer_class, "pass": "0", "locked": "0", "enabled": "1"})
    _option_map(layer, props)
    _no_overrides(layer)
    return renderer


def outline_props(colour: str, width_mm: float) -> dict[str, str]:
    """A ``SimpleFill`` with no fill and a solid outline."""
    return {"color": "0,0,0,0", "style": "no", "outline_color": colour, "outline_style": "solid",
            "outline_width": number(width_mm), "outline_width_unit": "MM", "joinstyle": "miter"}


def line_props(colour: str, width_mm: float) -> dict[str, str]:
    """A solid ``SimpleLine``."""
    return {"line_color": colour, "line_style": "solid", "line_width": number(width_mm),
            "line_width_unit": "MM", "capstyle": "round", "joinstyle": "round"}


def simple_labels(parent: ET.Element, field: str, colour: str, size_pt: float) -> ET.Element:
    """``<labeling type="simple">``: each feature labelled with ``field``, with a light buffer so
    the text reads over a dark mosaic."""
    settings = sub(sub(parent, "labeling", type="simple"), "settings", calloutType="simple")
    style = sub(settings, "text-style", fieldName=field, isExpression="0", fontSize=number(size_pt),
                fontSizeUnit="Point", textColor=colour, textOpacity="1",
                fontWeight="50", fontItalic="0", multilineHeight="1", previewBkgrdColor="255,255,255,255")
    sub(style, "text-buffer", bufferDraw="1", bufferSize="0.8", bufferSizeUnits="MM", bufferColor="0,0,0,255",
        bufferOpacity="0.7", bufferJoinStyle="128", bufferNoFill="1")
    sub(settings, "placement", placement="1", dist="0", distUnits="MM", priority="5", offsetType="0")
    sub(settings, "rendering", obstacle="0", displayAll="1", scaleVisibility="0", drawLabels="1", fontLimitPixelSize="0")
    return settings


def gray_renderer(parent: ET.Element, lo: float, hi: float, cut: tuple[float, float]) -> ET.Element:
    """``<rasterrenderer type="singlebandgray">`` stretching band 1 linearly from ``lo`` (black)
    to ``hi`` (white), recorded as a cumulative cut of ``cut`` (fractions, e.g. (0.02, 0.98)) of
    the whole raster's estimated statistics, so QGIS's Symbology tab shows how they were chosen."""
    renderer = sub(parent, "rasterrenderer", type="singlebandgray", grayBand="1", gradient="BlackToWhite",
                   opacity="1", alphaBand="-1", nodataColor="")
    sub(renderer, "rasterTransparency")
    origin = sub(renderer, "minMaxOrigin")
    sub(origin, "limits", "CumulativeCut")
    sub(origin, "extent", "WholeRaster")
    sub(origin, "statAccuracy", "Estimated")
    sub(origin, "cumulativeCutLower", number(cut[0]))
    sub(origin, "cumulativeCutUpper", number(cut[1]))
    sub(origin, "stdDevFactor", "2")
    contrast = sub(renderer, "contrastEnhancement")
    sub(contrast, "minValue", number(lo))
    sub(contrast, "maxValue", number(hi))
    sub(contrast, "algorithm", "StretchToMinimumMaximum")
    return renderer


def properties_entry(parent: ET.Element, path: str, value: str, kind: str = "QString") -> ET.Element:
    """A project property (``<properties>``) at ``path`` such as ``Measure/Ellipsoid``."""
    *groups, key = path.split("/")
    node = parent
    for g in groups:
        node = node.find(g) if node.find(g) is not None else sub(node, g)
    return sub(node, key, value, type=kind)
