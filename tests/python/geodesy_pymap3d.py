#!/usr/bin/env python3
"""pymap3d's WGS84 conversions for the cases on stdin (JSON list of {"datum": [lat, lon, h],
"ned": [n, e, d]}); prints a JSON list of {"geodetic": [lat, lon, h], "ecef": [x, y, z]} of the
point and {"datum_ecef": [...]}."""
import json
import sys

import pymap3d

out = []
for c in json.load(sys.stdin):
    lat0, lon0, h0 = c["datum"]
    n, e, d = c["ned"]
    lat, lon, h = pymap3d.ned2geodetic(n, e, d, lat0, lon0, h0)
    x, y, z = pymap3d.geodetic2ecef(lat, lon, h)
    out.append({"geodetic": [lat, lon, h], "ecef": [x, y, z],
                "datum_ecef": list(pymap3d.geodetic2ecef(lat0, lon0, h0))})
json.dump(out, sys.stdout)
