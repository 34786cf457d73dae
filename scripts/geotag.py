#!/usr/bin/env python3
"""Write GPS fixes into copies of photos' EXIF, as a phone would (Pillow): for testing and
measuring the localizer's use of a query's EXIF GPS on a georeferenced map.

    geotag.py IN_DIR OUT_DIR --fixes FILE [--origin LAT,LON,ALT]

FILE has one line per photo: `name latitude longitude [accuracy_m]` (WGS84 degrees; the
accuracy becomes GPSHPositioningError). With --origin the two numbers after the name are
instead east and north in metres in the local east-north-up frame at that WGS84 point (a
georeferenced map's frame, `mapper align --geodetic-origin`), converted exactly on the
WGS84 ellipsoid (a southern or western origin is written `--origin=-33.86,151.21,12`,
so that it is not taken for an option). Each named photo of IN_DIR is written to OUT_DIR under its name, in its
own format: a PNG keeps its pixels (the fix goes into an eXIf chunk), a JPEG is encoded
again at quality 95. Photos not in FILE are not copied.
"""
import argparse
import math
import os
import sys

from PIL import Image

# WGS84.
A = 6378137.0
F = 1 / 298.257223563
E2 = F * (2 - F)


def ecef(lat, lon, alt):
    lat, lon = math.radians(lat), math.radians(lon)
    n = A / math.sqrt(1 - E2 * math.sin(lat) ** 2)
    return ((n + alt) * math.cos(lat) * math.cos(lon), (n + alt) * math.cos(lat) * math.sin(lon), (n * (1 - E2) + alt) * math.sin(lat))


def geodetic(x, y, z):
    """Latitude, longitude (degrees) and height of an ECEF point (fixed-point iteration
    on the latitude; converges to well below a millimetre in a few steps)."""
    lon = math.atan2(y, x)
    p = math.hypot(x, y)
    lat = math.atan2(z, p * (1 - E2))
    for _ in range(10):
        n = A / math.sqrt(1 - E2 * math.sin(lat) ** 2)
        alt = p / math.cos(lat) - n
        lat = math.atan2(z, p * (1 - E2 * n / (n + alt)))
    n = A / math.sqrt(1 - E2 * math.sin(lat) ** 2)
    return math.degrees(lat), math.degrees(lon), p / math.cos(lat) - n


def from_enu(east, north, up, origin):
    lat0, lon0, alt0 = origin
    x0, y0, z0 = ecef(lat0, lon0, alt0)
    la, lo = math.radians(lat0), math.radians(lon0)
    # The ENU axes in ECEF.
    e = (-math.sin(lo), math.cos(lo), 0.0)
    n = (-math.sin(la) * math.cos(lo), -math.sin(la) * math.sin(lo), math.cos(la))
    u = (math.cos(la) * math.cos(lo), math.cos(la) * math.sin(lo), math.sin(la))
    return geodetic(*(c0 + east * ei + north * ni + up * ui for c0, ei, ni, ui in zip((x0, y0, z0), e, n, u)))


def dms(value):
    value = abs(value)
    d = int(value)
    m = int((value - d) * 60)
    return (d, m, round(((value - d) * 60 - m) * 60, 6))


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("in_dir")
    parser.add_argument("out_dir")
    parser.add_argument("--fixes", required=True)
    parser.add_argument("--origin", help="LAT,LON,ALT: the fixes are east and north metres from it")
    args = parser.parse_args()
    origin = None
    if args.origin:
        try:
            origin = tuple(float(v) for v in args.origin.split(","))
            assert len(origin) == 3
        except (ValueError, AssertionError):
            sys.exit(f"geotag.py: --origin '{args.origin}': give LAT,LON,ALT in degrees and metres")
    os.makedirs(args.out_dir, exist_ok=True)
    written = 0
    for number, line in enumerate(open(args.fixes), 1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) not in (3, 4):
            sys.exit(f"geotag.py: {args.fixes}:{number}: expected `name latitude longitude [accuracy_m]`")
        name, values = fields[0], [float(v) for v in fields[1:]]
        lat, lon = values[:2]
        if origin:
            lat, lon, _ = from_enu(values[0], values[1], 0.0, origin)
        source = os.path.join(args.in_dir, name)
        if not os.path.isfile(source):
            sys.exit(f"geotag.py: {args.fixes}:{number}: no photo {source}")
        image = Image.open(source)
        exif = image.getexif()
        gps = {1: "N" if lat >= 0 else "S", 2: dms(lat), 3: "E" if lon >= 0 else "W", 4: dms(lon)}
        if len(values) == 3:
            gps[31] = values[2]
        exif[0x8825] = gps
        out = os.path.join(args.out_dir, name)
        if image.format == "JPEG":
            image.save(out, exif=exif, quality=95)
        else:
            image.save(out, exif=exif)
        written += 1
    print(f"geotag.py: wrote {written} photos with GPS fixes to {args.out_dir}")


if __name__ == "__main__":
    main()
