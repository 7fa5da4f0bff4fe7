#!/usr/bin/env python3
"""Write building footprints as RFC 7946 GeoJSON, independently of lidar-ins: shapely builds and
orients the polygons, pymap3d converts local NED (m) at a WGS84 datum to lon/lat/h.

usage: footprints_geojson.py WALLS.json OUT.geojson

WALLS.json: {"datum": [lat, lon, h], "depth_m": D, "walls": [{"a": [n, e], "b": [n, e],
"behind": [n, e], "down_top": .., "down_bottom": .., "group": k}, ...]}. Each wall becomes the
front edge of a rectangular building D metres deep (towards "behind"), its base at down_bottom,
its "height" down_bottom - down_top (of the group's first wall). Consecutive walls of one group
are one feature: a MultiPolygon if there are several, a Polygon otherwise.
"""
import json
import sys

import pymap3d
from shapely.geometry import MultiPolygon, Polygon, mapping
from shapely.geometry.polygon import orient


def building(w, datum, depth):
    lat0, lon0, h0 = datum
    (an, ae), (bn, be), (un, ue) = w["a"], w["b"], w["behind"]
    corners = [(an, ae), (bn, be), (bn + depth * un, be + depth * ue), (an + depth * un, ae + depth * ue)]
    ring = []
    for n, e in corners:
        lat, lon, h = pymap3d.ned2geodetic(n, e, w["down_bottom"], lat0, lon0, h0)
        ring.append((lon, lat, h))
    return orient(Polygon(ring), sign=1.0)  # RFC 7946: exterior rings counter-clockwise


def main():
    src, out = sys.argv[1], sys.argv[2]
    spec = json.load(open(src))
    datum, depth = spec["datum"], spec["depth_m"]
    features, groups = [], []
    for w in spec["walls"]:
        if groups and groups[-1][0]["group"] == w["group"]:
            groups[-1].append(w)
        else:
            groups.append([w])
    for g in groups:
        props = {"height": g[0]["down_bottom"] - g[0]["down_top"], "building": "yes"}
        parts = [building(w, datum, depth) for w in g]
        geom = MultiPolygon(parts) if len(parts) > 1 else parts[0]
        features.append({"type": "Feature", "properties": props, "geometry": mapping(geom)})
    json.dump({"type": "FeatureCollection", "features": features}, open(out, "w"))


if __name__ == "__main__":
    main()
