#!/usr/bin/env python3
"""Check a trajectory CSV's WGS84 columns against pymap3d: each row's NED position
(p_n_m, p_e_m, p_d_m) converted with pymap3d.ned2geodetic at the datum, compared with the
row's lat_deg, lon_deg, h_m as a distance in metres (pymap3d.geodetic2ned between the two).

  traj_wgs84_pymap3d.py TRAJ.csv LAT0 LON0 H0   ->  {"rows": N, "max_error_m": E}
"""
import csv
import json
import math
import sys

import pymap3d

path, lat0, lon0, h0 = sys.argv[1], *map(float, sys.argv[2:5])
rows, worst = 0, 0.0
with open(path) as f:
    for r in csv.DictReader(f):
        lat, lon, h = pymap3d.ned2geodetic(
            float(r['p_n_m']), float(r['p_e_m']), float(r['p_d_m']), lat0, lon0, h0)
        d = pymap3d.geodetic2ned(float(r['lat_deg']), float(r['lon_deg']), float(r['h_m']),
                                 lat, lon, h)
        worst = max(worst, math.sqrt(sum(x * x for x in d)))
        rows += 1
json.dump({"rows": rows, "max_error_m": worst}, sys.stdout)
