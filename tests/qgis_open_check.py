"""Open a nacmosaic QGIS project in a headless QGIS and print what QGIS made of it, as JSON.

Run by tests/test_qgis_outputs.py with a Python interpreter that has QGIS's ``qgis`` package
(QGIS ships its own; nacmosaic's environment does not have it): ``python3 qgis_open_check.py
PROJECT.qgs``. Prints layer validity, CRS codes, the raster stretch, the ellipsoid, the length
QGIS measures for a 1000 m east-west line, and every message QGIS logged while reading.
"""

from __future__ import annotations

import json
import os
import sys

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

from qgis.core import (QgsApplication, QgsDistanceArea, QgsPointXY,  # noqa: E402
                       QgsProject, QgsRasterLayer)

#: the length of the test line (map metres)
LINE_M = 1000.0


def main(path: str) -> dict:
    app = QgsApplication([], False)
    app.initQgis()
    messages = []
    QgsApplication.messageLog().messageReceived.connect(lambda msg, tag, level: messages.append(f"{tag}: {msg}"))
    project = QgsProject.instance()
    ok = project.read(path)
    layers = {}
    for layer in project.mapLayers().values():
        info = dict(valid=layer.isValid(), crs=layer.crs().authid(), source=layer.source(), name=layer.name())
        if isinstance(layer, QgsRasterLayer):
            ce = layer.renderer().contrastEnhancement()
            info.update(renderer=layer.renderer().type(), min=ce.minimumValue(), max=ce.maximumValue(),
                        limits=int(layer.renderer().minMaxOrigin().limits()))
        else:
            info.update(features=layer.featureCount(), renderer=layer.renderer().type(),
                        labels=layer.labelsEnabled())
        layers[layer.id()] = info
    area = QgsDistanceArea()
    area.setSourceCrs(project.crs(), project.transformContext())
    area.setEllipsoid(project.ellipsoid())
    centre = project.viewSettings().defaultViewExtent().center()
    length = area.measureLine(QgsPointXY(centre.x(), centre.y()), QgsPointXY(centre.x() + LINE_M, centre.y()))
    result = dict(read=ok, crs=project.crs().authid(), ellipsoid=project.ellipsoid(), measured_m=length,
                  default_extent=project.viewSettings().defaultViewExtent().toString(),
                  distance_units=int(project.distanceUnits()), layers=layers,
                  tree=[n.name() for n in project.layerTreeRoot().children()], messages=messages)
    app.exitQgis()
    return result


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1])))
