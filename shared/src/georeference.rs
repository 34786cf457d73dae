//! Maps placed on the Earth, and the GPS fixes phones write into their photos.
//!
//! A map is georeferenced when `mapper align` (`--geodetic-origin`, or `--exif-gps` from
//! its photos' own fixes) brought it into the local east-north-up (ENU) tangent frame at
//! a WGS84 point: X east, Y north, Z up, metres from that point. A GPS fix (a photo's EXIF, a browser's geolocation) is then a position in
//! the map's own frame, and the localizer can keep retrieval to the map images near it
//! (`retrieval::PositionPrior`). The conversions are `map_3d`'s (a port of pymap3d), on
//! the WGS84 ellipsoid.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// A WGS84 position: latitude and longitude in degrees, height above the ellipsoid in
/// metres.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct GeodeticPoint {
    pub latitude_deg: f64,
    pub longitude_deg: f64,
    pub altitude_m: f64,
}

impl GeodeticPoint {
    /// East, north and up of this point from `origin`, in metres: its position in the
    /// map's frame when the map is georeferenced at `origin`.
    pub fn enu_from(&self, origin: &GeodeticPoint) -> [f64; 3] {
        let (e, n, u) = map_3d::geodetic2enu(
            self.latitude_deg.to_radians(),
            self.longitude_deg.to_radians(),
            self.altitude_m,
            origin.latitude_deg.to_radians(),
            origin.longitude_deg.to_radians(),
            origin.altitude_m,
            map_3d::Ellipsoid::WGS84,
        );
        [e, n, u]
    }

    /// The point `enu` metres east, north and up of `origin`.
    pub fn from_enu(enu: [f64; 3], origin: &GeodeticPoint) -> GeodeticPoint {
        let (lat, lon, alt) = map_3d::enu2geodetic(enu[0], enu[1], enu[2], origin.latitude_deg.to_radians(), origin.longitude_deg.to_radians(), origin.altitude_m, map_3d::Ellipsoid::WGS84);
        GeodeticPoint { latitude_deg: lat.to_degrees(), longitude_deg: lon.to_degrees(), altitude_m: alt }
    }

    fn checked(latitude_deg: f64, longitude_deg: f64, altitude_m: f64) -> std::result::Result<GeodeticPoint, String> {
        if !(latitude_deg.is_finite() && longitude_deg.is_finite() && altitude_m.is_finite()) {
            return Err("a value is not finite".into());
        }
        if latitude_deg.abs() > 90.0 {
            return Err(format!("latitude {latitude_deg} is beyond +-90 degrees"));
        }
        if longitude_deg.abs() > 180.0 {
            return Err(format!("longitude {longitude_deg} is beyond +-180 degrees"));
        }
        Ok(GeodeticPoint { latitude_deg, longitude_deg, altitude_m })
    }
}

impl std::fmt::Display for GeodeticPoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:.7},{:.7},{:.2}", self.latitude_deg, self.longitude_deg, self.altitude_m)
    }
}

impl std::str::FromStr for GeodeticPoint {
    type Err = Error;

    /// `LAT,LON` or `LAT,LON,ALT`: decimal degrees (north and east positive), metres above
    /// the WGS84 ellipsoid (0 when not given).
    fn from_str(text: &str) -> Result<Self> {
        let bad = |why: &str| Error::Invalid(format!("geodetic point '{text}': {why}; give LAT,LON or LAT,LON,ALT in decimal degrees and metres (e.g. 48.8867,2.3431,130)"));
        let values = numbers(text).ok_or_else(|| bad("not a list of numbers"))?;
        let (lat, lon, alt) = match values[..] {
            [lat, lon] => (lat, lon, 0.0),
            [lat, lon, alt] => (lat, lon, alt),
            _ => return Err(bad(&format!("{} values", values.len()))),
        };
        GeodeticPoint::checked(lat, lon, alt).map_err(|why| bad(&why))
    }
}

/// The comma-separated numbers of `text`, or `None` if one is not a number.
fn numbers(text: &str) -> Option<Vec<f64>> {
    text.split(',').map(|v| v.trim().parse::<f64>().ok()).collect()
}

/// Where a photo or a phone says it was: a WGS84 position, whether its altitude was
/// measured, and the horizontal error it reports (metres), when it reports one.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct GpsFix {
    pub position: GeodeticPoint,
    pub has_altitude: bool,
    pub horizontal_error_m: Option<f64>,
}

impl std::str::FromStr for GpsFix {
    type Err = Error;

    /// `LAT,LON,ACCURACY` as a browser's geolocation gives it (degrees; the accuracy in
    /// metres, as `GeolocationCoordinates.accuracy`).
    fn from_str(text: &str) -> Result<Self> {
        let bad = |why: &str| Error::Invalid(format!("geolocation '{text}': {why}; give LAT,LON,ACCURACY in decimal degrees and metres"));
        let values = numbers(text).ok_or_else(|| bad("not a list of numbers"))?;
        let [lat, lon, accuracy] = values[..] else { return Err(bad(&format!("{} values", values.len()))) };
        if !(accuracy.is_finite() && accuracy >= 0.0) {
            return Err(bad("the accuracy must be a distance in metres"));
        }
        let position = GeodeticPoint::checked(lat, lon, 0.0).map_err(|why| bad(&why))?;
        Ok(GpsFix { position, has_altitude: false, horizontal_error_m: Some(accuracy) })
    }
}

/// The GPS fix in a photo's EXIF (GPSLatitude/Longitude with their N/S and E/W
/// references, GPSAltitude above or below the ellipsoid, GPSHPositioningError), or `None`
/// when the file has none or an unreadable one.
pub fn exif_gps(path: &Path) -> Option<GpsFix> {
    use exif::{In, Tag, Value};
    let exif = crate::camera::read_exif(path)?;
    let field = |tag| exif.get_field(tag, In::PRIMARY);
    let degrees = |tag, negative_ref: &[u8]| -> Option<f64> {
        let Value::Rational(parts) = &field(tag)?.value else { return None };
        let value = parts.iter().take(3).zip([1.0, 60.0, 3600.0]).map(|(r, per)| r.to_f64() / per).sum::<f64>();
        let reference = match tag {
            Tag::GPSLatitude => Tag::GPSLatitudeRef,
            _ => Tag::GPSLongitudeRef,
        };
        let negative = match &field(reference)?.value {
            Value::Ascii(v) => v.first().is_some_and(|s| s.first().is_some_and(|c| negative_ref.contains(c))),
            _ => return None,
        };
        Some(if negative { -value } else { value })
    };
    let latitude = degrees(Tag::GPSLatitude, b"Ss")?;
    let longitude = degrees(Tag::GPSLongitude, b"Ww")?;
    let altitude = field(Tag::GPSAltitude).and_then(|f| match &f.value {
        Value::Rational(v) => v.first().map(|r| r.to_f64()),
        _ => None,
    });
    let below = field(Tag::GPSAltitudeRef).and_then(|f| f.value.get_uint(0)) == Some(1);
    let error = field(Tag::GPSHPositioningError).and_then(|f| match &f.value {
        Value::Rational(v) => v.first().map(|r| r.to_f64()).filter(|e| e.is_finite() && *e >= 0.0),
        _ => None,
    });
    let position = GeodeticPoint::checked(latitude, longitude, altitude.map_or(0.0, |a| if below { -a } else { a })).ok()?;
    Some(GpsFix { position, has_altitude: altitude.is_some(), horizontal_error_m: error })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A small JPEG whose EXIF holds a GPS fix, as a phone writes it.
    pub(crate) fn jpeg_with_gps(path: &Path, fix: &GpsFix) {
        use exif::{Field, In, Rational, Tag, Value};
        let dms = |v: f64| {
            let v = v.abs();
            let (d, m) = (v.trunc(), (v.fract() * 60.0).trunc());
            let s = ((v - d) * 60.0 - m) * 60.0;
            Value::Rational(vec![Rational { num: d as u32, denom: 1 }, Rational { num: m as u32, denom: 1 }, Rational { num: (s * 1e6).round() as u32, denom: 1_000_000 }])
        };
        let p = fix.position;
        let ascii = |s: &str| Value::Ascii(vec![s.as_bytes().to_vec()]);
        let mut fields = vec![
            Field { tag: Tag::GPSLatitudeRef, ifd_num: In::PRIMARY, value: ascii(if p.latitude_deg < 0.0 { "S" } else { "N" }) },
            Field { tag: Tag::GPSLatitude, ifd_num: In::PRIMARY, value: dms(p.latitude_deg) },
            Field { tag: Tag::GPSLongitudeRef, ifd_num: In::PRIMARY, value: ascii(if p.longitude_deg < 0.0 { "W" } else { "E" }) },
            Field { tag: Tag::GPSLongitude, ifd_num: In::PRIMARY, value: dms(p.longitude_deg) },
        ];
        if fix.has_altitude {
            fields.push(Field { tag: Tag::GPSAltitudeRef, ifd_num: In::PRIMARY, value: Value::Byte(vec![u8::from(p.altitude_m < 0.0)]) });
            fields.push(Field { tag: Tag::GPSAltitude, ifd_num: In::PRIMARY, value: Value::Rational(vec![Rational { num: (p.altitude_m.abs() * 100.0).round() as u32, denom: 100 }]) });
        }
        if let Some(e) = fix.horizontal_error_m {
            fields.push(Field { tag: Tag::GPSHPositioningError, ifd_num: In::PRIMARY, value: Value::Rational(vec![Rational { num: (e * 100.0).round() as u32, denom: 100 }]) });
        }
        crate::camera::tests::jpeg_with_exif_fields(path, 32, 24, &fields);
    }

    #[test]
    fn enu_round_trips_and_has_the_right_axes() {
        let origin: GeodeticPoint = "48.8867,2.3431,130".parse().unwrap();
        let p = GeodeticPoint::from_enu([120.0, -45.5, 3.0], &origin);
        let back = p.enu_from(&origin);
        for (a, b) in back.iter().zip([120.0, -45.5, 3.0]) {
            assert!((a - b).abs() < 1e-6, "{back:?}");
        }
        // East is a larger longitude, north a larger latitude; 1e-3 degree of latitude is
        // about 111 m anywhere, of longitude 111 m x cos(latitude).
        assert!(p.longitude_deg > origin.longitude_deg && p.latitude_deg < origin.latitude_deg);
        let north = GeodeticPoint { latitude_deg: origin.latitude_deg + 1e-3, ..origin }.enu_from(&origin);
        assert!((north[1] - 111.2).abs() < 0.3 && north[0].abs() < 1e-6, "{north:?}");
        let east = GeodeticPoint { longitude_deg: origin.longitude_deg + 1e-3, ..origin }.enu_from(&origin);
        assert!((east[0] - 111.3 * origin.latitude_deg.to_radians().cos()).abs() < 0.3, "{east:?}");
    }

    #[test]
    fn bad_points_and_geolocations_are_refused() {
        for bad in ["", "48.8", "91,2", "48,181", "a,b", "1,2,3,4", "48,2,inf"] {
            assert!(bad.parse::<GeodeticPoint>().is_err(), "{bad}");
        }
        let fix: GpsFix = "48.8867, 2.3431, 12".parse().unwrap();
        assert_eq!((fix.horizontal_error_m, fix.has_altitude), (Some(12.0), false));
        for bad in ["48.8867,2.3431", "48.8867,2.3431,-1", "95,2,10"] {
            assert!(bad.parse::<GpsFix>().is_err(), "{bad}");
        }
    }

    #[test]
    fn the_exif_fix_is_read_with_its_hemisphere_altitude_and_error() {
        let dir = tempfile::tempdir().unwrap();
        let (south_west, plain) = (dir.path().join("sw.jpg"), dir.path().join("plain.jpg"));
        let fix = GpsFix { position: GeodeticPoint { latitude_deg: -33.856784, longitude_deg: -70.651, altitude_m: -12.5 }, has_altitude: true, horizontal_error_m: Some(4.5) };
        jpeg_with_gps(&south_west, &fix);
        let read = exif_gps(&south_west).expect("a fix");
        assert!((read.position.latitude_deg - fix.position.latitude_deg).abs() < 1e-8, "{read:?}");
        assert!((read.position.longitude_deg - fix.position.longitude_deg).abs() < 1e-8, "{read:?}");
        assert_eq!((read.position.altitude_m, read.has_altitude, read.horizontal_error_m), (-12.5, true, Some(4.5)));
        crate::camera::tests::jpeg_with_exif(&plain, 32, 24, "Phone", "P1", 4);
        assert_eq!(exif_gps(&plain), None, "EXIF without GPS is no fix");
    }
}
